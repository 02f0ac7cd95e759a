"""Training-time degradations of a real RGB-D sensor, applied to a batch on the device.

A network trained on one renderer's clouds must not rely on that renderer's particular noise,
completeness or colours. :func:`sensor_noise` perturbs each observed cloud the way real data
differs from clean renderings; the labels (pose, model points) are unchanged, since the object
has not moved:

* **depth noise**: every point moves along its viewing ray (the camera is at the origin, so
  the ray is the point's direction) by a Gaussian of ``depth_sigma_m`` — the error of a
  structured-light / time-of-flight depth value — plus an isotropic Gaussian of
  ``point_sigma_m`` (lateral pixel jitter, calibration);
* **holes**: with probability ``p_hole`` the points nearest to one random point of the cloud,
  a uniform fraction up to ``hole_fraction`` of it, are removed (invalid): missing depth on
  dark or specular patches, or an occluder the mask did not cut away;
* **colour**: per sample, a gain per channel uniform in ``1 +- rgb_gain`` and a brightness
  offset uniform in ``+- rgb_offset``, clipped to [0, 1] (white balance, exposure).

Every amount 0 turns that part off (:meth:`SensorNoise.off`). A hole never removes more than
``hole_fraction`` of the points and never the centre point itself, so a cloud keeps at least one
valid point.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from ssconv_jax.common.config import ConfigError, ConfigMixin

__all__ = ["SensorNoise", "sensor_noise"]


@dataclasses.dataclass(frozen=True)
class SensorNoise(ConfigMixin):
    """Amounts of :func:`sensor_noise` (metres, fractions; see the module docstring)."""

    depth_sigma_m: float = 0.002
    point_sigma_m: float = 0.001
    p_hole: float = 0.5
    hole_fraction: float = 0.25
    rgb_gain: float = 0.15
    rgb_offset: float = 0.08

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"SensorNoise.{f.name}: must be a finite number >= 0, got {v!r}")
        for name in ("p_hole", "hole_fraction", "rgb_gain"):
            if getattr(self, name) > 1:
                raise ConfigError(f"SensorNoise.{name}: must be <= 1, got {getattr(self, name)!r}")

    @staticmethod
    def off() -> SensorNoise:
        """No degradation (the clouds exactly as read)."""
        return SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def active(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in dataclasses.fields(self))


def _holes(points, valid, key, p_hole: float, hole_fraction: float):
    """valid (B, N) with, per sample with probability ``p_hole``, the k nearest points to a
    random valid point removed, k = floor(u * hole_fraction * n_valid), u ~ U(0, 1)."""
    kc, kf, kp = jax.random.split(key, 3)
    b, n = valid.shape
    # a random valid point per sample (Gumbel-max over the valid points)
    score = jnp.where(valid, jax.random.gumbel(kc, (b, n)), -jnp.inf)
    centre = jnp.take_along_axis(points, jnp.argmax(score, 1)[:, None, None], 1)  # (B, 1, 3)
    dist = jnp.where(valid, jnp.linalg.norm(points - centre, axis=-1), jnp.inf)
    n_valid = jnp.sum(valid, 1)
    k = jnp.floor(jax.random.uniform(kf, (b,)) * hole_fraction * n_valid).astype(jnp.int32)
    k = jnp.where(jax.random.uniform(kp, (b,)) < p_hole, k, 0)
    rank = jnp.argsort(jnp.argsort(dist, axis=1), axis=1)  # 0: the centre; invalid points last
    # ranks 1..k go (the centre's k nearest neighbours); the centre itself always stays
    return valid & ~((rank >= 1) & (rank <= k[:, None]))


def sensor_noise(batch: dict, key, noise: SensorNoise, points_key: str = "points",
                 valid_key: str = "valid_points") -> dict:
    """``batch`` with its clouds degraded (points (B, N, 3) metres in the camera frame, rgb
    (B, N, 3) in [0, 1], ``valid_key`` (B, N) bool); labels untouched. Pure: same key, same
    output."""
    if not noise.active:
        return batch
    kd, kp, kh, kg, ko = jax.random.split(key, 5)
    pts, valid = batch[points_key], jnp.asarray(batch[valid_key], bool)
    b, n, _ = pts.shape
    ray = pts / jnp.maximum(jnp.linalg.norm(pts, axis=-1, keepdims=True), 1e-6)
    pts = pts + ray * noise.depth_sigma_m * jax.random.normal(kd, (b, n, 1), pts.dtype)
    pts = pts + noise.point_sigma_m * jax.random.normal(kp, (b, n, 3), pts.dtype)
    out = dict(batch, **{points_key: pts})
    if noise.p_hole > 0 and noise.hole_fraction > 0:
        out[valid_key] = _holes(pts, valid, kh, noise.p_hole, noise.hole_fraction)
    if "rgb" in batch and (noise.rgb_gain > 0 or noise.rgb_offset > 0):
        gain = 1 + jax.random.uniform(kg, (b, 1, 3), minval=-noise.rgb_gain, maxval=noise.rgb_gain)
        off = jax.random.uniform(ko, (b, 1, 1), minval=-noise.rgb_offset, maxval=noise.rgb_offset)
        out["rgb"] = jnp.clip(batch["rgb"] * gain + off, 0.0, 1.0)
    return out
