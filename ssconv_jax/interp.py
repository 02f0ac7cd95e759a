"""Tensor-to-Point: features of sparse voxel levels interpolated at arbitrary points.

Trilinear interpolation from the 8 voxel centres around each point, over active sites only
(weights of inactive corners are dropped and the rest renormalised). The voxel containing the
point is always one of the 8 corners with weight >= 1/8, and it is active at every level of a
backbone (pooling keeps every occupied parent), so the weights never vanish. The weights are
symmetric under the cube's rotations, so interpolation commutes with grid rotations exactly.
"""

from __future__ import annotations

import itertools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.sparse import SparseTensor
from ssconv_jax.voxelize import lookup_sites

__all__ = ["nearest3_interpolate", "tensor_to_point", "trilinear_interpolate"]

_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)), np.int32)  # (8, 3)
_BLOCK = np.array(list(itertools.product((-1, 0, 1), repeat=3)), np.int32)  # (27, 3)


def trilinear_interpolate(st: SparseTensor, grid_points, valid=None):
    """Features (N, C) at continuous grid positions ``grid_points`` (N, 3) of one sample.

    ``grid_points`` are in voxel units of ``st``'s grid: position g lies in voxel floor(g),
    whose centre is floor(g) + 0.5. Points whose 8 corners are all inactive (or ``valid``
    False) get zero features. Returns (features (N, C), weight_sum (N,)).
    """
    g = grid_points - 0.5
    base = jnp.floor(g).astype(jnp.int32)
    frac = g - base
    corners = base[:, None, :] + _CORNERS[None]  # (N, 8, 3)
    rows = lookup_sites(st, corners)  # (N, 8)
    w = jnp.prod(jnp.where(_CORNERS[None] == 1, frac[:, None, :], 1.0 - frac[:, None, :]), axis=-1)
    w = jnp.where(rows >= 0, w, 0.0)
    if valid is not None:
        w = jnp.where(valid[:, None], w, 0.0)
    wsum = jnp.sum(w, axis=-1)
    w = w / jnp.maximum(wsum, 1e-12)[:, None]
    f = st.features[jnp.maximum(rows, 0)]  # (N, 8, C)
    return jnp.einsum("nk,nkc->nc", w, f), wsum


def nearest3_interpolate(st: SparseTensor, grid_points, valid=None, k: int = 3):
    """The original's interpolation: inverse-distance weights of the ``k`` nearest active voxel
    centres, searched among the 27 voxels around the point's voxel (the original searches all
    sites; beyond 1.5 voxels its extra neighbours get small weights). Same arguments and
    returns as :func:`trilinear_interpolate` (weight_sum = number of neighbours used)."""
    base = jnp.floor(grid_points).astype(jnp.int32)
    cand = base[:, None, :] + _BLOCK[None]  # (N, 27, 3)
    rows = lookup_sites(st, cand)
    d = jnp.linalg.norm(cand + 0.5 - grid_points[:, None, :], axis=-1)
    d = jnp.where(rows >= 0, d, jnp.inf)
    neg, idx = jax.lax.top_k(-d, k)  # k nearest active candidates
    dist, r = -neg, jnp.take_along_axis(rows, idx, axis=1)
    w = jnp.where(jnp.isfinite(dist), 1.0 / jnp.maximum(dist, 1e-6), 0.0)
    if valid is not None:
        w = jnp.where(valid[:, None], w, 0.0)
    n_used = jnp.sum(w > 0, axis=-1)
    w = w / jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), 1e-12)
    f = st.features[jnp.maximum(r, 0)]
    return jnp.einsum("nk,nkc->nc", w, f), n_used


INTERPOLATIONS = {"trilinear": trilinear_interpolate, "nearest3": nearest3_interpolate}


def tensor_to_point(levels: Sequence[SparseTensor], points, origin, voxel_sizes: Sequence[float],
                    valid=None, method: str = "trilinear"):
    """Per-point features of all levels, concatenated (one sample; vmap for a batch).

    Args:
        levels: SparseTensors whose grids share ``origin`` (pooling by 2 keeps the origin).
        points: (N, 3) metres, in the frame of the grids.
        origin: (3,) grid origin, metres.
        voxel_sizes: the voxel size of each level, metres (static).
        valid: optional (N,) bool; invalid points get zero features.
        method: "trilinear" (default) or "nearest3" (the original's 3-NN inverse distance).

    Returns:
        (N, sum_k C_k) features, levels in order (irreps = the levels' irreps concatenated).
    """
    if len(levels) != len(voxel_sizes):
        raise ValueError(f"voxel_sizes: {len(voxel_sizes)} sizes for {len(levels)} levels")
    if method not in INTERPOLATIONS:
        raise ValueError(f"method: unknown {method!r}; choose one of {sorted(INTERPOLATIONS)}")
    out = []
    for st, vs in zip(levels, voxel_sizes, strict=True):
        f, _ = INTERPOLATIONS[method](st, (points - origin) / vs, valid)
        out.append(f)
    return jnp.concatenate(out, axis=-1)
