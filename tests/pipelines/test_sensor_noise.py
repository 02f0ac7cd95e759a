"""Sensor degradations of training clouds (pipelines/sensor_noise.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssconv_jax.common.config import ConfigError
from ssconv_jax.pipelines.sensor_noise import SensorNoise
from ssconv_jax.pipelines.sensor_noise import sensor_noise as _sensor_noise

# jitted as in training (one compilation per case instead of op-by-op dispatch)
sensor_noise = jax.jit(_sensor_noise, static_argnums=2)


def _batch(b=8, n=256, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(b, n, 3)) * 0.05 + np.array([0.1, -0.05, 0.9])
    return {"points": jnp.asarray(pts, jnp.float32),
            "rgb": jnp.asarray(rng.uniform(size=(b, n, 3)), jnp.float32),
            "valid_points": jnp.ones((b, n), bool),
            "R": jnp.tile(jnp.eye(3), (b, 1, 1)), "t": jnp.zeros((b, 3))}


def test_off_returns_the_batch_unchanged():
    b = _batch()
    assert _sensor_noise(b, jax.random.PRNGKey(0), SensorNoise.off()) is b


def test_depth_noise_moves_points_along_their_rays():
    b = _batch()
    noise = SensorNoise(depth_sigma_m=0.004, point_sigma_m=0.0, p_hole=0.0, rgb_gain=0.0,
                        rgb_offset=0.0)
    out = sensor_noise(b, jax.random.PRNGKey(1), noise)
    d = np.asarray(out["points"] - b["points"])
    ray = np.asarray(b["points"]) / np.linalg.norm(np.asarray(b["points"]), axis=-1, keepdims=True)
    along = np.sum(d * ray, -1)
    lateral = np.linalg.norm(d - along[..., None] * ray, axis=-1)
    assert np.max(lateral) < 1e-6
    assert abs(np.std(along) - 0.004) < 0.0004
    np.testing.assert_array_equal(out["rgb"], b["rgb"])  # colour parts off
    for k in ("R", "t"):  # the labels never change
        np.testing.assert_array_equal(out[k], b[k])


def test_holes_remove_a_compact_patch_of_at_most_the_fraction():
    b = _batch(b=32)
    b["valid_points"] = b["valid_points"].at[:, 200:].set(False)  # padding stays invalid
    noise = SensorNoise(depth_sigma_m=0.0, point_sigma_m=0.0, p_hole=1.0, hole_fraction=0.4,
                        rgb_gain=0.0, rgb_offset=0.0)
    out = sensor_noise(b, jax.random.PRNGKey(2), noise)
    v0, v1 = np.asarray(b["valid_points"]), np.asarray(out["valid_points"])
    assert not np.any(v1 & ~v0)
    removed = (v0 & ~v1).sum(1)
    assert np.all(removed <= np.floor(0.4 * 200)) and removed.max() > 20
    pts = np.asarray(b["points"])
    for i in np.nonzero(removed > 1)[0]:
        gone, kept = pts[i][v0[i] & ~v1[i]], pts[i][v1[i]]
        # the hole is a ball about a kept point: every removed point is nearer to it than any
        # other kept point is
        to_gone = np.linalg.norm(kept[:, None] - gone[None], axis=-1).max(1)  # (kept,)
        to_kept = np.linalg.norm(kept[:, None] - kept[None], axis=-1)
        np.fill_diagonal(to_kept, np.inf)
        assert np.any(to_gone <= to_kept.min(1) + 1e-6)
    assert np.all(v1.sum(1) >= 1)


def test_no_hole_with_probability_zero_and_colour_stays_in_range():
    b = _batch()
    noise = SensorNoise(p_hole=0.0, rgb_gain=0.5, rgb_offset=0.3)
    out = sensor_noise(b, jax.random.PRNGKey(3), noise)
    np.testing.assert_array_equal(out["valid_points"], b["valid_points"])
    rgb = np.asarray(out["rgb"])
    assert rgb.min() >= 0 and rgb.max() <= 1 and not np.allclose(rgb, b["rgb"])
    # one gain per (sample, channel) and one offset per sample: colours stay ordered per channel
    i = np.argsort(np.asarray(b["rgb"])[0, :, 0])
    assert np.all(np.diff(rgb[0, i, 0]) >= -1e-6)


def test_same_key_same_output():
    b, key = _batch(), jax.random.PRNGKey(4)
    a1, a2 = sensor_noise(b, key, SensorNoise()), sensor_noise(b, key, SensorNoise())
    for k in a1:
        np.testing.assert_array_equal(a1[k], a2[k])


@pytest.mark.parametrize("field,value", [("depth_sigma_m", -0.001), ("p_hole", 1.5),
                                         ("rgb_gain", float("nan")), ("hole_fraction", True)])
def test_bad_amounts_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"SensorNoise.{field}"):
        SensorNoise(**{field: value})
