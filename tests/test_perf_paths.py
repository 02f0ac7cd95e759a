"""The fast paths of the pipeline compute what the plain ones do: the per-rulebook "auto"
dataflow, and the sort + scatter deduplication of dilating rulebooks (vs jnp.unique)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssconv_jax.conv import apply_rulebook
from ssconv_jax.neighbors import _EMPTY, _unique_sorted, conv_rulebook
from ssconv_jax.sparse import SparseTensor


def _st(seed=0, n=30, cap=40, grid=10, c=3):
    r = np.random.default_rng(seed)
    coords = np.unique(r.integers(0, grid, (n + 20, 3)), axis=0)[:n]
    return SparseTensor.from_coords(coords, r.normal(size=(len(coords), c)).astype(np.float32),
                                    (grid,) * 3, capacity=cap)


@pytest.mark.parametrize("mode, expect", [("submanifold", "table"), ("dilating", "gather_scatter")])
def test_auto_dataflow_per_rulebook(mode, expect):
    st = _st()
    rb = conv_rulebook(st, 3, mode, out_capacity=1000)
    k = jax.random.normal(jax.random.PRNGKey(0), (3, 3, 3, 3, 4))
    auto = apply_rulebook(st.features, rb, k, "auto")
    np.testing.assert_array_equal(auto, apply_rulebook(st.features, rb, k, expect))
    np.testing.assert_allclose(auto, apply_rulebook(st.features, rb, k, "segment_sum"), atol=1e-5)
    with pytest.raises(ValueError, match="dataflow"):
        apply_rulebook(st.features, rb, k, "nope")


@pytest.mark.parametrize("size", [5, 40, 200])
def test_unique_sorted_matches_jnp_unique(size):
    r = np.random.default_rng(size)
    keys = r.integers(0, 60, 150).astype(np.int32)
    keys[r.random(150) < 0.3] = _EMPTY
    got, n = jax.jit(_unique_sorted, static_argnums=1)(jnp.asarray(keys), size)
    want = np.unique(keys[keys != _EMPTY])
    assert int(n) == len(want)
    np.testing.assert_array_equal(got[: min(size, len(want))], want[:size])
    assert np.all(np.asarray(got[len(want):]) == _EMPTY)
