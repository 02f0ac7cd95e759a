"""Points <-> voxels: voxelisation of clouds into a SparseTensor (mean features, site lookup)
and Tensor-to-Point, the interpolation of sparse feature levels back at the points.

Voxelisation. A grid is described by its ``origin`` (3,) metres (corner of voxel (0, 0, 0)), ``voxel_size``
(metres) and ``spatial_shape``: voxel i spans [origin + i v, origin + (i + 1) v), centre at
origin + (i + 0.5) v. The pose networks centre the grid on the cloud's centroid, so grid
rotations of the cloud about its centroid permute voxels exactly (see equivariance.py).

Tensor-to-Point. Trilinear interpolation from the 8 voxel centres around each point, over active sites only
(weights of inactive corners are dropped and the rest renormalised). The voxel containing the
point is always one of the 8 corners with weight >= 1/8, and it is active at every level of a
backbone (pooling keeps every occupied parent), so the weights never vanish. The weights are
symmetric under the cube's rotations, so interpolation commutes with grid rotations exactly.
"""

from __future__ import annotations

import contextlib
import itertools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.checks import as_irreps
from ssconv_jax.core.keys import EMPTY_KEY, decode_keys, encode_keys, in_grid
from ssconv_jax.core.rulebook import dense_row_lookup, uses_dense_lookup
from ssconv_jax.core.sparse import SparseTensor

__all__ = ["COMBINES", "INTERPOLATIONS", "LOOKUPS", "RGB_MEAN", "VoxelGrid", "interpolation_path",
           "lookup_sites", "nearest3_interpolate", "point_features", "tensor_to_point",
           "trilinear_interpolate", "voxelize"]

RGB_MEAN = (0.485, 0.456, 0.406)


