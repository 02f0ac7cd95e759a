"""masked_mean against numpy on hand-made masks."""

import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.reductions import masked_mean


def test_masked_mean_all_axes_and_per_row():
    x = np.arange(12, dtype=np.float32).reshape(3, 4)
    valid = np.array([[1, 1, 0, 0], [0, 0, 0, 0], [1, 0, 0, 1]], bool)
    assert float(masked_mean(x, valid)) == np.mean(x[valid])
    per_row = np.asarray(masked_mean(x, valid, axis=1))
    np.testing.assert_allclose(per_row, [0.5, 0.0, (8 + 11) / 2])  # an empty row gives 0, not NaN


def test_masked_mean_keeps_trailing_dimensions():
    pts = np.random.default_rng(0).normal(size=(2, 5, 3)).astype(np.float32)
    valid = np.array([[1, 1, 1, 0, 0], [1, 0, 0, 0, 0]], bool)
    got = np.asarray(masked_mean(jnp.asarray(pts), valid, axis=1))
    np.testing.assert_allclose(got, [pts[0, :3].mean(0), pts[1, 0]], rtol=1e-6)
