"""Run-config plumbing: the generic from_dict on run configs (nested partial dicts override the
field's own default), run-level range checks naming the field, --set overrides, differences of a
resumed run's config."""

import pytest

from ssconv_jax.common.config import ConfigError
from ssconv_jax.models.configs import CategoryPoseConfig
from ssconv_jax.pipelines.category_run import CategoryRunConfig
from ssconv_jax.pipelines.instance_run import InstanceRunConfig
from ssconv_jax.pipelines.run_config import apply_overrides, check_run_fields, config_differences
from ssconv_jax.pipelines.tracking_run import TrackingRunConfig


def test_partial_nested_dicts_override_the_fields_default():
    cfg = TrackingRunConfig.from_dict({"model": {"encoder": {"n_points": 64}}, "train": {"steps": 5}})
    default = TrackingRunConfig().model
    assert isinstance(cfg.model, CategoryPoseConfig) and cfg.model.encoder.n_points == 64
    assert (cfg.model.encoder.grid, cfg.model.encoder.voxel_size, cfg.model.two_stage) == (
        default.encoder.grid, default.encoder.voxel_size, default.two_stage)
    assert cfg.train.steps == 5 and cfg.train.out_dir is None  # the field default, not "runs/train"


@pytest.mark.parametrize("cls", [InstanceRunConfig, CategoryRunConfig, TrackingRunConfig])
def test_round_trip_and_one_vocabulary(cls):
    cfg = cls(objects=(1, 2))
    d = cfg.to_dict()
    assert cls.from_dict(d) == cfg and d["objects"] == [1, 2]
    assert {"dataset", "train_split", "test_split", "objects", "model", "train"} <= set(d)


@pytest.mark.parametrize("key, value, match", [
    ("augment_rot_deg", -1.0, "augment_rot_deg: must be >= 0"),
    ("vote_weight", -0.5, "vote_weight: must be >= 0"),
    ("capacity_margin", 0.9, "capacity_margin: must be >= 1"),
    ("eval_samples", 0, "eval_samples: must be an int >= 1"),
    ("n_model_points", 0, "n_model_points: must be an int >= 1"),
    ("val_fraction", 1.0, r"val_fraction: must be in \[0, 1\)"),
    ("objects", [], "objects: give at least one"),
    ("objects", [1, 1], "objects: repeated"),
])
def test_run_level_fields_are_validated_by_name(key, value, match):
    with pytest.raises(ConfigError, match=f"InstanceRunConfig.{match}"):
        InstanceRunConfig.from_dict({key: value})


def test_non_finite_and_tracking_fields():
    with pytest.raises(ConfigError, match="augment_rot_deg"):
        InstanceRunConfig.from_dict({"augment_rot_deg": float("nan")})
    with pytest.raises(ConfigError, match="TrackingRunConfig.enlarge"):
        TrackingRunConfig(enlarge=0.5)
    with pytest.raises(ConfigError, match="track_batch"):
        TrackingRunConfig(track_batch=0)
    check_run_fields(CategoryRunConfig())


def test_overrides_name_the_key():
    cfg = apply_overrides(InstanceRunConfig(), ["train.steps=7", "model.head.kind=mlp", "objects=[1, 2]"])
    assert cfg.train.steps == 7 and cfg.model.head.kind == "mlp" and cfg.objects == (1, 2)
    for item, match in (("train.nope=1", "train.nope"), ("nosection.x=1", "nosection"),
                        ("steps", "key=value"), ("train.steps=abc", "steps")):
        with pytest.raises(ConfigError, match=match):
            apply_overrides(InstanceRunConfig(), [item])


def test_overrides_reach_into_an_optional_part_left_null():
    cfg = apply_overrides(InstanceRunConfig(), ["model.steering.head.kind=mlp"])
    assert cfg.model.steering.head.kind == "mlp" and cfg.model.stage2_head.kind == "mlp"
    assert cfg.model.head.kind == "equivariant"  # stage 1 keeps its own
    with pytest.raises(ConfigError, match="steering.head: unknown key.*'kine'"):
        apply_overrides(InstanceRunConfig(), ["model.steering.head.kine=mlp"])


def test_model_overrides_are_type_checked():
    with pytest.raises(ConfigError, match="n_points"):
        apply_overrides(InstanceRunConfig(), ["model.encoder.n_points=abc"])


def test_config_differences():
    a = InstanceRunConfig().to_dict()
    b = apply_overrides(InstanceRunConfig(), ["train.lr=0.001", "train.steps=2000", "mask=full",
                                              "train.progress=false"]).to_dict()
    assert config_differences(a, b) == ["mask: saved 'visib', given 'full'",
                                        "train.lr: saved 0.01, given 0.001"]
    assert "train.steps: saved 1000, given 2000" in config_differences(a, b, allow_more_steps=False)
    assert config_differences(b, a)[-1] == "train.steps: saved 2000, given 1000"
    # a value that changes kind (a backbone name -> an inline spec) is one difference
    c = apply_overrides(InstanceRunConfig(), [
        "model.encoder.backbone={name: x, stages: [[[2, 2]], [[2, 2]]]}"]).to_dict()
    diffs = config_differences(a, c)
    assert len(diffs) == 1 and diffs[0].startswith("model.encoder.backbone: saved 'plain12', given {")
