"""Static configurations of the pose networks, composed from parts (saved with checkpoints).

    InstancePoseConfig = object_ids + EncoderConfig + HeadConfig + SteeringConfig | None
    CategoryPoseConfig = object_ids + EncoderConfig + HeadConfig + SteeringConfig | None
                         + size prior (size_ref, sigma_clip)

A part means the same thing in every network: the encoder (voxelise -> backbone -> Tensor-to-Point,
:class:`~ssconv_jax.models.encoder.PointEncoder`), the per-point vote heads, and the optional
Feature-Steering stage (None: one stage). Every config is a frozen dataclass built from plain
dicts by the one generic :func:`~ssconv_jax.common.config.config_from_dict` (types, finiteness,
unknown keys) and checks its ranges in ``__post_init__``, naming the field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ssconv_jax.common.config import ConfigError, ConfigMixin
from ssconv_jax.core.point_voxel import INTERPOLATIONS
from ssconv_jax.data.readers.nocs import NOCS_CLASS_IDS
from ssconv_jax.models.backbones import BackboneSpec, backbone_spec
from ssconv_jax.models.baselines import VARIANTS
from ssconv_jax.models.heads import HEADS, VOTE_MODES
from ssconv_jax.nn.dropout import DROPOUT_MODES

__all__ = ["CategoryPoseConfig", "EncoderConfig", "HeadConfig", "InstancePoseConfig",
           "SteeringConfig", "tracking_config"]

DATAFLOW_CHOICES = ("auto", "table", "gather_scatter", "segment_sum")


def _positive_ints(owner: str, name: str, value, n: int | None = None):
    if value is None:
        return None
    value = tuple(int(x) for x in value)
    if any(v < 1 for v in value):
        raise ConfigError(f"{owner}.{name}: capacities must be >= 1, got {value}")
    if n is not None and len(value) != n:
        raise ConfigError(f"{owner}.{name}: one value per backbone level ({n}), got {value}")
    return value


@dataclass(frozen=True)
class EncoderConfig(ConfigMixin):
    """The point encoder: segmented cloud -> voxel grid -> backbone levels -> per-point features.

    backbone: "plain12" | "plain24" | "plain24lite" or a BackboneSpec (a dict in YAML/JSON).
    variant: the backbone's convolutions (models/baselines.py): "ss" (SS-Conv, default), "st"
        (the same steerable kernels, dense), "sp" (ordinary sparse) or "dense" (ordinary dense);
        Feature-Steering is built from SS-Convs, so the others need ``steering: null``.
    voxel_size: metres (LineMOD 0.005) — or the unit of the input cloud (tracking: box diagonals);
    grid: cells per axis (64). n_points: points per cloud N (fixed shape).
    input_capacity: rows of the voxelised cloud (None: N, never overflows).
    level_capacities: row capacity of each backbone level (None: N, never overflows).
    interpolation: Tensor-to-Point: "trilinear" (8 surrounding voxel centres) or "nearest3" (the
        original's 3 nearest centres with inverse-distance weights).
    dropout: field dropout rate; dropout_per: "site" (one draw per site and field, the
        original's) or "sample" (one per sample and field: training-mode passes stay exactly
        equivariant). bn_momentum: batch-norm running-statistics momentum (flax
        convention: 0.99 = the original's PyTorch 0.01, right for long runs; short runs need ~0.9,
        or the eval-mode statistics still carry their initial values).
    dataflow: sparse-conv dataflow; "auto" = per rulebook kind the measured choice of
        ``ssconv_jax.core.conv.AUTO_DATAFLOWS`` (today "gather_scatter" for both).
    """

    backbone: str | BackboneSpec = "plain12"
    variant: str = "ss"
    voxel_size: float = 0.005
    grid: int = 64
    n_points: int = 1024
    input_capacity: int | None = None
    level_capacities: tuple[int, ...] | None = None
    interpolation: str = "trilinear"
    dropout: float = 0.015
    dropout_per: str = "site"
    bn_momentum: float = 0.99
    dataflow: str = "auto"

    def __post_init__(self):
        spec = backbone_spec(self.backbone)  # validates a name
        if self.variant not in VARIANTS:
            raise ConfigError(f"EncoderConfig.variant: unknown {self.variant!r}; choose one of {VARIANTS}")
        if self.interpolation not in INTERPOLATIONS:
            raise ConfigError(f"EncoderConfig.interpolation: unknown {self.interpolation!r}; choose "
                              f"one of {sorted(INTERPOLATIONS)}")
        if self.dataflow not in DATAFLOW_CHOICES:
            raise ConfigError(f"EncoderConfig.dataflow: unknown {self.dataflow!r}; choose one of "
                              f"{DATAFLOW_CHOICES}")
        if not self.voxel_size > 0:
            raise ConfigError(f"EncoderConfig.voxel_size: must be > 0, got {self.voxel_size}")
        if self.grid < 2 or self.grid % 2:
            raise ConfigError(f"EncoderConfig.grid: must be an even number >= 2 (pooling halves it), "
                              f"got {self.grid}")
        if self.n_points < 1:
            raise ConfigError(f"EncoderConfig.n_points: must be >= 1, got {self.n_points}")
        if self.input_capacity is not None and self.input_capacity < 1:
            raise ConfigError(f"EncoderConfig.input_capacity: must be >= 1, got {self.input_capacity}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"EncoderConfig.dropout: must be in [0, 1), got {self.dropout}")
        if self.dropout_per not in DROPOUT_MODES:
            raise ConfigError(f"EncoderConfig.dropout_per: unknown {self.dropout_per!r}; choose one "
                              f"of {DROPOUT_MODES}")
        if not 0 <= self.bn_momentum < 1:
            raise ConfigError(f"EncoderConfig.bn_momentum: must be in [0, 1), got {self.bn_momentum}")
        object.__setattr__(self, "level_capacities", _positive_ints(
            "EncoderConfig", "level_capacities", self.level_capacities, len(spec.stages)))

    @property
    def spec(self) -> BackboneSpec:
        return backbone_spec(self.backbone)

    @property
    def n_levels(self) -> int:
        return len(self.spec.stages)

    @property
    def level_strides(self) -> tuple[int, ...]:
        return tuple(self.spec.level_strides())

    @property
    def level_voxel_sizes(self) -> tuple[float, ...]:
        return tuple(self.voxel_size * s for s in self.level_strides)

    @property
    def level_shapes(self) -> tuple[tuple[int, int, int], ...]:
        return tuple((-(-self.grid // s),) * 3 for s in self.level_strides)

    @property
    def scale(self) -> float:
        """Length unit of positions and offsets inside the heads: half the grid."""
        return 0.5 * self.grid * self.voxel_size

    def level_caps(self) -> tuple[int, ...]:
        """Row capacity of each level (None fields: N, capped by the level's volume)."""
        vol = [s[0] ** 3 for s in self.level_shapes]
        return self.level_capacities or tuple(min(self.n_points, v) for v in vol)


@dataclass(frozen=True)
class HeadConfig(ConfigMixin):
    """Per-point vote heads. kind: "equivariant" (ours; e3nn layers with products of types,
    exactly equivariant) or "mlp" (the original's MLP on the feature channels as numbers).
    hidden: the hidden layers (irreps strings for "equivariant", widths for "mlp"; None: the
    head's default). products: the equivariant head's multiplicity of each type product (None:
    its default, 16). votes: how the rotation votes are averaged, "unit" (the original's) or
    "weighted" (by their length; see :func:`~ssconv_jax.models.heads.pose_from_votes`)."""

    kind: str = "equivariant"
    hidden: tuple | None = None
    products: int | None = None
    votes: str = "unit"

    def __post_init__(self):
        if self.kind not in HEADS:
            raise ConfigError(f"HeadConfig.kind: unknown {self.kind!r}; choose one of {sorted(HEADS)}")
        if self.products is not None and (self.kind != "equivariant" or self.products < 1):
            raise ConfigError(f"HeadConfig.products: an int >= 1 for the equivariant head only, got "
                              f"{self.products!r} for {self.kind!r}")
        if self.votes not in VOTE_MODES:
            raise ConfigError(f"HeadConfig.votes: unknown {self.votes!r}; choose one of {VOTE_MODES}")

    def module_kwargs(self) -> dict:
        kw = {} if self.hidden is None else {"hidden": tuple(self.hidden)}
        return kw if self.products is None else {**kw, "products": self.products}


@dataclass(frozen=True)
class SteeringConfig(ConfigMixin):
    """The Feature-Steering refinement stage (paper Sec. 3.4).

    levels: levels refined by its SS-Convs (None: all, as in the paper); the others pass on their
        steered features unchanged.
    capacities / dilate_capacities: rows of each re-voxelised level and of its dilating conv's
        output (None: N and min(3 x capacity, grid volume)).
    n_iter: refinement passes in eval mode (training always makes one, as in the paper).
    voxel_size: level-0 voxel size of the steered grids in the units of the steered cloud (None:
        the network's default: the encoder's voxel size for instance pose; 1.5 / grid box
        diagonals for category pose, whose stage 2 sees the cloud divided by its size).
    head: the stage-2 head (None: the same kind as stage 1). Stage 2 sees steered, rotation
        invariant features, so any head keeps the whole network exactly equivariant as long as
        stage 1 is: an equivariant stage 1 with an MLP stage 2 is equivariant too.
    """

    levels: tuple[int, ...] | None = None
    capacities: tuple[int, ...] | None = None
    dilate_capacities: tuple[int, ...] | None = None
    n_iter: int = 1
    voxel_size: float | None = None
    head: HeadConfig | None = None

    def __post_init__(self):
        if self.n_iter < 1:
            raise ConfigError(f"SteeringConfig.n_iter: must be >= 1, got {self.n_iter}")
        if self.voxel_size is not None and not self.voxel_size > 0:
            raise ConfigError(f"SteeringConfig.voxel_size: must be > 0 or null, got {self.voxel_size}")
        for name in ("capacities", "dilate_capacities"):
            object.__setattr__(self, name, _positive_ints("SteeringConfig", name, getattr(self, name)))
        if self.levels is not None:
            object.__setattr__(self, "levels", tuple(int(x) for x in self.levels))

    def check_levels(self, n_levels: int, owner: str) -> None:
        if self.levels is not None and any(not 0 <= k < n_levels for k in self.levels):
            raise ConfigError(f"{owner}.steering.levels: level indices in [0, {n_levels}), got "
                              f"{self.levels}")
        for name in ("capacities", "dilate_capacities"):
            v = getattr(self, name)
            if v is not None and len(v) != n_levels:
                raise ConfigError(f"{owner}.steering.{name}: one value per backbone level "
                                  f"({n_levels}), got {v}")

    def refine_mask(self, n_levels: int) -> list[bool] | None:
        return None if self.levels is None else [k in self.levels for k in range(n_levels)]

    def caps(self, encoder: EncoderConfig, voxel_shapes) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(capacities, dilate_capacities) with None filled in from N and the grid volumes."""
        vol = [s[0] ** 3 for s in voxel_shapes]
        st = self.capacities or tuple(min(encoder.n_points, v) for v in vol)
        dl = self.dilate_capacities or tuple(min(3 * c, v) for c, v in zip(st, vol, strict=True))
        return st, dl


class _PoseParts:
    """What both pose configs derive from their parts (encoder, head, steering)."""

    @property
    def two_stage(self) -> bool:
        return self.steering is not None

    @property
    def stage2_head(self) -> HeadConfig:
        """The refinement stage's head config (``steering.head``, else ``head``)."""
        return (self.steering.head if self.steering else None) or self.head

    def with_capacities(self, input_capacity=None, levels=None, steer=None, dilate=None):
        """A copy with the capacities that are None here set to these (measured) values."""
        return _with_capacities(self, input_capacity, levels, steer, dilate)


def _check_pose_parts(cfg, owner: str) -> None:
    if not cfg.object_ids:
        raise ConfigError(f"{owner}.object_ids: need at least one id")
    object.__setattr__(cfg, "object_ids", tuple(int(o) for o in cfg.object_ids))
    if cfg.steering is not None:
        if cfg.encoder.variant != "ss":
            raise ConfigError(f"{owner}.encoder.variant {cfg.encoder.variant!r}: only one stage "
                              "(steering: null); Feature-Steering is built from SS-Convs")
        cfg.steering.check_levels(cfg.encoder.n_levels, owner)


@dataclass(frozen=True)
class InstancePoseConfig(ConfigMixin, _PoseParts):
    """An :class:`~ssconv_jax.models.instance.InstancePoseNet`: object_ids (one head slot each),
    the encoder, the heads, and Feature-Steering (None: one stage)."""

    object_ids: tuple[int, ...] = (1,)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    steering: SteeringConfig | None = field(default_factory=SteeringConfig)

    def __post_init__(self):
        _check_pose_parts(self, "InstancePoseConfig")

    @property
    def steer_voxel_sizes(self) -> tuple[float, ...]:
        v0 = (self.steering.voxel_size if self.steering else None) or self.encoder.voxel_size
        return tuple(v0 * s for s in self.encoder.level_strides)


@dataclass(frozen=True)
class CategoryPoseConfig(ConfigMixin, _PoseParts):
    """A :class:`~ssconv_jax.models.category.CategoryPoseNet` (pose + size + NOCS).

    object_ids: the NOCS class ids it predicts. encoder / head / steering: as for instance pose.
    size_ref: reference 3D size: metres per axis (a float), or one (x, y, z) per class of
        ``object_ids`` (the training pipeline sets each class's mean size); stage 1 predicts
        s1 = size_ref[class] * exp(mean log-vote), so an untrained net starts at the class prior.
    sigma_clip: Feature-Steering divides the points by sigma = |s1| clipped to this range times
        |size_ref[class]|: a bad early size estimate cannot blow the normalised cloud up beyond
        what the steering capacities were measured for.
    """

    object_ids: tuple[int, ...] = NOCS_CLASS_IDS
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    steering: SteeringConfig | None = field(default_factory=SteeringConfig)
    size_ref: float | tuple = 0.1
    sigma_clip: tuple[float, float] = (0.75, 1.33)

    def __post_init__(self):
        _check_pose_parts(self, "CategoryPoseConfig")
        if isinstance(self.size_ref, (int, float)):
            if not self.size_ref > 0:
                raise ConfigError(f"CategoryPoseConfig.size_ref: must be > 0, got {self.size_ref}")
            object.__setattr__(self, "size_ref", float(self.size_ref))
        else:
            ref = tuple(tuple(float(x) for x in r) for r in self.size_ref)
            if len(ref) != len(self.object_ids) or any(len(r) != 3 or min(r) <= 0 for r in ref):
                raise ConfigError(f"CategoryPoseConfig.size_ref: expected a positive float or one "
                                  f"positive (x, y, z) per class of object_ids {self.object_ids}, "
                                  f"got {self.size_ref}")
            object.__setattr__(self, "size_ref", ref)
        lo, hi = (float(x) for x in self.sigma_clip)
        if not 0 < lo <= 1 <= hi:
            raise ConfigError(f"CategoryPoseConfig.sigma_clip: expected 0 < lo <= 1 <= hi, got "
                              f"{self.sigma_clip}")
        object.__setattr__(self, "sigma_clip", (lo, hi))

    @property
    def size_refs(self) -> np.ndarray:
        """(n_classes, 3) reference sizes, metres."""
        if isinstance(self.size_ref, float):
            return np.full((len(self.object_ids), 3), self.size_ref, np.float32)
        return np.asarray(self.size_ref, np.float32)

    @property
    def steer_voxel_sizes(self) -> tuple[float, ...]:
        """Voxel sizes of the steered grids, in units of sigma (the box diagonal)."""
        v0 = (self.steering.voxel_size if self.steering else None) or 1.5 / self.encoder.grid
        return tuple(v0 * s for s in self.encoder.level_strides)

    @property
    def steer_scale(self) -> float:
        """Length unit of the stage-2 heads' positions and offsets (in units of sigma)."""
        return 0.5 * self.encoder.grid * self.steer_voxel_sizes[0]


def _with_capacities(cfg, input_capacity, levels, steer, dilate):
    enc = dataclasses.replace(cfg.encoder, input_capacity=cfg.encoder.input_capacity or input_capacity,
                              level_capacities=cfg.encoder.level_capacities or levels)
    st = cfg.steering
    if st is not None:
        st = dataclasses.replace(st, capacities=st.capacities or steer,
                                 dilate_capacities=st.dilate_capacities or dilate)
    return dataclasses.replace(cfg, encoder=enc, steering=st)


def tracking_config(**overrides) -> CategoryPoseConfig:
    """The one-stage tracking network's config: its input is already normalised by the previous
    box (diagonal 1; the 1.3x crop spans about +-0.65), so voxels and sizes are in those units.
    ``overrides``: CategoryPoseConfig fields (``encoder`` may be a dict of encoder fields)."""
    given = overrides.pop("encoder", None) or {}
    if isinstance(given, EncoderConfig):
        given = given.to_dict()
    encoder = {"grid": 32, "voxel_size": 1.5 / 32, **given}
    base = {"encoder": encoder, "steering": None, "size_ref": float(1 / np.sqrt(3))}
    return CategoryPoseConfig.from_dict({**base, **overrides})
