"""InstancePoseNet: two-stage instance-level 6D pose estimation (paper Sec. 4.1).

    points + RGB --voxelise (64^3, centred on the centroid)--> SparseTensor
      --backbone--> feature levels --Tensor-to-Point--> per-point features
      --head 1--> (R1, t1)
      --Feature-Steering at (R1, t1)--> refined per-point features in the R1 frame
      --head 2--> residual (R2, t2);  R = R1 R2, t = t1 + R1 t2   (repeated n_iter times)

With the equivariant head the whole map is exactly equivariant under grid rotations of the
cloud about its centroid: rotating the input by Q gives (Q R, Q t) (see tests/test_instance).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import flax.linen as nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.point_voxel import point_features, tensor_to_point, voxelize
from ssconv_jax.core.rotations import compose_poses
from ssconv_jax.models.backbones import BackboneSpec, backbone_spec
from ssconv_jax.models.baselines import VARIANTS, make_backbone
from ssconv_jax.models.heads import HEADS, pose_from_votes
from ssconv_jax.models.steering import FeatureSteering

__all__ = ["InstancePoseConfig", "InstancePoseNet"]


@dataclass(frozen=True)
class InstancePoseConfig:
    """Static configuration of an :class:`InstancePoseNet` (saved with checkpoints).

    object_ids: the object classes the network predicts (one output head slot each).
    backbone: "plain12" | "plain24" | "plain24lite" or a BackboneSpec. head: "equivariant" | "mlp".
    voxel_size: metres (LineMOD: 0.005); grid: cells per axis (64).
    n_points: points per cloud N (fixed shape). input_capacity: rows of the voxelised cloud
        (None: N, never overflows).
    level_capacities: row capacity of each backbone level (None: N, never overflows).
    steer_capacities / dilate_capacities: rows of each re-voxelised level and of its dilating
        conv's output in Feature-Steering (None: N and min(3 N, grid volume)).
    interpolation: Tensor-to-Point: "trilinear" (8 surrounding voxel centres) or "nearest3"
        (the original's 3 nearest centres with inverse-distance weights).
    two_stage: add the Feature-Steering refinement stage. n_iter: refinement passes in eval mode
        (training always makes one, as in the paper).
    variant: the backbone's convolutions (models/variants.py): "ss" (SS-Conv, default), "st"
        (the same steerable kernels, dense), "sp" (ordinary sparse) or "dense" (ordinary dense);
        the variants other than "ss" need ``two_stage=False`` (Feature-Steering is SS-Conv).
    bn_momentum: batch-norm running-statistics momentum (flax convention: 0.99 = the original's
        PyTorch 0.01, right for long runs; short runs need ~0.9, or the eval-mode statistics
        still carry their initial values).
    steer_levels: levels refined by Feature-Steering's SS-Convs (None: all, as in the paper);
        the others pass on their steered features unchanged.
    """

    object_ids: tuple[int, ...] = (1,)
    backbone: str | BackboneSpec = "plain12"
    head: str = "equivariant"
    voxel_size: float = 0.005
    grid: int = 64
    n_points: int = 1024
    input_capacity: int | None = None
    level_capacities: tuple[int, ...] | None = None
    steer_capacities: tuple[int, ...] | None = None
    dilate_capacities: tuple[int, ...] | None = None
    interpolation: str = "trilinear"
    two_stage: bool = True
    steer_levels: tuple[int, ...] | None = None
    n_iter: int = 1
    dropout: float = 0.015
    bn_momentum: float = 0.99
    head_hidden: tuple = field(default=None)
    # "auto" = "table" on the submanifold convs (measured 1.9x faster than gather_scatter,
    # fwd + bwd, for Plain12 at these row counts) and "gather_scatter" on Feature-Steering's
    # dilating convs (2-3x faster there than the table; benchmarks/README.md)
    dataflow: str = "auto"
    variant: str = "ss"

    def __post_init__(self):
        if self.interpolation not in ("trilinear", "nearest3"):
            raise ValueError(f"interpolation: unknown {self.interpolation!r}; use trilinear or nearest3")
        if self.head not in HEADS:
            raise ValueError(f"head: unknown {self.head!r}; choose one of {sorted(HEADS)}")
        if isinstance(self.backbone, dict):  # from JSON / YAML
            st = tuple(tuple(tuple(m) for m in stage) for stage in self.backbone["stages"])
            object.__setattr__(self, "backbone", BackboneSpec(
                self.backbone["name"], st, bool(self.backbone.get("pool_last", False)),
                bool(self.backbone.get("residual", False))))
        backbone_spec(self.backbone)  # validates the name
        if self.variant not in VARIANTS:
            raise ValueError(f"variant: unknown {self.variant!r}; choose one of {VARIANTS}")
        if self.variant != "ss" and self.two_stage:
            raise ValueError(f"variant {self.variant!r}: only single-stage (two_stage=False); "
                             "Feature-Steering is built from SS-Convs")
        if not self.object_ids:
            raise ValueError("object_ids: need at least one object id")
        n_levels = len(backbone_spec(self.backbone).stages)
        if self.steer_levels is not None:
            object.__setattr__(self, "steer_levels", tuple(int(x) for x in self.steer_levels))
            if any(not 0 <= k < n_levels for k in self.steer_levels):
                raise ValueError(f"steer_levels: level indices in [0, {n_levels}), got "
                                 f"{self.steer_levels}")
        for name in ("level_capacities", "steer_capacities", "dilate_capacities"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, tuple(int(x) for x in v))
                if len(v) != n_levels:
                    raise ValueError(f"{name}: one value per backbone level, got {v}")
        object.__setattr__(self, "object_ids", tuple(int(o) for o in self.object_ids))

    # derived, static --------------------------------------------------------------
    @property
    def spec(self):
        return backbone_spec(self.backbone)

    @property
    def level_voxel_sizes(self) -> tuple[float, ...]:
        return tuple(self.voxel_size * s for s in self.spec.level_strides())

    @property
    def level_shapes(self) -> tuple[tuple[int, int, int], ...]:
        return tuple((-(-self.grid // s),) * 3 for s in self.spec.level_strides())

    @property
    def scale(self) -> float:
        """Length unit of positions and offsets inside the heads: half the grid, metres."""
        return 0.5 * self.grid * self.voxel_size

    def capacities(self):
        n = self.n_points
        vol = [s[0] ** 3 for s in self.level_shapes]
        lv = self.level_capacities or tuple(min(n, v) for v in vol)
        st = self.steer_capacities or tuple(min(n, v) for v in vol)
        dl = self.dilate_capacities or tuple(min(3 * c, v) for c, v in zip(st, vol, strict=True))
        return lv, st, dl

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "InstancePoseConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"InstancePoseConfig: unknown keys {sorted(unknown)}")
        d = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        if isinstance(d.get("head_hidden"), tuple):
            d["head_hidden"] = tuple(tuple(h) if isinstance(h, list) else h for h in d["head_hidden"])
        return cls(**d)


class InstancePoseNet(nn.Module):
    """Call ``(points (B, N, 3), rgb (B, N, 3), valid (B, N), obj_index (B,), train, n_iter)``.

    ``obj_index`` indexes ``config.object_ids``. Returns a dict: R1 (B, 3, 3), t1 (B, 3)
    (stage 1), R, t (final; = stage 1 without a second stage), overflow (B,) bool (some
    capacity was too small: results are not trustworthy), n_dropped (B,) points outside the grid,
    votes1 (B, N, 3, 3) stage-1 per-point votes [offset, a, b] and rel1 (B, N, 3) the points
    relative to the centroid (in units of ``config.scale``; see heads.pose_from_votes).
    """

    config: InstancePoseConfig

    @nn.compact
    def __call__(self, points, rgb, valid, obj_index, train: bool = True, n_iter: int | None = None):
        cfg = self.config
        spec = cfg.spec
        lv_caps, st_caps, dl_caps = cfg.capacities()
        head_cls = HEADS[cfg.head]
        head_kw = {} if cfg.head_hidden is None else {"hidden": tuple(cfg.head_hidden)}
        n_obj = len(cfg.object_ids)
        valid = jnp.asarray(valid, bool)

        feats = point_features(rgb, valid)
        vg = jax.vmap(lambda p, f, v: voxelize(p, f, v, cfg.voxel_size, (cfg.grid,) * 3,
                                               capacity=cfg.input_capacity))(points, feats, valid)
        levels = make_backbone(cfg.variant, spec, lv_caps, dropout=cfg.dropout, dataflow=cfg.dataflow,
                               momentum=cfg.bn_momentum, name="backbone")(vg.st, train=train)
        interp = functools.partial(tensor_to_point, method=cfg.interpolation)
        level_feats = [jax.vmap(lambda st, p, o, v, vs=vs: interp([st], p, o, [vs], v))(
            st, points, vg.origin, valid) for st, vs in zip(levels, cfg.level_voxel_sizes, strict=True)]
        irreps = [str(x.irreps) for x in levels]
        cat_irreps = "+".join(irreps)
        center = _centroid(points, valid)
        rel = (points - center[:, None]) / cfg.scale
        votes = head_cls(cat_irreps, n_obj, name="head1", **head_kw)(
            jnp.concatenate(level_feats, -1), rel, obj_index, valid)
        R1, t1 = pose_from_votes(votes, rel, center, valid, cfg.scale)
        overflow = vg.st.overflow | jnp.any(jnp.stack([x.overflow for x in levels]), axis=0)
        dropped = vg.n_dropped
        R, t = R1, t1
        if cfg.two_stage:
            refine = None if cfg.steer_levels is None else [
                k in cfg.steer_levels for k in range(len(levels))]
            steering = FeatureSteering(irreps, cfg.level_voxel_sizes, cfg.level_shapes, st_caps,
                                       dl_caps, refine, cfg.dropout, cfg.dataflow, cfg.bn_momentum,
                                       cfg.interpolation, name="steering")
            head2 = head_cls(cat_irreps, n_obj, name="head2", **head_kw)
            passes = (cfg.n_iter if not train else 1) if n_iter is None else int(n_iter)
            for _ in range(passes):
                q, f2, ovf, drp = steering(level_feats, points, valid, R, t, train=train)
                cq = _centroid(q, valid)
                rel2 = (q - cq[:, None]) / cfg.scale
                R2, t2 = pose_from_votes(head2(f2, rel2, obj_index, valid), rel2, cq, valid,
                                         cfg.scale)
                R, t = compose_poses(jax.lax.stop_gradient(R), jax.lax.stop_gradient(t), R2, t2)
                overflow, dropped = overflow | ovf, dropped + drp
        return {"R1": R1, "t1": t1, "R": R, "t": t, "overflow": overflow, "n_dropped": dropped,
                "votes1": votes, "rel1": rel}


def _centroid(points, valid):
    w = valid.astype(points.dtype)[..., None]
    return jnp.sum(points * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)