class VoxelGrid(NamedTuple):
    """Result of :func:`voxelize` (arrays gain a leading batch axis under ``vmap``).

    st: the SparseTensor (capacity rows, features = mean of the points in each voxel).
    point_row: (N,) int32 row of each point's voxel, or -1 (invalid / outside the grid).
    origin: (3,) grid origin, metres.
    n_dropped: () int32 valid points that fell outside the grid or had a non-finite coordinate
        (counted, never silent).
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
        valid: (N,) bool; invalid points are ignored (padding of fixed-size clouds). Valid points
            with a NaN / inf coordinate are dropped and counted in ``n_dropped`` (they neither
            move the centroid nor collapse the cloud).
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
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    points = jnp.where(finite[:, None], points, 0.0)
    usable = valid & finite
    if center is None:
        w = usable.astype(points.dtype)
        center = jnp.sum(points * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1.0)
    origin = center - 0.5 * jnp.asarray(shape, points.dtype) * voxel_size
    idx = jnp.floor((points - origin) / voxel_size).astype(jnp.int32)
    inside = in_grid(idx, shape)
    ok = usable & inside
    keys = encode_keys(idx, ok, shape)  # the rulebooks' int32 keys
    order = jnp.argsort(keys)
    sk = keys[order]
    new = jnp.concatenate([sk[:1] != EMPTY_KEY, (sk[1:] != sk[:-1]) & (sk[1:] != EMPTY_KEY)])
    seg = jnp.cumsum(new) - 1  # row of each sorted point
    n_sites = jnp.sum(new)
    seg = jnp.where((sk != EMPTY_KEY) & (seg < cap), seg, cap)  # cap = dropped
    cnt = jax.ops.segment_sum(jnp.ones((n,), features.dtype), seg, num_segments=cap + 1)[:cap]
    fsum = jax.ops.segment_sum(features[order], seg, num_segments=cap + 1)[:cap]
    mask = cnt > 0
    feats = fsum / jnp.maximum(cnt, 1.0)[:, None]
    site_key = jnp.full((cap + 1,), EMPTY_KEY, jnp.int32).at[seg].min(sk)[:cap]
    coords = jnp.where(mask[:, None], decode_keys(site_key, shape), jnp.asarray(shape, jnp.int32))
    feats = jnp.where(mask[:, None], feats, 0)
    row_sorted = jnp.where(seg < cap, seg, -1).astype(jnp.int32)
    point_row = jnp.zeros((n,), jnp.int32).at[order].set(row_sorted)
    st = SparseTensor(coords, feats, mask, n_sites > cap, irreps, shape)
    n_dropped = jnp.sum(valid & ~ok).astype(jnp.int32)
    return VoxelGrid(st, point_row, origin, n_dropped)


def lookup_sites(st: SparseTensor, coords):
    """Row of each query coordinate (..., 3) int32 in one (unbatched) ``st``, or -1 if inactive.

    On grids small enough for the rulebooks' dense lookup (``rulebook.uses_dense_lookup``): one
    scatter of the rows into a dense grid and one gather per query (no sort). Otherwise sort +
    searchsorted on int32 keys, like the rulebooks. Same result either way; queries outside the
    grid give -1.
    """
    shape = st.spatial_shape
    keys = encode_keys(st.coords, st.mask, shape)
    if _PATH[-1][1] == "auto" and uses_dense_lookup(shape, st.capacity):
        return dense_row_lookup(keys, coords, shape, -1)
    return _lookup_sorted(keys, coords, shape)


def _lookup_sorted(keys, coords, shape):
    """:func:`lookup_sites` by sorting the keys and searching the queries."""
    order = jnp.argsort(keys).astype(jnp.int32)
    sk = keys[order]
    inside = in_grid(coords, shape)
    q = encode_keys(coords, inside, shape)
    pos = jnp.minimum(jnp.searchsorted(sk, q), sk.shape[0] - 1)
    hit = (sk[pos] == q) & inside
    return jnp.where(hit, order[pos], -1)


# ----------------------------------------------------------------------------- Tensor-to-Point
_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)), np.int32)  # (8, 3)
_BLOCK = np.array(list(itertools.product((-1, 0, 1), repeat=3)), np.int32)  # (27, 3)

#: How the K weighted rows of every point are summed: "gather" gathers (N, K, C) rows and
#: contracts the weights; "matrix" scatters the weights into an (N, capacity) interpolation
#: matrix and multiplies it with the (capacity, C) features (backward: its transpose times the
#: cotangent, instead of a scatter-add of (N, K, C) rows onto few rows, which is slow on
#: XLA:CPU); "auto" takes "matrix" up to MATRIX_MAX_ROWS rows, "gather" beyond (where the
#: matrix is mostly zeros). Same result to float rounding.
COMBINES = ("auto", "gather", "matrix")
#: Largest capacity for which "auto" builds the interpolation matrix (measured at 256 points,
#: batch 16, forward + backward: at 32-112 rows the matrix took 1-2.5 ms against 7-76 ms for the
#: gather; at 240-560 rows 11-12 ms against 2.5-3.6 ms).
MATRIX_MAX_ROWS = 128
#: Site lookups of :func:`lookup_sites`: "auto" (dense grid where small enough) or "sorted".
LOOKUPS = ("auto", "sorted")
_PATH = [("auto", "auto")]


@contextlib.contextmanager
def interpolation_path(combine: str = "auto", lookup: str = "auto"):
    """Within the block, interpolations without an explicit ``combine`` sum their corners with
    ``combine`` (:data:`COMBINES`) and :func:`lookup_sites` finds sites with ``lookup``
    (:data:`LOOKUPS`). Outside any block both are "auto"; ("gather", "sorted") is the previous
    implementation, kept selectable for A/B measurements. Same results to float rounding. Read
    when a function is traced: a compiled function keeps the path it was traced with."""
    if combine not in COMBINES:
        raise ValueError(f"combine: unknown {combine!r}; choose one of {COMBINES}")
    if lookup not in LOOKUPS:
        raise ValueError(f"lookup: unknown {lookup!r}; choose one of {LOOKUPS}")
    _PATH.append((combine, lookup))
    try:
        yield
    finally:
        _PATH.pop()


def _combine(features, rows, w, combine: str | None):
    """(N, C) = sum_k w[:, k] features[rows[:, k]] for rows (N, K) (-1: none, with w = 0)."""
    combine = _PATH[-1][0] if combine is None else combine
    if combine not in COMBINES:
        raise ValueError(f"combine: unknown {combine!r}; choose one of {COMBINES}")
    cap = features.shape[0]
    if combine == "auto":
        combine = "matrix" if cap <= MATRIX_MAX_ROWS else "gather"
    if combine == "gather":
        return jnp.einsum("nk,nkc->nc", w, features[jnp.maximum(rows, 0)])
    n = rows.shape[0]
    cols = jnp.where(rows >= 0, rows, cap)  # column cap collects the "none" entries
    m = jnp.zeros((n, cap + 1), w.dtype).at[jnp.arange(n)[:, None], cols].add(w)
    return m[:, :cap] @ features


def trilinear_interpolate(st: SparseTensor, grid_points, valid=None, combine: str | None = None):
    """Features (N, C) at continuous grid positions ``grid_points`` (N, 3) of one sample.

    ``grid_points`` are in voxel units of ``st``'s grid: position g lies in voxel floor(g),
    whose centre is floor(g) + 0.5. Points whose 8 corners are all inactive (or ``valid``
    False) get zero features. ``combine``: how the corners are summed (:data:`COMBINES`;
    None: the one of :func:`interpolation_path`). Returns (features (N, C), weight_sum (N,)).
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
    return _combine(st.features, rows, w, combine), wsum


def nearest3_interpolate(st: SparseTensor, grid_points, valid=None, k: int = 3,
                         combine: str | None = None):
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
    return _combine(st.features, jnp.where(w > 0, r, -1), w, combine), n_used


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
