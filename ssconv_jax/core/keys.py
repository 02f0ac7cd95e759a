"""Coordinate keys: voxel coordinates on a static grid encoded as sortable int32 scalars.

Rulebooks (``rulebook.py``) and voxelisation (``point_voxel.py``) both sort and search these keys;
padding rows carry ``EMPTY_KEY``, which sorts after every real key and matches none.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["EMPTY_KEY", "decode_keys", "encode_keys", "unique_sorted_keys"]

EMPTY_KEY = int(np.iinfo(np.int32).max)  # key of padding rows: sorts last, matches nothing


def encode_keys(coords, valid, shape):
    """int32 keys (i * Y + j) * Z + k of ``coords`` (..., 3) on a grid of ``shape``; EMPTY_KEY
    where ``valid`` is False."""
    X, Y, Z = shape
    key = (coords[..., 0] * Y + coords[..., 1]) * Z + coords[..., 2]
    return jnp.where(valid, key, EMPTY_KEY).astype(jnp.int32)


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
    pos = jnp.cumsum(first, dtype=jnp.int32) - 1
    pos = jnp.where(first & (pos < size), pos, size)  # size = dropped (a spare slot)
    out = jnp.full((size + 1,), EMPTY_KEY, jnp.int32).at[pos].set(sk, mode="promise_in_bounds")
    return out[:size], jnp.sum(first, dtype=jnp.int32)
