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

import jax.numpy as jnp
import numpy as np

from ssconv_jax.sparse import SparseTensor
from ssconv_jax.voxelize import lookup_sites

__all__ = ["tensor_to_point", "trilinear_interpolate"]

_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)), np.int32)  # (8, 3)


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


def tensor_to_point(levels: Sequence[SparseTensor], points, origin, voxel_sizes: Sequence[float],
                    valid=None):
    """Per-point features of all levels, concatenated (one sample; vmap for a batch).

    Args:
        levels: SparseTensors whose grids share ``origin`` (pooling by 2 keeps the origin).
        points: (N, 3) metres, in the frame of the grids.
        origin: (3,) grid origin, metres.
        voxel_sizes: the voxel size of each level, metres (static).
        valid: optional (N,) bool; invalid points get zero features.

    Returns:
        (N, sum_k C_k) features, levels in order (irreps = the levels' irreps concatenated).
    """
    if len(levels) != len(voxel_sizes):
        raise ValueError(f"voxel_sizes: {len(voxel_sizes)} sizes for {len(levels)} levels")
    out = []
    for st, vs in zip(levels, voxel_sizes, strict=True):
        f, _ = trilinear_interpolate(st, (points - origin) / vs, valid)
        out.append(f)
    return jnp.concatenate(out, axis=-1)
