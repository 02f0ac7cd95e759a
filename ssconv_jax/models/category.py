"""CategoryPoseNet: category-level 6D pose and 3D size (paper Sec. 4.2) and the tracking net.

    points + RGB --voxelise--> backbone --Tensor-to-Point--> per-point features
      --head 1--> (R1, t1), size s1 (metres, averaged), per-point NOCS
      --Feature-Steering at (R1, t1), points also divided by sigma = |s1|--> normalised frame
      --head 2--> (R2, t2, s2) in units of sigma;
    R = R1 R2,  t = t1 + sigma R1 t2,  s = sigma s2          (repeated n_iter times in eval)

Sizes are the 3D extents of the tight box (NOCS: ``s * scales`` of an sRT), positive by
construction (``size_ref * exp(mean of per-point log votes)``). NOCS coordinates are centred,
i.e. the published coord map minus 0.5.

With the equivariant head, rotating the input by Q rotates (R1, t1) and (R, t) by Q and leaves
sizes and NOCS predictions unchanged (exactly, for grid rotations): the size and NOCS votes are
0e outputs and stage 2 sees steered (invariant) features.

The tracking network (:func:`tracking_config`) is the same module in one stage, fed with the
cloud already expressed in the previous frame's normalised box frame; its output is the
relative pose and size (see ``ssconv_jax.pipelines.tracking_task``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.point_voxel import point_features, tensor_to_point, voxelize
from ssconv_jax.data.readers.nocs import NOCS_CLASS_IDS
from ssconv_jax.models.backbones import Backbone
from ssconv_jax.models.heads import HEADS, pose_from_votes
from ssconv_jax.models.instance import InstancePoseConfig, _centroid
from ssconv_jax.models.steering import FeatureSteering

__all__ = ["CategoryPoseConfig", "CategoryPoseNet", "TrackingPoseConfig", "tracking_config"]

_N_SCALARS = 6  # per point: 3 log-size votes + 3 NOCS coordinates


@dataclass(frozen=True)
class CategoryPoseConfig(InstancePoseConfig):
    """Static configuration of a :class:`CategoryPoseNet`; all :class:`InstancePoseConfig`
    fields apply (``object_ids`` are the NOCS class ids it predicts), plus:

    size_ref: reference 3D size: metres per axis (a float), or one (x, y, z) per class of
        ``object_ids`` (the training pipeline sets each class's mean size); stage 1 predicts
        s1 = size_ref[class] * exp(mean log-vote), so an untrained net starts at the class prior.
    sigma_clip: Feature-Steering divides the points by sigma = |s1| clipped to this range times
        |size_ref[class]|: a bad early size estimate cannot blow the normalised cloud up beyond
        what the steering capacities were measured for.
    steer_voxel_size: level-0 voxel size of Feature-Steering's grids in units of sigma = |s1|
        (the object's box diagonal); coarser levels multiply it by their stride. The default
        covers a normalised object (diagonal 1) with the ``grid`` cells.
    """

    object_ids: tuple[int, ...] = NOCS_CLASS_IDS
    size_ref: float | tuple = 0.1
    sigma_clip: tuple[float, float] = (0.75, 1.33)
    steer_voxel_size: float | None = None

    def __post_init__(self):
        super().__post_init__()
        if isinstance(self.size_ref, (int, float)):
            if not self.size_ref > 0:
                raise ValueError(f"size_ref: must be > 0, got {self.size_ref}")
            object.__setattr__(self, "size_ref", float(self.size_ref))
        else:
            ref = tuple(tuple(float(x) for x in r) for r in self.size_ref)
            if len(ref) != len(self.object_ids) or any(len(r) != 3 or min(r) <= 0 for r in ref):
                raise ValueError(f"size_ref: expected a positive float or one positive (x, y, z) per "
                                 f"class of object_ids {self.object_ids}, got {self.size_ref}")
            object.__setattr__(self, "size_ref", ref)
        lo, hi = (float(x) for x in self.sigma_clip)
        if not 0 < lo <= 1 <= hi:
            raise ValueError(f"sigma_clip: expected 0 < lo <= 1 <= hi, got {self.sigma_clip}")
        object.__setattr__(self, "sigma_clip", (lo, hi))

    @property
    def size_refs(self) -> np.ndarray:
        """(n_classes, 3) reference sizes, metres."""
        if isinstance(self.size_ref, float):
            return np.full((len(self.object_ids), 3), self.size_ref, np.float32)
        return np.asarray(self.size_ref, np.float32)

    @property
    def steer_voxel_sizes(self) -> tuple[float, ...]:
        v0 = self.steer_voxel_size or 1.5 / self.grid
        return tuple(v0 * s for s in self.spec.level_strides())

    @property
    def steer_scale(self) -> float:
        """Length unit of the stage-2 heads' positions and offsets (in units of sigma)."""
        return 0.5 * self.grid * self.steer_voxel_sizes[0]


@dataclass(frozen=True)
class TrackingPoseConfig(CategoryPoseConfig):
    """The one-stage tracking network's config: its input is already normalised by the previous
    box (diagonal 1; the 1.3x crop spans about +-0.65), so voxels and sizes are in those units."""

    two_stage: bool = False
    grid: int = 32
    voxel_size: float = 1.5 / 32
    size_ref: float = float(1 / np.sqrt(3))


def tracking_config(**overrides) -> TrackingPoseConfig:
    """:class:`TrackingPoseConfig` with ``overrides``."""
    return TrackingPoseConfig(**overrides)


def _size_nocs(scalars, valid, size_ref):
    """Per-point scalars (B, N, 6) -> size (B, 3) = size_ref (B, 3) * exp(masked mean of the
    first 3) and NOCS (B, N, 3) = the last 3."""
    w = valid.astype(scalars.dtype)[..., None]
    mean = jnp.sum(scalars[..., :3] * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)
    return size_ref * jnp.exp(jnp.clip(mean, -5.0, 5.0)), scalars[..., 3:]


class CategoryPoseNet(nn.Module):
    """Call ``(points (B, N, 3), rgb (B, N, 3), valid (B, N), class_index (B,), train, n_iter)``.

    ``class_index`` indexes ``config.object_ids``. Returns a dict: R1 (B, 3, 3), t1 (B, 3),
    s1 (B, 3) metres, nocs1 (B, N, 3) (stage 1); R, t, s, nocs (final; nocs of the last stage, in
    the same centred NOCS units); overflow (B,) bool, n_dropped (B,), votes1 (B, N, 3, 3) and
    rel1 (B, N, 3) as in :class:`~ssconv_jax.models.instance.InstancePoseNet`.
    """

    config: CategoryPoseConfig

    @nn.compact
    def __call__(self, points, rgb, valid, class_index, train: bool = True,
                 n_iter: int | None = None):
        cfg = self.config
        lv_caps, st_caps, dl_caps = cfg.capacities()
        head_cls = HEADS[cfg.head]
        head_kw = {} if cfg.head_hidden is None else {"hidden": tuple(cfg.head_hidden)}
        n_cls = len(cfg.object_ids)
        valid = jnp.asarray(valid, bool)

        feats = point_features(rgb, valid)
        vg = jax.vmap(lambda p, f, v: voxelize(p, f, v, cfg.voxel_size, (cfg.grid,) * 3,
                                               capacity=cfg.input_capacity))(points, feats, valid)
        levels = Backbone(cfg.spec, lv_caps, dropout=cfg.dropout, dataflow=cfg.dataflow,
                          momentum=cfg.bn_momentum, name="backbone")(vg.st, train=train)
        interp = functools.partial(tensor_to_point, method=cfg.interpolation)
        level_feats = [jax.vmap(lambda st, p, o, v, vs=vs: interp([st], p, o, [vs], v))(
            st, points, vg.origin, valid) for st, vs in zip(levels, cfg.level_voxel_sizes, strict=True)]
        irreps = [str(x.irreps) for x in levels]
        cat_irreps = "+".join(irreps)
        center = _centroid(points, valid)
        rel = (points - center[:, None]) / cfg.scale
        votes, scalars = head_cls(cat_irreps, n_cls, n_scalars=_N_SCALARS, name="head1", **head_kw)(
            jnp.concatenate(level_feats, -1), rel, class_index, valid)
        R1, t1 = pose_from_votes(votes, rel, center, valid, cfg.scale)
        ref = jnp.asarray(cfg.size_refs)[class_index]  # (B, 3)
        s1, nocs1 = _size_nocs(scalars, valid, ref)
        overflow = vg.st.overflow | jnp.any(jnp.stack([x.overflow for x in levels]), axis=0)
        dropped = vg.n_dropped
        R, t, s, nocs = R1, t1, s1, nocs1
        if cfg.two_stage:
            refine = None if cfg.steer_levels is None else [
                k in cfg.steer_levels for k in range(len(levels))]
            steering = FeatureSteering(irreps, cfg.steer_voxel_sizes, cfg.level_shapes, st_caps,
                                       dl_caps, refine, cfg.dropout, cfg.dataflow, cfg.bn_momentum,
                                       cfg.interpolation, name="steering")
            head2 = head_cls(cat_irreps, n_cls, n_scalars=_N_SCALARS, name="head2", **head_kw)
            passes = (cfg.n_iter if not train else 1) if n_iter is None else int(n_iter)
            unit = float(1 / np.sqrt(3))  # a normalised box (diagonal 1) is the stage-2 prior
            for _ in range(passes):
                R, t, s = (jax.lax.stop_gradient(x) for x in (R, t, s))
                ref_norm = jnp.linalg.norm(ref, axis=-1)
                sigma = jnp.clip(jnp.linalg.norm(s, axis=-1), cfg.sigma_clip[0] * ref_norm,
                                 cfg.sigma_clip[1] * ref_norm)[:, None]  # (B, 1)
                q, f2, ovf, drp = steering(level_feats, points / sigma[:, None], valid, R,
                                           t / sigma, train=train)
                cq = _centroid(q, valid)
                rel2 = (q - cq[:, None]) / cfg.steer_scale
                v2, sc2 = head2(f2, rel2, class_index, valid)
                R2, t2 = pose_from_votes(v2, rel2, cq, valid, cfg.steer_scale)
                s2, nocs = _size_nocs(sc2, valid, unit)
                R, t, s = R @ R2, t + sigma * jnp.einsum("bij,bj->bi", R, t2), sigma * s2
                overflow, dropped = overflow | ovf, dropped + drp
        return {"R1": R1, "t1": t1, "s1": s1, "nocs1": nocs1, "R": R, "t": t, "s": s,
                "nocs": nocs, "overflow": overflow, "n_dropped": dropped, "votes1": votes,
                "rel1": rel}

