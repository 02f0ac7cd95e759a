"""Point clouds -> SparseTensor: voxelisation with mean features, and site lookup.

A grid is described by its ``origin`` (3,) metres (corner of voxel (0, 0, 0)), ``voxel_size``
(metres) and ``spatial_shape``: voxel i spans [origin + i v, origin + (i + 1) v), centre at
origin + (i + 0.5) v. The pose networks centre the grid on the cloud's centroid, so grid
rotations of the cloud about its centroid permute voxels exactly (see equivariance.py).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ssconv_jax._checks import as_irreps
from ssconv_jax.neighbors import _EMPTY, _decode, _encode
from ssconv_jax.sparse import SparseTensor

__all__ = ["RGB_MEAN", "VoxelGrid", "lookup_sites", "point_features", "voxelize"]

RGB_MEAN = (0.485, 0.456, 0.406)


class VoxelGrid(NamedTuple):
    """Result of :func:`voxelize` (arrays gain a leading batch axis under ``vmap``).

    st: the SparseTensor (capacity rows, features = mean of the points in each voxel).
    point_row: (N,) int32 row of each point's voxel, or -1 (invalid / outside the grid).
    origin: (3,) grid origin, metres.
    n_dropped: () int32 valid points that fell outside the grid (counted, never silent).
    """

    st: SparseTensor
    point_row: jax.Array
    origin: jax.Array
    n_dropped: jax.Array


def point_features(rgb, valid=None):
    """Per-point input features (N, 4) = [1, R - 0.485, G - 0.456, B - 0.406] (RGB in [0, 1]);
    zero on invalid points. Irreps ``4x0e`` (colour is rotation invariant)."""
    f = jnp.concatenate([jnp.ones(rgb.shape[:-1] + (1,), rgb.dtype), rgb - jnp.asarray(RGB_MEAN)], -1)
    return f if valid is None else jnp.where(valid[..., None], f, 0)


def voxelize(points, features, valid, voxel_size: float, spatial_shape=(64, 64, 64), center=None,
             capacity: int | None = None, irreps=None) -> VoxelGrid:
    """Voxelise one cloud (vmap for a batch); jit-compatible, static shapes.

    Args:
        points: (N, 3) metres. features: (N, C) per-point features, averaged per voxel.
        valid: (N,) bool; invalid points are ignored (padding of fixed-size clouds).
        voxel_size: metres (static float). spatial_shape: static grid shape.
        center: (3,) the point mapped to the grid centre (default: centroid of the valid points).
        capacity: row capacity (default N, which can never overflow). A smaller one sets the
            overflow flag when the cloud occupies more voxels.
        irreps: feature type of ``features`` (default ``C x 0e``).

    Duplicate points of one voxel are averaged (so repeated points of a resampled cloud count
    with their multiplicity, as in the original).
    """
    points = jnp.asarray(points)
    n = points.shape[0]
    features = jnp.asarray(features)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if features.shape[:-1] != (n,):
        raise ValueError(f"features must have shape (N, C) with N = {n}, got {features.shape}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size}")
    irreps = as_irreps(f"{features.shape[-1]}x0e" if irreps is None else irreps, "irreps")
    if irreps.dim != features.shape[-1]:
        raise ValueError(f"features have {features.shape[-1]} channels, irreps {irreps} has {irreps.dim}")
    shape = tuple(int(s) for s in spatial_shape)
    cap = n if capacity is None else int(capacity)
    valid = jnp.asarray(valid, bool)
    if center is None:
        w = valid.astype(points.dtype)
        center = jnp.sum(points * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)
    origin = center - 0.5 * jnp.asarray(shape, points.dtype) * voxel_size
    idx = jnp.floor((points - origin) / voxel_size).astype(jnp.int32)
    inside = jnp.all((idx >= 0) & (idx < jnp.asarray(shape)), axis=-1)
    ok = valid & inside
    keys = _encode(idx, ok, shape)  # the rulebooks' int32 keys
    order = jnp.argsort(keys)
    sk = keys[order]
    new = jnp.concatenate([sk[:1] != _EMPTY, (sk[1:] != sk[:-1]) & (sk[1:] != _EMPTY)])
    seg = jnp.cumsum(new) - 1  # row of each sorted point
    n_sites = jnp.sum(new)
    seg = jnp.where((sk != _EMPTY) & (seg < cap), seg, cap)  # cap = dropped
    cnt = jax.ops.segment_sum(jnp.ones((n,), features.dtype), seg, num_segments=cap + 1)[:cap]
    fsum = jax.ops.segment_sum(features[order], seg, num_segments=cap + 1)[:cap]
    mask = cnt > 0
    feats = fsum / jnp.maximum(cnt, 1.0)[:, None]
    site_key = jnp.full((cap + 1,), _EMPTY, jnp.int32).at[seg].min(sk)[:cap]
    coords = jnp.where(mask[:, None], _decode(site_key, shape), jnp.asarray(shape, jnp.int32))
    feats = jnp.where(mask[:, None], feats, 0)
    row_sorted = jnp.where(seg < cap, seg, -1).astype(jnp.int32)
    point_row = jnp.zeros((n,), jnp.int32).at[order].set(row_sorted)
    st = SparseTensor(coords, feats, mask, n_sites > cap, irreps, shape)
    n_dropped = jnp.sum(valid & ~inside).astype(jnp.int32)
    return VoxelGrid(st, point_row, origin, n_dropped)


def lookup_sites(st: SparseTensor, coords):
    """Row of each query coordinate (..., 3) int32 in one (unbatched) ``st``, or -1 if inactive.

    Sort + searchsorted on int32 keys, like the rulebooks; queries outside the grid give -1.
    """
    shape = st.spatial_shape
    keys = _encode(st.coords, st.mask, shape)
    order = jnp.argsort(keys).astype(jnp.int32)
    sk = keys[order]
    inside = jnp.all((coords >= 0) & (coords < jnp.asarray(shape)), axis=-1)
    q = _encode(coords, inside, shape)
    pos = jnp.minimum(jnp.searchsorted(sk, q), sk.shape[0] - 1)
    hit = (sk[pos] == q) & inside
    return jnp.where(hit, order[pos], -1)
