"""Coordinate keys: voxel coordinates on a static grid encoded as sortable int32 scalars.

Rulebooks (``rulebook.py``) and voxelisation (``point_voxel.py``) both sort and search these keys;
padding rows carry ``EMPTY_KEY``, which sorts after every real key and matches none.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["EMPTY_KEY", "decode_keys", "encode_keys", "in_grid", "prefix_count",
           "unique_sorted_keys"]

EMPTY_KEY = int(np.iinfo(np.int32).max)  # key of padding rows: sorts last, matches nothing


def encode_keys(coords, valid, shape):
    """int32 keys (i * Y + j) * Z + k of ``coords`` (..., 3) on a grid of ``shape``; EMPTY_KEY
    where ``valid`` is False."""
    X, Y, Z = shape
    key = (coords[..., 0] * Y + coords[..., 1]) * Z + coords[..., 2]
    return jnp.where(valid, key, EMPTY_KEY).astype(jnp.int32)


def in_grid(coords, shape):
    """Whether ``coords`` (..., 3) int (jax or numpy) lie on the grid ``shape``: (...,) bool,
    one comparison per axis. XLA:CPU fuses these into the op that reads them (a neighbour lookup's gather),
    where ``jnp.all`` over the last axis is a reduction of its own (the folded rulebook's
    lookup took twice as long with it; benchmarks/README.md)."""
    ok = None
    for axis, size in enumerate(shape):
        x = coords[..., axis]
        ok_axis = (x >= 0) & (x < size)
        ok = ok_axis if ok is None else ok & ok_axis
    return ok


def decode_keys(keys, shape):
    """Inverse of :func:`encode_keys`: (..., 3) int32 coordinates of ``keys``."""
    X, Y, Z = shape
    return jnp.stack([keys // (Y * Z), (keys // Z) % Y, keys % Z], axis=-1).astype(jnp.int32)


def unique_sorted_keys(keys, size: int):
    """The first ``size`` distinct keys ascending (padded with EMPTY_KEY, which is dropped) and
    the number of distinct keys. One sort and one scatter: ~4x faster than
    ``jnp.unique(size=...)`` at the sizes of a dilating rulebook (27 x capacity keys)."""
    sk = jnp.sort(keys)
    first = jnp.concatenate([sk[:1] != EMPTY_KEY, (sk[1:] != sk[:-1]) & (sk[1:] != EMPTY_KEY)])
    pos = prefix_count(first) - 1
    pos = jnp.where(first & (pos < size), pos, size)  # size = dropped (a spare slot)
    out = jnp.full((size + 1,), EMPTY_KEY, jnp.int32).at[pos].set(sk, mode="promise_in_bounds")
    return out[:size], jnp.sum(first, dtype=jnp.int32)


#: Block length of :func:`prefix_count`'s triangular matmuls.
PREFIX_BLOCK = 128


def prefix_count(flags):
    """Inclusive running count of ``flags`` (..., n) (bool or 0/1) along the last axis, int32:
    ``jnp.cumsum(flags, axis=-1, dtype=int32)``, the same integers.

    XLA:CPU lowers a cumsum to a reduce_window at ~12 ns per element (measured on (13, 104k)
    rulebook masks, where it was half of the pair-list compaction); here blocks of
    PREFIX_BLOCK are summed by a matmul with a triangular ones matrix and the block totals
    recursively, ~3x faster. Exact: float32 holds every integer below 2^24, and every partial
    sum is a count at most n. Other backends, or n >= 2^24, use ``jnp.cumsum``.
    """
    n = flags.shape[-1]
    if jax.default_backend() != "cpu" or n >= 2**24 or n == 0:
        return jnp.cumsum(flags, axis=-1, dtype=jnp.int32)
    return _cumsum_f32(flags.astype(jnp.float32)).astype(jnp.int32)


def _cumsum_f32(x):
    q = PREFIX_BLOCK
    n = x.shape[-1]
    tri = jnp.triu(jnp.ones((min(n, q),) * 2, jnp.float32))  # tri[i, j] = i <= j
    if n <= q:
        return jnp.matmul(x, tri, precision=jax.lax.Precision.HIGHEST)
    m = -(-n // q)
    lead = x.shape[:-1]
    xb = jnp.pad(x, [(0, 0)] * len(lead) + [(0, m * q - n)]).reshape(*lead, m, q)
    within = jnp.matmul(xb, tri, precision=jax.lax.Precision.HIGHEST)  # (..., m, q)
    tot = within[..., -1]
    before = _cumsum_f32(tot) - tot  # exclusive prefix of the block totals
    return (within + before[..., None]).reshape(*lead, m * q)[..., :n]
