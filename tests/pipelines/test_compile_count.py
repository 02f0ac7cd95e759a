"""No recompilation across batches of one bucket: the instance train step and the eval apply
compile once for clouds of different content (different occupied voxels, rulebooks and pair
counts) as long as the shapes and static capacities are the same, and again when they are not."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import pytest

from ssconv_jax.models.backbones import BackboneSpec
from ssconv_jax.models.instance import InstancePoseNet
from ssconv_jax.pipelines.instance_task import MODEL_KEYS, eval_apply, instance_task
from ssconv_jax.training.config import TrainConfig
from ssconv_jax.training.loop import Trainer
from tests.pose_helpers import surface_cloud, tiny_config


def _batch(seed: int, size: int = 2) -> dict:
    """A training batch of ``size`` differently shaped, placed and posed clouds."""
    rng = np.random.default_rng(seed)
    pts, rgb = zip(*[surface_cloud(100 * seed + i, center=(rng.uniform(-0.05, 0.05), 0.0, 0.7))
                     for i in range(size)], strict=True)
    pts = np.stack(pts) * rng.uniform(0.8, 1.2, (size, 1, 1)).astype(np.float32)
    q, _ = np.linalg.qr(rng.standard_normal((size, 3, 3)))
    R = (q * np.sign(np.linalg.det(q))[:, None, None]).astype(np.float32)
    return {"points": pts, "rgb": np.stack(rgb), "valid_points": np.ones(pts.shape[:2], bool),
            "obj_index": rng.integers(0, 2, size).astype(np.int32), "R": R,
            "t": pts.mean(1), "model_points": rng.normal(size=(size, 16, 3)).astype(np.float32) * 0.05,
            "symmetric": np.zeros(size, bool), "valid": np.ones(size, bool)}


# the compile counter is under test, not the network: the cheapest backbone (l <= 1, two levels)
L1_SPEC = BackboneSpec("tiny_l1", (((2, 2),), ((2, 2),)))


@functools.lru_cache(maxsize=None)
def _config(two_stage: bool):
    return tiny_config(backbone=L1_SPEC, head="mlp", head_hidden=(16,), level_capacities=(96, 64),
                       two_stage=two_stage)


# the two-stage step compiles ~4x longer (Feature-Steering): --runslow
STAGES = [False, pytest.param(True, marks=pytest.mark.slow)]
# the train step's count (~24 s of compiling): --runslow too; test_loop.py checks one compile
TRAIN_STAGES = [pytest.param(False, marks=pytest.mark.slow), pytest.param(True, marks=pytest.mark.slow)]


@pytest.mark.parametrize("two_stage", TRAIN_STAGES)
def test_train_step_compiles_once_per_bucket(two_stage):
    net = InstancePoseNet(_config(two_stage))
    trainer = Trainer(instance_task(net, vote_weight=1.0),
                      TrainConfig(steps=10, out_dir=None, progress=False))
    state = trainer.init_state(_batch(0))
    seen = set()
    for s in range(3):
        b = _batch(s + 1)
        seen.add(b["points"].tobytes())
        state, metrics = trainer.step(state, b)
        assert np.isfinite(float(metrics["loss"]))
        assert float(metrics["overflow"]) == 0.0
    assert len(seen) == 3 and trainer.compile_count == 1
    # another batch shape is another bucket: the counter does see recompilations
    state, _ = trainer.step(state, _batch(9, size=3))
    assert trainer.compile_count == 2


@pytest.mark.parametrize("two_stage", STAGES)
def test_eval_apply_compiles_once_per_bucket_and_config(two_stage):
    cfg = _config(two_stage)
    run = eval_apply(cfg)
    net = InstancePoseNet(cfg)
    b0 = _batch(0)
    variables = jax.jit(lambda k: net.init({"params": k, "dropout": k}, *[b0[k_] for k_ in MODEL_KEYS],
                                           train=False))(jax.random.PRNGKey(0))
    before = run._cache_size()
    for s in range(3):
        b = _batch(s + 1)
        out = run(variables, *[b[k] for k in MODEL_KEYS])
        assert not np.any(np.asarray(out["overflow"]))
    assert run._cache_size() - before <= 1 and run._cache_size() >= 1
    assert eval_apply(cfg) is run  # one jitted apply per config
    # a different static capacity is a different network: its apply compiles on its own
    enc = dataclasses.replace(cfg.encoder, level_capacities=(96, 48))
    other_cfg = dataclasses.replace(cfg, encoder=enc)
    other = eval_apply(other_cfg)
    assert other is not run
    other(variables, *[b0[k] for k in MODEL_KEYS])
    assert other._cache_size() == 1
