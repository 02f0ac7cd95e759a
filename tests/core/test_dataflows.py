"""The fast paths of the pipeline compute what the plain ones do: the per-rulebook "auto"
dataflow against the plain dataflows."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from ssconv_jax.core.conv import apply_rulebook
from ssconv_jax.core.rulebook import conv_rulebook
from ssconv_jax.core.sparse import SparseTensor


def _st(seed=0, n=30, cap=40, grid=10, c=3):
    r = np.random.default_rng(seed)
    coords = np.unique(r.integers(0, grid, (n + 20, 3)), axis=0)[:n]
    return SparseTensor.from_coords(coords, r.normal(size=(len(coords), c)).astype(np.float32),
                                    (grid,) * 3, capacity=cap)


@pytest.mark.parametrize("mode, expect", [("submanifold", "gather_scatter"),
                                          ("dilating", "gather_scatter")])
def test_auto_dataflow_per_rulebook(mode, expect):
    st = _st()
    rb = conv_rulebook(st, 3, mode, out_capacity=1000)
    k = jax.random.normal(jax.random.PRNGKey(0), (3, 3, 3, 3, 4))
    auto = apply_rulebook(st.features, rb, k, "auto")
    np.testing.assert_array_equal(auto, apply_rulebook(st.features, rb, k, expect))
    np.testing.assert_allclose(auto, apply_rulebook(st.features, rb, k, "segment_sum"), atol=1e-5)
    with pytest.raises(ValueError, match="dataflow"):
        apply_rulebook(st.features, rb, k, "nope")
