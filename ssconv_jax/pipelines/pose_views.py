"""Test-time view consensus: the network on several turned copies of each cloud, one pose out.

A network that is not exactly equivariant (the MLP head, the original's) answers a turned cloud
with a pose that is not the turned pose; where it is unsure (a near-symmetric view, a part that
decides the orientation seen at a new angle) the answers scatter. :class:`ViewConsensus` runs
the network on the cloud as observed and on ``n_views - 1`` copies turned by ``angle_deg``
about fixed axes through the cloud's centroid, turns each pose back, and keeps the *medoid*:
the pose that agrees best with the others (:func:`pose_medoid`). It samples the rotation group
around the identity and lets the answers vote, which is what an equivariant network does
exactly in one pass (for it every view gives the same pose, and the consensus is that pose).
Geometry only: no model, no ground truth, no property of any renderer.

Poses map the object frame to the camera: p = R m + t. Two poses are compared on the observed
points: each maps the cloud into its object frame, q = R^T (p - t), and their distance is the
mean |q_j - q_k| over the valid points (no model needed, so single clouds get it too).

:func:`consensus_apply` wraps a jitted eval apply ``apply(variables, points, rgb, valid,
obj_index) -> dict`` into one with the same call and outputs, ``R`` and ``t`` being the
consensus; the predictors and ``predict`` use it unchanged.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.common.config import ConfigError, ConfigMixin, check_min_int
from ssconv_jax.core.reductions import masked_mean

__all__ = ["ViewConsensus", "consensus_apply", "pose_medoid", "turn_clouds", "view_rotations"]


@dataclasses.dataclass(frozen=True)
class ViewConsensus(ConfigMixin):
    """The network on ``n_views`` views of each cloud, the medoid pose kept (module docstring).

    Attributes:
        n_views: network passes per cloud, the cloud as observed included (>= 2; each costs
            one forward pass, so inference is this many times slower).
        angle_deg: how far each other view is turned, about axes spread evenly over the sphere
            (:func:`view_rotations`), in (0, 90].
        truncate_m: distances between two views' poses count at most this much (metres) in
            the medoid's sum, so one wild view does not decide which of the others wins.
    """

    n_views: int = 5
    angle_deg: float = 15.0
    truncate_m: float = 0.02

    def __post_init__(self):
        check_min_int("ViewConsensus.n_views", self.n_views, 2)
        if not 0.0 < self.angle_deg <= 90.0:
            raise ConfigError(f"ViewConsensus.angle_deg: must be in (0, 90], got {self.angle_deg!r}")
        if not self.truncate_m > 0.0:
            raise ConfigError(f"ViewConsensus.truncate_m: must be > 0, got {self.truncate_m!r}")


def view_rotations(n_views: int, angle_deg: float) -> np.ndarray:
    """(n_views, 3, 3) float32: the identity, then turns by ``angle_deg`` about ``n_views - 1``
    axes spread evenly over the sphere (a Fibonacci lattice: deterministic, no seed)."""
    if n_views < 1:
        raise ValueError(f"n_views: must be >= 1, got {n_views}")
    n = n_views - 1
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / max(n, 1)
    phi = np.pi * (1.0 + 5.0 ** 0.5) * k
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    axes = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    a = np.deg2rad(angle_deg)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
    K = K - np.swapaxes(K, 1, 2)  # the cross-product matrices of the axes
    turns = np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * K @ K  # Rodrigues
    return np.concatenate([np.eye(3)[None], turns]).astype(np.float32)


def turn_clouds(points, valid, Q):
    """Clouds (B, N, 3) turned by each Q (K, 3, 3) about their valid points' centroid c:
    Q (p - c) + c, as (K, B, N, 3) (invalid points unchanged); also returns c (B, 3)."""
    c = masked_mean(points, valid, axis=1)
    moved = jnp.einsum("kij,bnj->kbni", Q, points - c[:, None]) + c[None, :, None]
    return jnp.where(valid[None, ..., None], moved, points[None]), c


def pose_medoid(R, t, points, valid, usable, truncate: float):
    """The medoid of K poses per cloud: R (B, K, 3, 3), t (B, K, 3), the observed cloud points
    (B, N, 3) / valid (B, N), usable (B, K) (views that may vote and win).

    The distance of poses j and k is the mean over valid points of |R_j^T (p - t_j) -
    R_k^T (p - t_k)|; the medoid minimises the sum over usable k of min(distance, truncate).
    Returns (R (B, 3, 3), t (B, 3), index (B,)); a cloud without a usable view keeps view 0.
    """
    q = jnp.einsum("bkji,bknj->bkni", R, points[:, None] - t[:, :, None])  # R_k^T (p - t_k)
    gap = jnp.sqrt(jnp.sum((q[:, :, None] - q[:, None]) ** 2, -1) + 1e-12)  # (B, K, K, N)
    dist = masked_mean(gap, jnp.broadcast_to(valid[:, None, None], gap.shape), axis=-1)
    cost = jnp.sum(jnp.where(usable[:, None, :], jnp.minimum(dist, truncate), 0.0), -1)
    cost = jnp.where(usable, cost, jnp.inf)
    index = jnp.where(jnp.any(usable, -1), jnp.argmin(cost, -1), 0)
    pick = functools.partial(jnp.take_along_axis, axis=1)
    return (pick(R, index[:, None, None, None])[:, 0], pick(t, index[:, None, None])[:, 0],
            index)


@functools.partial(jax.jit, static_argnames=("truncate",))
def _turn_back_and_pick(R, t, Q, c, points, valid, overflow, truncate: float):
    """Views' poses (K, B, ...) of clouds turned by Q about c, turned back and reduced to the
    medoid: the turned cloud is Q (p - c) + c, so its pose (R', t') is (Q^T R', Q^T (t' - c) + c)
    for the cloud itself. A view that overflowed a capacity does not vote (view 0's overflow is
    the caller's to report)."""
    R = jnp.einsum("kji,kbjl->bkil", Q, R)
    t = jnp.einsum("kji,kbj->bki", Q, t - c[None]) + c[:, None]
    usable = ~jnp.swapaxes(overflow, 0, 1)
    return pose_medoid(R, t, points, valid, usable.at[:, 0].set(True), truncate)


class consensus_apply:  # noqa: N801 - used like the jitted function it wraps
    """``apply(variables, points, rgb, valid, obj_index) -> dict`` whose ``R`` / ``t`` are the
    :class:`ViewConsensus` of ``views`` over the wrapped jitted eval ``apply``'s views; every
    other output is that of the cloud as observed (view 0), plus ``view`` (B,): which view won.
    One compiled network, run ``n_views`` times per batch."""

    def __init__(self, apply, views: ViewConsensus):
        self.apply, self.views = apply, views
        self.rotations = jnp.asarray(view_rotations(views.n_views, views.angle_deg))

    def _cache_size(self) -> int:
        return self.apply._cache_size()

    def __call__(self, variables, points, rgb, valid, obj_index, *rest):
        points, valid = jnp.asarray(points, jnp.float32), jnp.asarray(valid, bool)
        # a NaN point is the network's to drop and count; it must not move the centroid here
        finite = valid & jnp.all(jnp.isfinite(points), -1)
        clean = jnp.where(finite[..., None], points, 0.0)
        turned, c = turn_clouds(clean, finite, self.rotations)
        outs = [self.apply(variables, points, rgb, valid, obj_index, *rest)]
        outs += [self.apply(variables, jnp.where(finite[..., None], p, points), rgb, valid,
                            obj_index, *rest) for p in turned[1:]]
        R, t, view = _turn_back_and_pick(
            jnp.stack([o["R"] for o in outs]), jnp.stack([o["t"] for o in outs]),
            self.rotations, c, clean, finite, jnp.stack([o["overflow"] for o in outs]),
            truncate=float(self.views.truncate_m))
        return {**outs[0], "R": R, "t": t, "view": view}
