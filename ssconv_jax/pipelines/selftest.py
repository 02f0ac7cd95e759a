"""Check equivariance and correctness on this machine, and time it (``ssconv-jax selftest``,
whose argparse part is :mod:`ssconv_jax.cli.selftest`).

1. Steerable basis under random continuous rotations (all l_in, l_out <= 3).
2. A 5-block SS-Conv network with pooling (l <= 3) under all 24 grid rotations, eval and train.
3. One SS-Conv layer against the dense ``lax`` convolution with the same kernel (error, and
   median times of both on a voxelised sphere shell).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

import ssconv_jax as sj
from ssconv_jax.models import SSConvNet


def _shell(grid: int, radius: float, thickness: float = 0.75) -> np.ndarray:
    """Voxels (N, 3) of a sphere shell: a surface-like sparsity pattern."""
    g = np.stack(np.meshgrid(*[np.arange(grid)] * 3, indexing="ij"), -1).reshape(-1, 3)
    r = np.linalg.norm(g + 0.5 - grid / 2, axis=1)
    return g[np.abs(r - radius) < thickness].astype(np.int32)


def _median_time(fn, *args, repeats: int = 5) -> float:

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def run_selftest(grid: int = 32, channels_mul: int = 4, repeats: int = 5, seed: int = 0,
                 verbose: bool = True) -> dict:
    """Run the checks and return their numbers (raises AssertionError on failure)."""


    say = print if verbose else (lambda *a, **k: None)
    results: dict = {"jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}
    rng = np.random.default_rng(seed)

    # 1. basis, continuous rotations
    t = time.perf_counter()
    irreps_all = sj.steerable_irreps((1, 1, 1, 1))
    err_basis = sj.basis_equivariance_error(irreps_all, irreps_all, jax.random.PRNGKey(seed),
                                            n_rotations=8, n_points=64)
    results["basis_equivariance_error"] = err_basis
    say(f"[1/3] basis kappa(Rx) = D_out kappa(x) D_in^T, 8 random rotations, l <= 3: "
        f"max error {err_basis:.2e} ({time.perf_counter() - t:.1f} s)")
    assert err_basis < 1e-5, "steerable basis is not equivariant"

    # 2. network, 24 grid rotations
    t = time.perf_counter()
    g = 16  # even sizes at every level: 2^3 pooling stays exact under grid rotations
    coords = _shell(g, 5.0)
    feats = rng.normal(size=(len(coords), 4)).astype(np.float32)
    st = sj.SparseTensor.from_coords(coords, feats, (g, g, g), "4x0e", capacity=len(coords) + 8)
    l3 = sj.steerable_irreps((2, 1, 1, 1))
    net = SSConvNet(stages=[[l3, l3], [l3, l3], ["4x0e+2x1o"]], dropout=0.0)
    variables = jax.jit(lambda k, s: net.init(k, s, train=False))(jax.random.PRNGKey(seed), st)
    eval_fn = jax.jit(lambda s: tuple(net.apply(variables, s, train=False)))
    train_fn = jax.jit(lambda s: tuple(net.apply(variables, s, train=True, mutable=["batch_stats"])[0]))
    for name, fn in (("eval", eval_fn), ("train", train_fn)):
        err = sj.assert_equivariant(fn, st, atol=1e-4, rtol=1e-4)
        results[f"network_equivariance_{name}"] = {"max_abs": err["max_abs"], "max_rel": err["max_rel"]}
        say(f"[2/3] 5-block SS-Conv net (l <= 3, 3 pools), 24 grid rotations, {name} mode: "
            f"max abs {err['max_abs']:.2e}, rel {err['max_rel']:.2e}")
    say(f"      ({time.perf_counter() - t:.1f} s incl. compilation)")

    # 3. one layer vs the dense convolution with the same kernel
    irreps = sj.steerable_irreps((channels_mul,) * 4)
    coords = _shell(grid, grid * 0.35)
    feats = rng.normal(size=(len(coords), irreps.dim)).astype(np.float32)
    st = sj.SparseTensor.from_coords(coords, feats, (grid,) * 3, irreps, capacity=len(coords))
    w = jax.random.normal(jax.random.PRNGKey(seed + 1), (sj.num_basis(irreps, irreps),))
    kernel = sj.steerable_kernel(w, irreps, irreps)
    rb = sj.conv_rulebook(st)
    sparse_fn = jax.jit(lambda f, k: sj.apply_rulebook(f, rb, k))
    dense_fn = jax.jit(lambda x, k: jax.lax.conv_general_dilated(
        x[None], k, (1, 1, 1), "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))[0])
    x = st.to_dense()
    ys = sj.SparseTensor(st.coords, sparse_fn(st.features, kernel), st.mask, st.overflow, irreps,
                         st.spatial_shape).to_dense()
    yd = dense_fn(x, kernel) * (jnp.abs(x).sum(-1, keepdims=True) > 0)
    err_dense = float(jnp.max(jnp.abs(ys - yd)) / jnp.max(jnp.abs(yd)))
    t_sparse = _median_time(sparse_fn, st.features, kernel, repeats=repeats)
    t_dense = _median_time(dense_fn, x, kernel, repeats=repeats)
    results["layer"] = {
        "grid": grid, "active_sites": int(st.num_active), "pairs": int(rb.num_pairs),
        "channels": irreps.dim, "relative_error_vs_dense": err_dense,
        "median_s_sparse": t_sparse, "median_s_dense": t_dense, "speedup": t_dense / t_sparse,
    }
    say(f"[3/3] SS-Conv layer {irreps} ({irreps.dim} ch) on {grid}^3, {int(st.num_active)} active "
        f"sites, {int(rb.num_pairs)} pairs: relative error vs dense lax conv {err_dense:.2e}")
    say(f"      median time: sparse {t_sparse * 1e3:.1f} ms, dense {t_dense * 1e3:.1f} ms "
        f"-> sparse is {t_dense / t_sparse:.1f}x faster (same kernel, rulebook cached)")
    assert err_dense < 1e-4, "sparse convolution differs from the dense convolution"
    say("selftest passed")
    return results
