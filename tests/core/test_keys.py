"""Coordinate keys: encode/decode round trip, and the sort + scatter deduplication used by
dilating rulebooks against ``jnp.unique``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssconv_jax.core.keys import EMPTY_KEY, decode_keys, encode_keys, in_grid, unique_sorted_keys


def test_encode_decode_round_trip_and_order():
    shape = (5, 7, 3)
    coords = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    valid = np.arange(len(coords)) % 4 != 0
    keys = np.asarray(encode_keys(jnp.asarray(coords), jnp.asarray(valid), shape))
    assert keys.dtype == np.int32
    assert np.all(keys[~valid] == EMPTY_KEY)
    np.testing.assert_array_equal(np.asarray(decode_keys(jnp.asarray(keys[valid]), shape)), coords[valid])
    # raster order of the coordinates is the order of the keys, and EMPTY_KEY sorts last
    assert np.all(np.diff(keys[valid]) > 0)
    assert keys[valid].max() < EMPTY_KEY


@pytest.mark.parametrize("size", [5, 40, 200])
def testunique_sorted_keys_matches_jnp_unique(size):
    r = np.random.default_rng(size)
    keys = r.integers(0, 60, 150).astype(np.int32)
    keys[r.random(150) < 0.3] = EMPTY_KEY
    got, n = jax.jit(unique_sorted_keys, static_argnums=1)(jnp.asarray(keys), size)
    want = np.unique(keys[keys != EMPTY_KEY])
    assert int(n) == len(want)
    np.testing.assert_array_equal(got[: min(size, len(want))], want[:size])
    assert np.all(np.asarray(got[len(want):]) == EMPTY_KEY)


def test_in_grid_per_axis_bounds():
    """in_grid against a hand-written check: each axis on its own in [0, size), on a grid whose
    sizes differ per axis (so a swapped axis fails), batched coordinates."""
    shape = (3, 5, 2)
    r = np.random.default_rng(0)
    coords = r.integers(-2, 7, size=(4, 50, 3)).astype(np.int32)
    want = ((coords[..., 0] >= 0) & (coords[..., 0] < 3) & (coords[..., 1] >= 0)
            & (coords[..., 1] < 5) & (coords[..., 2] >= 0) & (coords[..., 2] < 2))
    assert 0 < want.sum() < want.size
    np.testing.assert_array_equal(in_grid(jnp.asarray(coords), shape), want)
    assert bool(in_grid(jnp.asarray([2, 4, 1]), shape)) and not bool(in_grid(jnp.asarray([2, 4, 2]), shape))
