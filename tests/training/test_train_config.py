"""TrainConfig (generic from_dict + range checks), the schedule and the optimiser
(ssconv_jax/training/config.py)."""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from ssconv_jax.common.config import ConfigError
from ssconv_jax.training.config import TrainConfig, make_optimizer, make_schedule


def test_config_round_trip_and_unknown_key(tmp_path):
    cfg = TrainConfig(steps=7, lr=1e-3, clip_norm=1.0, decay_steps=100, out_dir="x", progress=False)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert TrainConfig.from_dict({"lr": "1e-3", "steps": "7"}).lr == 1e-3  # YAML-style strings
    assert TrainConfig.from_dict({"devices": "2", "out_dir": tmp_path}).out_dir == str(tmp_path)
    with pytest.raises(ValueError, match="'learning_rate'"):
        TrainConfig.from_dict({"learning_rate": 0.1})
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)
    (tmp_path / "train.yaml").write_text("steps: 5\nlr: 1e-3\nclip_norm: null\n")
    assert TrainConfig.load(tmp_path / "train.yaml") == TrainConfig(steps=5, lr=1e-3)


@pytest.mark.parametrize(("data", "message"), [
    ({"steps": 0}, "TrainConfig.steps must be >= 1, got 0"),
    ({"batch_size": 0}, "TrainConfig.batch_size must be >= 1, got 0"),
    ({"log_every": 0}, "TrainConfig.log_every must be >= 1, got 0"),
    ({"keep_checkpoints": -1}, "TrainConfig.keep_checkpoints must be >= 0, got -1"),
    ({"eval_every": -2}, "TrainConfig.eval_every must be >= 0, got -2"),
    ({"devices": 0}, "TrainConfig.devices must be None (all devices) or >= 1, got 0"),
    ({"lr": 0.0}, "TrainConfig.lr must be > 0, got 0.0"),
    ({"decay_rate": -1}, "TrainConfig.decay_rate must be > 0, got -1.0"),
    ({"b2": 1.0}, "TrainConfig.b2 must be in [0, 1), got 1.0"),
    ({"clip_norm": 0}, "TrainConfig.clip_norm must be > 0 or None, got 0.0"),
    ({"steps": True}, "TrainConfig.steps: expected an int, got True"),
    ({"steps": "ten"}, "TrainConfig.steps: expected an int, got 'ten'"),
    ({"lr": "nan"}, "TrainConfig.lr: must be a finite number"),
    ({"clip_norm": math.inf}, "TrainConfig.clip_norm: must be a finite number"),
])
def test_from_dict_errors_name_the_field(data, message):
    with pytest.raises(ConfigError) as info:
        TrainConfig.from_dict(data)
    assert str(info.value).startswith(message)


def test_direct_construction_checks_types_too():
    with pytest.raises(ValueError, match=r"^TrainConfig.steps must be an int, got 2.5$"):
        TrainConfig(steps=2.5)
    with pytest.raises(ValueError, match=r"^TrainConfig.seed must be an int, got True$"):
        TrainConfig(seed=True)
    with pytest.raises(ValueError, match=r"^TrainConfig.lr must be > 0, got nan$"):
        TrainConfig(lr=float("nan"))
    assert TrainConfig(steps=np.int64(3), devices=np.int32(1)).steps == 3


def test_schedule_is_a_staircase_and_clipping_applies():
    sched = make_schedule(TrainConfig(lr=0.01, decay_steps=10, decay_rate=0.5))
    assert [float(sched(s)) for s in (0, 9, 10, 19, 20)] == pytest.approx([0.01, 0.01, 0.005, 0.005, 0.0025])
    assert float(make_schedule(TrainConfig(lr=0.01, decay_steps=0))(10_000)) == pytest.approx(0.01)

    # Adam is scale invariant, so clipping shows in its first moment: mu = (1 - b1) * clipped grad
    params = {"w": jnp.zeros(3)}
    grads = {"w": jnp.array([300.0, 400.0, 0.0])}  # global norm 500
    for clip, scale in ((None, 1.0), (1.0, 1.0 / 500.0)):
        tx = make_optimizer(TrainConfig(clip_norm=clip, b1=0.5))
        _, opt_state = tx.update(grads, tx.init(params), params)
        adam_state = opt_state[0] if clip is None else opt_state[1][0]
        np.testing.assert_allclose(adam_state.mu["w"], 0.5 * scale * grads["w"], rtol=1e-6)
