"""Test-time refinement of instance poses against the object model (ICP), after the network.

The network votes for a pose; :func:`~ssconv_jax.core.registration.icp_refine` then aligns the
object's model points to the observed cloud itself. It is geometry only (no learned part, no
property of any renderer), the step that LineMOD methods report as "+ ICP". Runs keep the
network's own estimate as well (``R1``/``t1`` and the unrefined ``R``/``t`` are what evaluate's
"network alone" line scores), so the refinement's share is always visible.

:class:`IcpRefine` is the setting a run config saves; :func:`refiner` is the jitted
``(points, valid, model, model_valid, R, t) -> (R, t, rms)`` it stands for.
"""

from __future__ import annotations

import dataclasses
import functools

import jax

from ssconv_jax.common.config import ConfigError, ConfigMixin, check_min_int
from ssconv_jax.core.registration import ICP_METRICS, icp_refine

__all__ = ["IcpRefine", "refiner"]


@dataclasses.dataclass(frozen=True)
class IcpRefine(ConfigMixin):
    """Trimmed point-to-point ICP after the network (:func:`~ssconv_jax.core.registration.icp_refine`).

    Attributes:
        iters: ICP iterations.
        keep: fraction of the observed points matched at each iteration (the best-matched ones;
            the rest are taken for background, flying pixels or occluders), in (0, 1].
        model_points: model vertices drawn per object for the matching (the batch's
            ``model_points``; more is slower and denser).
        metric: "plane" (point-to-plane) or "point" (point-to-point), :data:`ICP_METRICS`.
        max_rotation_deg: a refinement that turns the network's pose by more than this is
            undone (ICP slid into another basin; a local method does not fix such errors).
    """

    iters: int = 30
    keep: float = 0.9
    model_points: int = 512
    metric: str = "point"
    max_rotation_deg: float = 30.0

    def __post_init__(self):
        check_min_int("IcpRefine.iters", self.iters, 1)
        if not 0.0 < self.keep <= 1.0:
            raise ConfigError(f"IcpRefine.keep: must be in (0, 1], got {self.keep!r}")
        check_min_int("IcpRefine.model_points", self.model_points, 3)
        if not 0.0 < self.max_rotation_deg <= 180.0:
            raise ConfigError(f"IcpRefine.max_rotation_deg: must be in (0, 180], got "
                              f"{self.max_rotation_deg!r}")
        if self.metric not in ICP_METRICS:
            raise ConfigError(f"IcpRefine.metric: expected one of {ICP_METRICS}, got {self.metric!r}")


@functools.lru_cache(maxsize=8)
def refiner(config: IcpRefine):
    """Jitted ``(points (B, N, 3), valid (B, N), model (B, M, 3), model_valid (B, M), R (B, 3, 3),
    t (B, 3)) -> (R, t, rms (B,), accepted (B,))`` of ``config`` (cached per setting: one
    compilation per batch shape)."""
    return jax.jit(functools.partial(icp_refine, iters=config.iters, keep=config.keep,
                                     metric=config.metric, max_rotation_deg=config.max_rotation_deg))
