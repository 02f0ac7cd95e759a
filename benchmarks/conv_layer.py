"""Issue 2 benchmark: one SS-Conv layer on voxelised object surfaces, against dense baselines.

Objects: trimesh primitives and composed shapes (box, cylinder, sphere, capsule, torus, mug,
table, dumbbell), randomly rotated, scaled so the longest extent is 0.25-0.3 m, surface-sampled
densely (``trimesh.sample.sample_surface``, 16 points per voxel face area) and quantised to the
unique 5 mm voxels of a 0.32 m cube (64^3).

Measured side by side (medians over repeats, after a warm-up call that compiles):

(a) ours, submanifold, rulebook cached: every dataflow, on the stacked batch (B, capacity) and
    on the flat batch (all objects in one SparseTensor, batch index folded into the x key with
    one empty slab between objects);
(b) ours including the rulebook build (and the rulebook build alone); ``default``: what a user
    writes first, ``sparse_conv(st, K)`` with no tuning (default rulebook and dataflow), on the
    flat and on the stacked batch, and the stacked batch folded (``fold_batch``: convolved as one
    tensor of its active rows, capacity measured once, then unfolded: ``stacked/folded``);
(c) ST-Conv: the same kernel as ``lax.conv_general_dilated`` on the dense 64^3 grid, timed at a
    small batch and scaled linearly to the full batch;
(d) e3nn-jax's experimental ``voxel_convolution.ConvolutionFlax`` (same irreps, lmax 3
    harmonics, 3^3 lattice), timed at a small batch and scaled;
(e) spconv 2.x ``SubMConv3d`` on CPU (torch, one thread), same kernel: max error against ours,
    time with its rulebook cached (indice_key), uncached, and its rulebook op (get_indice_pairs),
    each timed back to back; its uncached call also runs in (b)'s round robin, so that it is
    timed under the same conditions as the defaults there (each call after another workload).

Then sweeps (flat batch, default dataflow, 64 channels): time vs number of active sites and
time vs grid size at a fixed set of objects. Results go to ``benchmarks/results/conv_layer.json``
and ``conv_layer.png``.

Like the ``ssconv-jax`` command, the script restarts itself with transparent huge pages for
XLA:CPU's large buffers (``ssconv_jax.restart_with_hugepages``; ``SSCONV_JAX_SYSTEM_MALLOC=1``:
glibc's defaults). ``--retain-host-memory`` also makes the process keep its freed host memory
(``ssconv_jax.retain_host_memory``). The JSON's ``machine.host_memory`` says which.

    python3 benchmarks/conv_layer.py --quick     # a few minutes
    python3 benchmarks/conv_layer.py             # full (under ~15 min on 2 cores)
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
if __name__ == "__main__":  # before jax starts: benchmarks/README.md, "Huge pages"
    from ssconv_jax.common.host_memory import restart_with_hugepages

    restart_with_hugepages()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import trimesh  # noqa: E402
from plain12_table import host_memory_info, recorded_path  # noqa: E402
from trimesh.transformations import random_rotation_matrix, rotation_matrix  # noqa: E402

import ssconv_jax as ss  # noqa: E402
from ssconv_jax.common.host_memory import retain_host_memory  # noqa: E402
from ssconv_jax.core.conv import DEFAULT_DATAFLOW  # noqa: E402
from ssconv_jax.core.rulebook import build_policy  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
VOXEL = 0.005  # metres


def log(msg: str) -> None:
    print(msg, flush=True)


# ----------------------------------------------------------------------------------- objects
def make_shapes() -> dict[str, trimesh.Trimesh]:
    """Unit-size primitives and composed shapes (rescaled per sample)."""
    tm = trimesh.creation
    shapes = {
        "box": tm.box(extents=(1.0, 0.45, 0.25)),
        "cylinder": tm.cylinder(radius=0.14, height=1.0, sections=48),
        "sphere": tm.icosphere(subdivisions=4, radius=0.5),
        "capsule": tm.capsule(height=0.8, radius=0.1, count=[32, 32]),
        "torus": tm.torus(major_radius=0.4, minor_radius=0.08),
    }
    body = tm.cylinder(radius=0.22, height=0.7, sections=48)
    handle = tm.torus(major_radius=0.15, minor_radius=0.04)
    handle.apply_transform(rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.27, 0, 0])
    shapes["mug"] = trimesh.util.concatenate([body, handle])
    parts = [tm.box(extents=(1.0, 0.6, 0.05))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg = tm.cylinder(radius=0.035, height=0.5)
            leg.apply_translation([sx * 0.42, sy * 0.24, -0.27])
            parts.append(leg)
    shapes["table"] = trimesh.util.concatenate(parts)
    bar = tm.cylinder(radius=0.05, height=0.7)
    balls = [tm.icosphere(3, radius=0.16), tm.icosphere(3, radius=0.16)]
    balls[0].apply_translation([0, 0, 0.38])
    balls[1].apply_translation([0, 0, -0.38])
    shapes["dumbbell"] = trimesh.util.concatenate([bar, *balls])
    return shapes


def voxelise(mesh, rng, grid=64, extent=(0.25, 0.3), density=16.0, visible=True) -> np.ndarray:
    """Unique voxel indices (N, 3) int32 of a randomly rotated, rescaled mesh surface.

    ``visible``: keep only the camera-facing half (face normals against the +z viewing
    direction), which is what a depth camera, and so the pose networks, actually see; the
    whole closed surface (``visible=False``) has about twice the sites.
    """
    m = mesh.copy()
    m.apply_transform(random_rotation_matrix(rng.random(3)))
    m.apply_scale(rng.uniform(*extent) / m.extents.max())
    m.apply_translation(-m.bounds.mean(0))
    n = int(m.area / VOXEL**2 * density)
    pts, faces = trimesh.sample.sample_surface(m, n, seed=int(rng.integers(1 << 31)))
    if visible:
        pts = pts[m.face_normals[faces][:, 2] < 0]
    idx = np.floor(pts / VOXEL + grid / 2).astype(np.int64)
    idx = idx[np.all((idx >= 0) & (idx < grid), axis=1)]
    return np.unique(idx, axis=0).astype(np.int32)


def neighbours_per_site(coords: np.ndarray) -> float:
    keys = set(map(tuple, coords.tolist()))
    r = (-1, 0, 1)
    n = sum((x + a, y + b, z + c) in keys for (x, y, z) in keys for a in r for b in r for c in r)
    return n / len(coords)


# ------------------------------------------------------------------------- sparse tensors
def round_up(n: int, m: int = 256) -> int:
    return int(-(-n // m) * m)


def stacked(objs, feats, grid, irreps, cap=None) -> ss.SparseTensor:
    """(B, capacity) stacked batch, one object per sample."""
    cap = cap or round_up(max(len(c) for c in objs))
    sts = [ss.SparseTensor.from_coords(c, f, (grid,) * 3, irreps, capacity=cap)
           for c, f in zip(objs, feats, strict=True)]
    return jax.tree.map(lambda *x: jnp.stack(x), *sts)


def flat(objs, feats, grid, irreps) -> ss.SparseTensor:
    """All objects in one SparseTensor: object b at x + b * (grid + 1) (an empty slab between
    objects, so 3^3 windows never reach across), rows in key order."""
    coords = np.concatenate([c + np.array([b * (grid + 1), 0, 0], np.int32) for b, c in enumerate(objs)])
    f = np.concatenate(feats)
    n = len(coords)
    shape = (len(objs) * (grid + 1), grid, grid)
    return ss.SparseTensor.from_coords(coords, f, shape, irreps, capacity=round_up(n, 1024))


# --------------------------------------------------------------------------------- timing
def timed(calls, repeats=5, warmup=1):
    """{name: call} (a blocking call without arguments) timed round-robin, one call of each per
    round after ``warmup`` rounds (compile), so that load changes hit all alike: per name the
    median / min seconds."""
    for _ in range(warmup):
        for call in calls.values():
            call()
    ts = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            t = time.perf_counter()
            call()
            ts[name].append(time.perf_counter() - t)
    return {name: {"median_s": float(np.median(v)), "min_s": float(np.min(v)), "repeats": repeats}
            for name, v in ts.items()}


def bench(fn, *args, repeats=5, warmup=1):
    """Median / min seconds of fn(*args) (blocked) after ``warmup`` calls (compile)."""
    return timed({"": lambda: jax.block_until_ready(fn(*args))}, repeats, warmup)[""]


def torch_bench(fn, repeats=5, warmup=1):
    return timed({"": fn}, repeats, warmup)[""]


def matmul_gflops(repeats: int) -> dict:
    out = {}
    mm = jax.jit(lambda a, b: a @ b)
    for name, (m, k, n) in {"square_2048": (2048, 2048, 2048), "skinny_65536x64x64": (65536, 64, 64)}.items():
        a = jax.random.normal(jax.random.key(0), (m, k), jnp.float32)
        b = jax.random.normal(jax.random.key(1), (k, n), jnp.float32)
        t = bench(mm, a, b, repeats=max(repeats, 3))
        out[name] = {"shape": [m, k, n], **t, "gflops": 2 * m * k * n / t["median_s"] / 1e9}
    return out


# ------------------------------------------------------------------------------ baselines
def st_conv(dense, kernel):
    return jax.lax.conv_general_dilated(dense, kernel, (1, 1, 1), "SAME",
                                        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))


def e3nn_voxel_conv(irreps, dense, repeats):
    import e3nn_jax as e3nn
    from e3nn_jax.experimental.voxel_convolution import ConvolutionFlax

    conv = ConvolutionFlax(irreps_out=e3nn.Irreps(irreps), irreps_sh=e3nn.Irreps("0e+1o+2e+3o"),
                           diameter=3.0, num_radial_basis=2, steps=(1.0, 1.0, 1.0))
    x = e3nn.IrrepsArray(e3nn.Irreps(irreps), dense)
    params = conv.init(jax.random.key(0), x)
    f = jax.jit(lambda p, a: conv.apply(p, a).array)
    return bench(f, params, x, repeats=repeats)


def spconv_calls(objs, feats, grid, kernel):
    """spconv SubMConv3d with our kernel: blocking calls without arguments, {"cached" (its
    rulebook reused through indice_key), "uncached", "rulebook" (its own get_indice_pairs op
    alone), "output" (features, numpy), "output_flipped" (with the spatially flipped kernel,
    a sensitivity check)}."""
    import spconv.pytorch as spconv
    import spconv.pytorch.ops as ops
    import torch

    torch.set_num_threads(1)  # spconv 2.3.8 CPU gives wrong values with more threads
    c_in, c_out = kernel.shape[-2], kernel.shape[-1]
    bc = np.concatenate([np.concatenate([np.full((len(c), 1), b, np.int32), c], 1)
                         for b, c in enumerate(objs)])
    f = torch.from_numpy(np.concatenate(feats))
    idx = torch.from_numpy(bc)
    conv = spconv.SubMConv3d(c_in, c_out, 3, bias=False, indice_key="subm0")
    with torch.no_grad():  # ours is DHWIO (kx, ky, kz, in, out); spconv wants (out, kx, ky, kz, in)
        conv.weight.copy_(torch.from_numpy(np.ascontiguousarray(np.transpose(np.asarray(kernel),
                                                                             (4, 0, 1, 2, 3)))))

    def fresh():
        return spconv.SparseConvTensor(f, idx, [grid] * 3, len(objs))

    with torch.no_grad():
        indice_dict = conv(fresh()).indice_dict

    @torch.no_grad()
    def cached():
        x = fresh()
        x.indice_dict = indice_dict
        return conv(x)

    @torch.no_grad()
    def uncached():
        return conv(fresh())

    @torch.no_grad()
    def rulebook():  # what an uncached call builds first: spconv's own rulebook op
        return ops.get_indice_pairs(idx, len(objs), [grid] * 3, conv.algo, [3] * 3, [1] * 3,
                                    [1] * 3, [1] * 3, [0] * 3, subm=True)

    @torch.no_grad()
    def output_flipped():
        w0 = conv.weight.clone()
        conv.weight.copy_(torch.flip(w0, dims=(1, 2, 3)))
        try:
            return conv(fresh()).features.numpy()
        finally:
            conv.weight.copy_(w0)

    return {"cached": cached, "uncached": uncached, "rulebook": rulebook,
            "output": lambda: uncached().features.numpy(), "output_flipped": output_flipped}


def spconv_check_and_time(calls, ours_rows, repeats):
    """Max |spconv - ours| (and with the flipped kernel, which must NOT match) and spconv's
    cached / uncached / rulebook times, each timed alone (back to back)."""
    err = float(np.abs(calls["output"]() - ours_rows).max())
    err_flipped = float(np.abs(calls["output_flipped"]() - ours_rows).max())
    t_cached = torch_bench(calls["cached"], repeats)
    t_uncached = torch_bench(calls["uncached"], repeats)
    t_rulebook = torch_bench(calls["rulebook"], repeats)
    return {"max_abs_err": err, "max_abs_err_flipped_kernel": err_flipped,
            "max_abs_out": float(np.abs(ours_rows).max()),
            "cached": t_cached, "uncached": t_uncached,
            "rulebook_median_s": t_rulebook["median_s"], "rulebook": t_rulebook, "torch_threads": 1,
            "version": _version("spconv")}


def _version(pkg: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(pkg)
    except Exception:
        return None


# ------------------------------------------------------------------------------- sections
def run_layer(mults, objs, args, rng, res) -> dict:
    irreps = ss.steerable_irreps(mults)
    import e3nn_jax as e3nn

    C = e3nn.Irreps(irreps).dim
    B = len(objs)
    log(f"\n=== irreps {irreps} ({C} channels), batch {B} ===")
    w = jnp.asarray(rng.standard_normal(ss.num_basis(irreps, irreps, 3)).astype(np.float32))
    K = ss.steerable_kernel(w, irreps, irreps, 3)
    feats = [rng.standard_normal((len(c), C)).astype(np.float32) for c in objs]
    st_b = stacked(objs, feats, args.grid, irreps)
    st_f = flat(objs, feats, args.grid, irreps)
    rb_fn = jax.jit(lambda s: ss.conv_rulebook(s))
    rb_b, rb_f = rb_fn(st_b), rb_fn(st_f)
    pairs = int(np.asarray(rb_f.counts).sum())
    assert pairs == int(np.asarray(rb_b.counts).sum())
    n_sites = int(sum(len(c) for c in objs))
    flops = 2.0 * pairs * C * C
    out = {"irreps": str(irreps), "channels": C, "batch": B, "sites": n_sites, "pairs": pairs,
           "flops": flops, "capacity_stacked": st_b.capacity, "capacity_flat": st_f.capacity,
           "rulebook_overflow": bool(np.any(rb_b.overflow)) or bool(rb_f.overflow), "ours": {}}
    # per-offset pair lists compacted to the largest non-centre offset (the centre of a
    # submanifold rulebook is the identity and has no list): less padded work per offset
    tight = ss.tight_pair_capacity(rb_f)
    rb_t = jax.jit(lambda s: ss.conv_rulebook(s, pair_capacity=tight))(st_f)
    out["pair_capacity_tight"] = tight
    out["rulebook_overflow"] = out["rulebook_overflow"] or bool(rb_t.overflow)
    reps = args.repeats
    ref = None
    for layout, st, rb in (("flat", st_f, rb_f), ("flat-tight", st_f, rb_t), ("stacked", st_b, rb_b)):
        for df in ss.DATAFLOWS:
            if df == "segment_sum" and args.quick and layout == "stacked":
                continue
            if layout == "flat-tight" and df == "table":  # the table does not use pair lists
                continue
            f = jax.jit(lambda F, r, k, df=df: ss.apply_rulebook(F, r, k, df))
            t = bench(f, st.features, rb, K, repeats=reps)
            t["gflops"] = flops / t["median_s"] / 1e9
            out["ours"][f"{layout}/{df}"] = t
            log(f"  ours {layout:7s} {df:15s} cached rulebook: {t['median_s'] * 1e3:8.1f} ms "
                f"(min {t['min_s'] * 1e3:.1f})  {t['gflops']:.1f} GFLOP/s")
            if layout == "stacked" and df == DEFAULT_DATAFLOW:
                y = np.asarray(f(st.features, rb, K))
                ref = np.concatenate([y[b, : len(c)] for b, c in enumerate(objs)])
    # (b) rulebook build, alone and with the conv (the tight lists cost a compaction pass)
    t = bench(jax.jit(lambda s: ss.conv_rulebook(s, pair_capacity=tight)), st_f, repeats=reps)
    out["ours"]["flat-tight/rulebook"] = t
    log(f"  ours flat-tight rulebook build {t['median_s'] * 1e3:8.1f} ms (pair_capacity {tight})")
    for layout, st in (("flat", st_f), ("stacked", st_b)):
        t = bench(rb_fn, st, repeats=reps)
        out["ours"][f"{layout}/rulebook"] = t
        best = min((v for k, v in out["ours"].items() if k.startswith(layout + "/") and
                    k.split("/")[1] in ss.DATAFLOWS), key=lambda v: v["median_s"])
        best_df = [k for k, v in out["ours"].items() if v is best][0].split("/")[1]
        g = jax.jit(lambda s, k, df=best_df: ss.sparse_conv(s, k, dataflow=df).features)
        t2 = bench(g, st, K, repeats=reps)
        t2["dataflow"] = best_df
        out["ours"][f"{layout}/with_rulebook"] = t2
        log(f"  ours {layout:7s} rulebook build {t['median_s'] * 1e3:8.1f} ms; conv incl. rulebook "
            f"({best_df}) {t2['median_s'] * 1e3:8.1f} ms")
    # the untuned default, rulebook included: sparse_conv(st, K) as a user first writes it; A/B
    # against the previous rulebook build (every sample vmapped, lists merged in the conv),
    # timed interleaved (one call of each per round) so that load changes hit both alike
    g = jax.jit(lambda s, k: ss.sparse_conv(s, k).features)
    with build_policy("vmapped"):
        g_old = jax.jit(lambda s, k: ss.sparse_conv(s, k).features)
        ys_old = {lay: np.asarray(g_old(st, K)) for lay, st in (("flat", st_f), ("stacked", st_b))}
    runs = {f"{lay}/{key}": (lambda fn=fn, st=st: jax.block_until_ready(fn(st, K)))
            for key, fn in (("default", g), ("default_vmapped_build", g_old))
            for lay, st in (("flat", st_f), ("stacked", st_b))}
    # the stacked batch folded into one tensor of its active rows (capacity measured once, as
    # a user would), convolved, and unfolded: what the README advises for large batches
    cap_fold = ss.fold_batch(st_b)[0].capacity
    out["capacity_folded"] = cap_fold

    @jax.jit
    def g_fold(s, k):
        folded, fold = ss.fold_batch(s, capacity=cap_fold)
        return fold.unfold(ss.sparse_conv(folded, k, irreps_out=s.irreps)).features

    runs["stacked/folded"] = lambda: jax.block_until_ready(g_fold(st_b, K))
    # spconv uncached joins the same round robin, so that it runs under the same conditions
    # (each call after another workload, caches cold) as ours; it is also timed alone below
    spc = None
    if not args.no_spconv:
        try:
            spc = spconv_calls(objs, feats, args.grid, K)
            runs["spconv/uncached"] = spc["uncached"]
        except Exception as e:
            out["spconv"] = {"error": repr(e)}
            log(f"  spconv skipped: {e!r}")
    for key, t in timed(runs, repeats=reps).items():
        if key.startswith("spconv/"):
            out["spconv_uncached_interleaved"] = t
            log(f"  spconv uncached, in the same round robin     {t['median_s'] * 1e3:8.1f} ms")
            continue
        out["ours"][key] = t
        log(f"  ours {key:30s} sparse_conv(st, K), incl. rulebook {t['median_s'] * 1e3:8.1f} ms")
    out["vmapped_build_max_abs_diff"] = {
        lay: float(np.abs(np.asarray(g(st, K)) - ys_old[lay]).max())
        for lay, st in (("flat", st_f), ("stacked", st_b))}
    log(f"  default vs the vmapped build: max |diff| {out['vmapped_build_max_abs_diff']}")
    out["folded_max_abs_diff"] = float(np.abs(np.asarray(g_fold(st_b, K)) - np.asarray(g(st_b, K))).max())
    log(f"  stacked folded vs stacked default: max |diff| {out['folded_max_abs_diff']}")
    y = np.asarray(g(st_b, K))
    out["default_equals_reference"] = bool(np.array_equal(
        np.concatenate([y[b, : len(c)] for b, c in enumerate(objs)]), ref))
    # (c) dense ST-Conv and (d) e3nn at a small batch, scaled linearly
    nb = args.dense_batch
    dense = stacked(objs[:nb], feats[:nb], args.grid, irreps).to_dense()
    t = bench(jax.jit(st_conv), dense, K, repeats=max(1, reps // 2))
    out["st_conv"] = {**t, "measured_batch": nb, "scaled_median_s": t["median_s"] * B / nb,
                      "flops_dense": 2.0 * B * args.grid**3 * 27 * C * C}
    log(f"  ST-Conv dense lax.conv 64^3 batch {nb}: {t['median_s'] * 1e3:.0f} ms -> scaled to batch {B}: "
        f"{out['st_conv']['scaled_median_s']:.2f} s")
    if not args.no_e3nn:
        try:
            t = e3nn_voxel_conv(irreps, dense, max(1, reps // 2))
            out["e3nn"] = {**t, "measured_batch": nb, "scaled_median_s": t["median_s"] * B / nb}
            log(f"  e3nn ConvolutionFlax batch {nb}: {t['median_s'] * 1e3:.0f} ms -> scaled: "
                f"{out['e3nn']['scaled_median_s']:.2f} s")
        except Exception as e:  # haiku missing etc.
            out["e3nn"] = {"error": repr(e)}
            log(f"  e3nn skipped: {e!r}")
    if spc is not None:
        try:
            out["spconv"] = spconv_check_and_time(spc, ref, reps)
            s = out["spconv"]
            log(f"  spconv SubMConv3d: max|spconv - ours| = {s['max_abs_err']:.2e} (|out| max "
                f"{s['max_abs_out']:.1f}; flipped kernel: "
                f"{s['max_abs_err_flipped_kernel']:.1f}); cached {s['cached']['median_s'] * 1e3:.1f} ms, "
                f"uncached "
                f"{s['uncached']['median_s'] * 1e3:.1f} ms, rulebook {s['rulebook_median_s'] * 1e3:.1f} ms")
        except Exception as e:
            out["spconv"] = {"error": repr(e)}
            log(f"  spconv skipped: {e!r}")
    res["layers"].append(out)
    return out


def _sweep_kernel(rng):
    """The 64-channel (4,4,4,4) steerable kernel both sweeps time."""
    irreps = ss.steerable_irreps((4, 4, 4, 4))
    K = ss.steerable_kernel(jnp.asarray(rng.standard_normal(ss.num_basis(irreps, irreps, 3)),
                                        jnp.float32), irreps, irreps, 3)
    return irreps, irreps.dim, K


_RULEBOOK = jax.jit(lambda s: ss.conv_rulebook(s))
_CONV = jax.jit(lambda F, r, k: ss.apply_rulebook(F, r, k))


def _time_point(st, K, repeats) -> dict:
    """One sweep point: median conv time with a cached rulebook, and the rulebook build."""
    rb = _RULEBOOK(st)
    t = bench(_CONV, st.features, rb, K, repeats=repeats)
    tr = bench(_RULEBOOK, st, repeats=repeats)
    return {"sites": int(st.num_active), "pairs": int(np.asarray(rb.counts).sum()),
            "conv_median_s": t["median_s"], "rulebook_median_s": tr["median_s"]}


def sweep_sites(pool, args, rng, res):
    irreps, C, K = _sweep_kernel(rng)
    mean = np.mean([len(c) for c in pool])
    targets = [16e3, 64e3, 128e3] if args.quick else [16e3, 32e3, 64e3, 128e3, 192e3, 256e3]
    log(f"\n=== time vs active sites (flat batch, {DEFAULT_DATAFLOW}, {C} ch) ===")
    rows = []
    for target in targets:
        n_obj = max(1, int(round(target / mean)))
        objs = [pool[i % len(pool)] for i in range(n_obj)]
        feats = [rng.standard_normal((len(c), C)).astype(np.float32) for c in objs]
        r = {"objects": n_obj, **_time_point(flat(objs, feats, args.grid, irreps), K, args.sweep_repeats)}
        rows.append(r)
        n = r["sites"]
        log(f"  {n_obj:3d} objects, {n:7d} sites: conv {r['conv_median_s'] * 1e3:8.1f} ms "
            f"({r['conv_median_s'] / n * 1e9:.0f} ns/site), rulebook {r['rulebook_median_s'] * 1e3:7.1f} ms")
    s = np.array([r["sites"] for r in rows], float)
    for key in ("conv_median_s", "rulebook_median_s"):
        y = np.array([r[key] for r in rows])
        A = np.stack([s, np.ones_like(s)], 1)
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        pred = A @ coef
        r2 = 1 - np.sum((y - pred) ** 2) / np.sum((y - y.mean()) ** 2)
        res[f"sites_fit_{key}"] = {"slope_s_per_site": float(coef[0]), "intercept_s": float(coef[1]),
                                   "r2": float(r2)}
    res["sweep_sites"] = rows


def sweep_grid(pool, args, rng, res):
    irreps, C, K = _sweep_kernel(rng)
    objs64 = pool[: args.grid_objects]
    feats = [rng.standard_normal((len(c), C)).astype(np.float32) for c in objs64]
    grids = [64, 128] if args.quick else [64, 128, 256]
    log(f"\n=== time vs grid size, {len(objs64)} objects fixed (flat batch, {DEFAULT_DATAFLOW}) ===")
    rows = []
    for g in grids:
        objs = [c + (g - 64) // 2 for c in objs64]  # same voxels, centred in the larger grid
        r = {"grid": g, **_time_point(flat(objs, feats, g, irreps), K, args.sweep_repeats)}
        rows.append(r)
        log(f"  grid {g:3d}^3, {r['sites']} sites: conv {r['conv_median_s'] * 1e3:8.1f} ms, rulebook "
            f"{r['rulebook_median_s'] * 1e3:7.1f} ms")
    res["sweep_grid"] = rows


# --------------------------------------------------------------------------------- report
def summarise(res) -> list[str]:
    mm = res["matmul"]["square_2048"]["gflops"]
    lines = [f"dense f32 matmul 2048^3: {mm:.1f} GFLOP/s; skinny (65536x64)@(64x64): "
             f"{res['matmul']['skinny_65536x64x64']['gflops']:.1f} GFLOP/s",
             "times are medians (ST-Conv / e3nn measured at a small batch and scaled linearly)"]
    hdr = (f"{'layer':>5s} {'sites':>7s} {'pairs':>8s} {'ours best':>24s} {'GF/s':>6s} {'%mm':>5s} "
           f"{'+rulebook':>9s} {'rulebook':>8s} {'ST-Conv':>8s} {'e3nn':>8s} {'spconv':>8s} "
           f"{'spc rb':>7s} {'xST':>6s} {'xe3nn':>6s} {'/spc':>5s} {'rb/spc':>6s} {'tight rb/spc':>12s}")
    lines.append(hdr)
    summary = []
    defaults = [f"{'ch':>5s} {'flat default':>12s} {'stacked default':>14s} {'spconv uncached':>14s} "
                f"{'flat/spc':>10s} {'stacked/spc':>13s} {'stacked/flat':>15s} "
                f"{'vmapped build: flat':>20s} {'stacked':>8s} {'stacked/flat':>13s} "
                f"{'stacked folded':>15s} {'folded/flat':>12s} "
                f"{'alone: ours +rb':>16s} {'spconv':>7s} {'ratio':>6s}"]
    for L in res["layers"]:
        ours = {k: v for k, v in L["ours"].items() if k.split("/")[1] in ss.DATAFLOWS}
        bk, best = min(ours.items(), key=lambda kv: kv[1]["median_s"])
        t = best["median_s"]
        lay = bk.split("/")[0].split("-")[0]  # "flat-tight" shares flat's rulebook timings
        with_rb = L["ours"][f"{lay}/with_rulebook"]["median_s"]
        rb = L["ours"][f"{lay}/rulebook"]["median_s"]
        rb_tight = L["ours"].get("flat-tight/rulebook", {}).get("median_s", float("nan"))
        st = L["st_conv"]["scaled_median_s"]
        e3 = L.get("e3nn", {}).get("scaled_median_s", float("nan"))
        sp = L.get("spconv", {}).get("cached", {}).get("median_s", float("nan"))
        sprb = L.get("spconv", {}).get("rulebook_median_s", float("nan"))
        gf = L["flops"] / t / 1e9
        d_flat = L["ours"]["flat/default"]["median_s"]
        d_stk = L["ours"]["stacked/default"]["median_s"]
        sp_alone = L.get("spconv", {}).get("uncached", {}).get("median_s", float("nan"))
        # spconv in the defaults' round robin (same conditions); runs before it had none
        sp_unc = L.get("spconv_uncached_interleaved", {}).get("median_s", sp_alone)
        o_flat = L["ours"].get("flat/default_vmapped_build", {}).get("median_s", float("nan"))
        o_stk = L["ours"].get("stacked/default_vmapped_build", {}).get("median_s", float("nan"))
        d_fold = L["ours"].get("stacked/folded", {}).get("median_s", float("nan"))
        defaults.append(f"{L['channels']:5d} {d_flat * 1e3:10.0f}ms {d_stk * 1e3:12.0f}ms "
                        f"{sp_unc * 1e3:12.0f}ms {d_flat / sp_unc:10.2f} {d_stk / sp_unc:13.2f} "
                        f"{d_stk / d_flat:15.2f} {o_flat * 1e3:18.0f}ms {o_stk * 1e3:6.0f}ms "
                        f"{o_stk / o_flat:13.2f} {d_fold * 1e3:13.0f}ms {d_fold / d_flat:12.2f} "
                        f"{with_rb * 1e3:14.0f}ms {sp_alone * 1e3:5.0f}ms {with_rb / sp_alone:6.2f}")
        row = {"channels": L["channels"], "best": bk, "default_flat_s": d_flat,
               "default_stacked_s": d_stk, "spconv_uncached_s": sp_unc,
               "default_flat_over_spconv_uncached": d_flat / sp_unc,
               "default_stacked_over_spconv_uncached": d_stk / sp_unc,
               "default_stacked_over_flat": d_stk / d_flat,
               "vmapped_build_flat_s": o_flat, "vmapped_build_stacked_s": o_stk,
               "vmapped_build_stacked_over_flat": o_stk / o_flat,
               "stacked_folded_s": d_fold, "stacked_folded_over_flat": d_fold / d_flat,
               "spconv_uncached_alone_s": sp_alone,
               "flat_with_rulebook_alone_over_spconv_alone": with_rb / sp_alone,
               "ours_s": t, "gflops": gf,
               "pct_matmul": gf / mm,
               "with_rulebook_s": with_rb, "rulebook_s": rb, "st_conv_s": st, "e3nn_s": e3,
               "spconv_s": sp, "spconv_rulebook_s": sprb, "x_st_conv": st / t, "x_e3nn": e3 / t,
               "ours_over_spconv": t / sp, "rulebook_over_spconv": rb / sprb,
               "rulebook_tight_s": rb_tight, "rulebook_tight_over_spconv": rb_tight / sprb}
        summary.append(row)
        lines.append(
            f"{L['channels']:5d} {L['sites']:7d} {L['pairs']:8d} {bk + ' ' + f'{t * 1e3:.0f}ms':>24s} "
            f"{gf:6.1f} {100 * gf / mm:4.0f}% {with_rb * 1e3:7.0f}ms {rb * 1e3:6.0f}ms {st:7.1f}s "
            f"{e3:7.1f}s {sp * 1e3:6.0f}ms {sprb * 1e3:5.0f}ms {st / t:6.0f} {e3 / t:6.0f} "
            f"{t / sp:5.2f} {rb / sprb:6.2f} {rb_tight / sprb:12.2f}")
    res["summary"] = summary
    lines.append("xST / xe3nn: how many times faster ours is; /spc: ours time over spconv's (cached); "
                 "rb/spc: our rulebook build (default full-length pair lists) over spconv's; "
                 "tight rb/spc: the same with the tight, compacted lists of 'ours best'")
    lines += ["", "untuned default sparse_conv(st, K), rulebook included, vs spconv uncached "
              "(its rulebook included), timed in one round robin (one call of each in turn); "
              "'alone': ours (best dataflow, rulebook included) and spconv uncached, each timed "
              "back to back:", *defaults]
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="few repeats, smaller sweeps (a few minutes)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--grid", type=int, default=64)
    p.add_argument("--mults", default="4,8", help="irreps multiplicities per layer: 4 -> (4,4,4,4)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats (default 5, quick 3)")
    p.add_argument("--dense-batch", type=int, default=1, help="batch for ST-Conv / e3nn (scaled)")
    p.add_argument("--grid-objects", type=int, default=8, help="objects in the grid-size sweep")
    p.add_argument("--no-spconv", action="store_true")
    p.add_argument("--no-e3nn", action="store_true")
    p.add_argument("--no-sweeps", action="store_true")
    p.add_argument("--surface", choices=("visible", "closed"), default="visible",
                   help="voxelise the camera-facing half of each surface (default, what a depth "
                        "camera sees) or the whole closed surface")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(RESULTS, "conv_layer.json"))
    p.add_argument("--retain-host-memory", action="store_true",
                   help="call ssconv_jax.retain_host_memory() first (benchmarks/README)")
    args = p.parse_args(argv)
    if args.retain_host_memory and not retain_host_memory():
        p.error("--retain-host-memory: not in effect (not glibc, or SSCONV_JAX_SYSTEM_MALLOC set)")
    args.repeats = args.repeats or (3 if args.quick else 5)
    args.sweep_repeats = 2 if args.quick else 3
    t0 = time.time()
    rng = np.random.default_rng(args.seed)
    res = {"config": {**vars(args), "out": recorded_path(args.out)},  # no machine paths
           "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                       "processor": platform.processor(), "python": platform.python_version(),
                       "jax": jax.__version__, "jax_backend": jax.default_backend(),
                       "e3nn_jax": _version("e3nn-jax"), "torch": _version("torch"),
                       "spconv": _version("spconv"), **host_memory_info(),
                       "date": datetime.datetime.now().isoformat(timespec="seconds"),
                       "loadavg_start": list(os.getloadavg())},
           "default_dataflow": DEFAULT_DATAFLOW, "layers": []}
    log(f"ssconv_jax conv_layer benchmark ({'quick' if args.quick else 'full'}); jax {jax.__version__}, "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    shapes = list(make_shapes().values())
    n_pool = args.batch
    log(f"voxelising {n_pool} objects ...")
    pool = [voxelise(shapes[i % len(shapes)], rng, args.grid, visible=args.surface == "visible")
            for i in range(n_pool)]
    objs = pool[: args.batch]
    counts = [len(c) for c in objs]
    nps = [neighbours_per_site(c) for c in objs[: len(shapes)]]
    res["objects"] = {"names": [list(make_shapes())[i % len(shapes)] for i in range(args.batch)],
                      "sites": counts, "total_sites": int(sum(counts)),
                      "neighbours_per_site_first_shapes": nps}
    log(f"  active sites per object: min {min(counts)}, median {int(np.median(counts))}, max {max(counts)}; "
        f"total {sum(counts)}; neighbours per site (incl. itself) {np.mean(nps):.1f}")
    log("dense matmul reference ...")
    res["matmul"] = matmul_gflops(args.repeats)
    for k, v in res["matmul"].items():
        log(f"  matmul {k}: {v['gflops']:.1f} GFLOP/s")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    for m in args.mults.split(","):
        run_layer((int(m),) * 4, objs, args, rng, res)
        with open(args.out, "w") as fh:  # each finished layer survives a killed run
            json.dump(res, fh, indent=1, default=float)
    if not args.no_sweeps:
        sweep_sites(pool, args, rng, res)
        sweep_grid(pool, args, rng, res)
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["total_runtime_s"] = time.time() - t0
    log("\n" + "\n".join(summarise(res)))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(res, fh, indent=1, default=float)
    png = os.path.splitext(args.out)[0] + ".png"
    from conv_layer_plot import plot  # matplotlib only here

    plot(res, png)
    log(f"\nwrote {args.out} and {png} in {res['total_runtime_s']:.0f} s")


if __name__ == "__main__":
    main()
