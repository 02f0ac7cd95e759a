"""Equivariance checks as public API: grid rotations, rotating sparse tensors, assertions.

Rotations act on voxel coordinates about the grid centre, c' = R (c - m) + m' with
m = (shape - 1) / 2, and on features by D(R) = ``irreps.D_from_matrix(R)`` (f' = D f).
For the 24 rotations of the cube this permutes voxels exactly, so a network built from this
package must commute with them to float precision.
"""

from __future__ import annotations

import functools
import itertools
from typing import Callable, Sequence

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.basis import steerable_basis
from ssconv_jax.core.sparse import SparseTensor

__all__ = [
    "assert_equivariant",
    "basis_equivariance_error",
    "equivariance_error",
    "grid_rotations",
    "rotate_sparse",
]


@functools.lru_cache(maxsize=None)
def _grid_rotations() -> np.ndarray:
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            m = np.zeros((3, 3), np.int32)
            m[np.arange(3), perm] = signs
            if round(np.linalg.det(m)) == 1:
                mats.append(m)
    return np.stack(mats)


def grid_rotations() -> np.ndarray:
    """The 24 proper rotations of the cubic grid, (24, 3, 3) int32; index 0 is the identity."""
    return _grid_rotations().copy()


def rotate_sparse(st: SparseTensor, R) -> SparseTensor:
    """``st`` rotated by a grid rotation R (3, 3): coordinates about the grid centre, features
    by D(R). Padding rows stay padding. Works on stacked batches too."""
    R = np.asarray(R)
    Ri = np.rint(R).astype(np.int64)
    if not np.allclose(R, Ri) or not np.allclose(Ri @ Ri.T, np.eye(3)):
        raise ValueError("R must be one of the 24 grid rotations (a signed permutation matrix)")
    shape = np.asarray(st.spatial_shape)
    new_shape = tuple(int(s) for s in np.abs(Ri) @ shape)
    # 2c - (s - 1) is an integer, so rotate doubled coordinates
    c2 = 2 * st.coords - (shape - 1)
    new = (jnp.einsum("ij,...j->...i", jnp.asarray(Ri, jnp.int32), c2)
           + (np.asarray(new_shape) - 1)) // 2
    new = jnp.where(st.mask[..., None], new, jnp.asarray(new_shape, jnp.int32)).astype(jnp.int32)
    D = st.irreps.D_from_matrix(jnp.asarray(R, jnp.float32)).astype(st.features.dtype)
    feats = jnp.einsum("ij,...j->...i", D, st.features)
    return SparseTensor(new, feats, st.mask, st.overflow, st.irreps, new_shape)


def _rotate_output(y, R):
    if isinstance(y, SparseTensor):
        return rotate_sparse(y, R)
    if isinstance(y, e3nn.IrrepsArray):
        D = y.irreps.D_from_matrix(jnp.asarray(R, jnp.float32)).astype(y.array.dtype)
        return e3nn.IrrepsArray(y.irreps, jnp.einsum("ij,...j->...i", D, y.array))
    raise TypeError(f"outputs must be SparseTensor or IrrepsArray, got {type(y).__name__}")


def _as_comparable(y):
    if isinstance(y, SparseTensor):
        return y.to_dense()
    return y.array


def equivariance_error(
    fn: Callable,
    st: SparseTensor,
    rotations: Sequence | None = None,
) -> dict:
    """Largest |fn(R st) - R fn(st)| over the rotations (default: all 24 grid rotations).

    ``fn`` maps a SparseTensor to a SparseTensor, an IrrepsArray, or a tuple / list of them
    (rotated by D of their irreps; invariant outputs are ``0e`` IrrepsArrays). Sparse outputs
    are compared densified, so row order does not matter. Returns
    {"max_abs": float, "max_rel": float, "per_rotation": [float, ...]}, relative errors being
    taken against the largest |output|.
    """
    rotations = grid_rotations() if rotations is None else np.asarray(rotations)
    base = fn(st)
    base_leaves = base if isinstance(base, (tuple, list)) else (base,)
    scale = max(float(jnp.max(jnp.abs(_as_comparable(b)))) for b in base_leaves)
    errs = []
    for R in rotations:
        out = fn(rotate_sparse(st, R))
        out_leaves = out if isinstance(out, (tuple, list)) else (out,)
        e = 0.0
        for a, b in zip(out_leaves, base_leaves, strict=True):
            e = max(e, float(jnp.max(jnp.abs(_as_comparable(a) - _as_comparable(_rotate_output(b, R))))))
        errs.append(e)
    m = max(errs)
    return {"max_abs": m, "max_rel": m / max(scale, 1e-30), "per_rotation": errs}


def assert_equivariant(fn: Callable, st: SparseTensor, rotations=None, atol: float = 1e-4,
                       rtol: float = 1e-4) -> dict:
    """Raise AssertionError unless ``fn`` commutes with the rotations (see equivariance_error).
    Passes when max_abs <= atol or max_rel <= rtol; returns the error dict."""
    err = equivariance_error(fn, st, rotations)
    if not (err["max_abs"] <= atol or err["max_rel"] <= rtol):
        worst = int(np.argmax(err["per_rotation"]))
        raise AssertionError(
            f"not equivariant: max abs error {err['max_abs']:.3e}, relative {err['max_rel']:.3e} "
            f"(worst rotation index {worst}); tolerances atol={atol}, rtol={rtol}"
        )
    return err


def basis_equivariance_error(irreps_in, irreps_out, key=None, n_rotations: int = 8,
                             n_points: int = 64, kernel_size: int = 3, **basis_kwargs) -> float:
    """max |B(R x) - D_out(R) B(x) D_in(R)^T| over random continuous rotations and points."""
    key = jax.random.PRNGKey(0) if key is None else key
    kr, kx = jax.random.split(key)
    Rs = e3nn.rand_matrix(kr, (n_rotations,))
    x = jax.random.normal(kx, (n_points, 3)) * (kernel_size - 1) / 2
    irreps_in, irreps_out = e3nn.Irreps(irreps_in), e3nn.Irreps(irreps_out)
    b = steerable_basis(irreps_in, irreps_out, x, kernel_size, **basis_kwargs)
    err = 0.0
    for R in Rs:
        br = steerable_basis(irreps_in, irreps_out, x @ R.T, kernel_size, **basis_kwargs)
        Do, Di = irreps_out.D_from_matrix(R), irreps_in.D_from_matrix(R)
        pred = jnp.einsum("ab,...bc,dc->...ad", Do, b, Di)
        err = max(err, float(jnp.max(jnp.abs(br - pred))))
    return err
