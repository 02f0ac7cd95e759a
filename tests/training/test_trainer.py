"""The generic training loop on a tiny Dense-BatchNorm-Dropout regression task."""

import dataclasses
import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssconv_jax.training.trainer import (
    TrainConfig,
    Trainer,
    TrainState,
    TrainTask,
    init_train_state,
    latest_step,
    load_run_config,
    make_optimizer,
    make_schedule,
    read_log,
    restore_checkpoint,
    save_checkpoint,
    train,
)

W_TRUE = np.array([[1.0], [-2.0], [0.5], [3.0]], np.float32)


class TinyNet(nn.Module):
    @nn.compact
    def __call__(self, x, train: bool):
        x = nn.Dense(16)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
        x = nn.relu(x)
        x = nn.Dropout(0.1, deterministic=not train)(x)
        return nn.Dense(1)(x)


MODEL = TinyNet()


def batch_fn(step: int) -> dict:
    """Deterministic in the step: a resumed run sees the same data."""
    rng = np.random.default_rng(step)
    x = rng.normal(size=(16, 4)).astype(np.float32)
    return {"x": x, "y": x @ W_TRUE + 0.05 * rng.normal(size=(16, 1)).astype(np.float32)}


def _init(rng, batch):
    return MODEL.init(rng, batch["x"], train=False)


def _loss(params, batch_stats, batch, rng, train):
    variables = {"params": params, "batch_stats": batch_stats}
    if train:
        pred, updates = MODEL.apply(variables, batch["x"], train=True, rngs={"dropout": rng},
                                    mutable=["batch_stats"])
        batch_stats = updates["batch_stats"]
    else:
        pred = MODEL.apply(variables, batch["x"], train=False)
    mse = jnp.mean((pred - batch["y"]) ** 2)
    return mse, (batch_stats, {"mae": jnp.mean(jnp.abs(pred - batch["y"]))})


_EVAL_BATCH = batch_fn(10_000)
_eval_mse = jax.jit(lambda p, bs: _loss(p, bs, _EVAL_BATCH, None, False)[0])


def _evaluate(state):
    return {"mse": float(_eval_mse(state.params, state.batch_stats))}


TASK = TrainTask(init=_init, loss=_loss, evaluate=_evaluate, best_metric="mse", best_mode="min")


def _config(tmp_path, **kw):
    base = dict(steps=12, batch_size=16, lr=0.01, log_every=2, checkpoint_every=6, eval_every=4,
                keep_checkpoints=2, out_dir=str(tmp_path), progress=False, seed=0)
    base.update(kw)
    return TrainConfig(**base)


def _host(tree):
    return jax.tree.map(np.asarray, tree)


def _assert_trees_equal(a, b):
    la, ta = jax.tree.flatten(_host(a))
    lb, tb = jax.tree.flatten(_host(b))
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-6)


def test_train_end_to_end_files_and_single_compile(tmp_path):
    cfg = _config(tmp_path, steps=40, log_every=5, checkpoint_every=10, eval_every=10, lr=0.02)
    state, summary = train(TASK, cfg, batch_fn, meta={"model": "tiny", "width": 16})
    assert int(state.step) == 40 and summary["steps"] == 40 and summary["completed"]
    assert summary["compile_count"] == 1  # no recompilation after the first step

    rows = read_log(tmp_path / "log.jsonl")
    train_rows = [r for r in rows if "loss" in r]
    eval_rows = [r for r in rows if "eval" in r]
    assert [r["step"] for r in train_rows] == list(range(5, 41, 5))
    assert [r["step"] for r in eval_rows] == [10, 20, 30, 40]
    for key in ("loss", "lr", "grad_norm", "mae", "samples_per_s", "time"):
        assert key in train_rows[-1]
    assert train_rows[-1]["samples_per_s"] > 0
    assert train_rows[-1]["loss"] < 0.5 * train_rows[0]["loss"]  # the loss decreases
    assert eval_rows[-1]["eval"]["mse"] < eval_rows[0]["eval"]["mse"]

    assert latest_step(tmp_path) == 40
    assert sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit()) == [30, 40]
    best_steps = [int(p.name) for p in (tmp_path / "best").iterdir() if p.name.isdigit()]
    assert best_steps == [summary["best_step"]]
    best_mse = min(r["eval"]["mse"] for r in eval_rows)
    assert summary["best_value"] == pytest.approx(best_mse)
    assert (tmp_path / "training.png").stat().st_size > 1000
    assert summary["paths"]["plot"] == str(tmp_path / "training.png")

    cfg2, meta = load_run_config(tmp_path)
    assert cfg2 == cfg and meta == {"model": "tiny", "width": 16}

    # restore without a target: plain dicts, enough for inference
    raw = restore_checkpoint(tmp_path)
    _assert_trees_equal(raw["params"], state.params)
    _assert_trees_equal(raw["batch_stats"], state.batch_stats)
    assert int(raw["step"]) == 40
    # restore into a TrainState (abstract target) and from the best folder
    target = jax.eval_shape(Trainer(TASK, cfg).init_state, batch_fn(0))
    restored = restore_checkpoint(tmp_path / "checkpoints", target)
    assert isinstance(restored, TrainState)
    _assert_trees_equal(restored, state)
    best = restore_checkpoint(tmp_path / "best", target)
    assert int(best.step) == summary["best_step"]
    assert _evaluate(best)["mse"] == pytest.approx(summary["best_value"])
    older = restore_checkpoint(tmp_path / "checkpoints" / "30")
    assert int(older["step"]) == 30

    # an already finished run resumes as a no-op
    state2, summary2 = train(TASK, cfg, batch_fn)
    assert summary2["steps_this_call"] == 0 and int(state2.step) == 40
    assert len(read_log(tmp_path / "log.jsonl")) == len(rows)
    with pytest.raises(FileExistsError):
        train(TASK, cfg, batch_fn, resume=False)


def test_same_seed_same_params_and_different_seed_differs():
    cfg = TrainConfig(steps=5, batch_size=16, out_dir=None, progress=False, seed=3)
    a, _ = train(TASK, cfg, batch_fn)
    b, _ = train(TASK, cfg, batch_fn)
    jax.tree.map(np.testing.assert_array_equal, _host(a.params), _host(b.params))
    jax.tree.map(np.testing.assert_array_equal, _host(a.batch_stats), _host(b.batch_stats))
    init3 = init_train_state(TASK, cfg, batch_fn(0))
    init4 = init_train_state(TASK, dataclasses.replace(cfg, seed=4), batch_fn(0))
    assert not np.array_equal(init3.params["Dense_0"]["kernel"], init4.params["Dense_0"]["kernel"])
    assert not np.array_equal(init3.rng_base, init4.rng_base)


def test_interrupted_and_resumed_matches_uninterrupted(tmp_path):
    full_dir, part_dir = tmp_path / "full", tmp_path / "part"
    full, full_summary = train(TASK, _config(full_dir), batch_fn)

    cfg = _config(part_dir)
    s1, sum1 = train(TASK, cfg, batch_fn, stop_after=4)  # stop on purpose at step 4
    assert int(s1.step) == 4 and not sum1["completed"] and latest_step(part_dir) == 4

    def interrupt_at_7(step, metrics):
        if step == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # "Ctrl-C" at step 7: checkpointed, then re-raised
        train(TASK, cfg, batch_fn, callback=interrupt_at_7)
    assert latest_step(part_dir) == 7

    trainer = Trainer(TASK, cfg)
    resumed, summary = trainer.train(batch_fn)
    assert summary["steps_this_call"] == 5 and trainer.compile_count == 1  # none after a resume
    assert summary["best_step"] == full_summary["best_step"]
    _assert_trees_equal(resumed.params, full.params)
    _assert_trees_equal(resumed.batch_stats, full.batch_stats)
    _assert_trees_equal(resumed.opt_state, full.opt_state)
    assert int(resumed.step) == int(full.step) == 12

    # the resumed log has each step once, the same steps as the uninterrupted one
    def steps(d):
        rows = read_log(d / "log.jsonl")
        return [r["step"] for r in rows if "loss" in r], [r["step"] for r in rows if "eval" in r]

    assert steps(part_dir) == steps(full_dir) == (list(range(2, 13, 2)), [4, 8, 12])
    full_evals = [r["eval"] for r in read_log(full_dir / "log.jsonl") if "eval" in r]
    part_evals = [r["eval"] for r in read_log(part_dir / "log.jsonl") if "eval" in r]
    for a, b in zip(full_evals, part_evals, strict=True):
        assert a["mse"] == pytest.approx(b["mse"], abs=1e-6)


def test_crash_then_resume_drops_log_lines_after_the_checkpoint(tmp_path):
    cfg = _config(tmp_path, eval_every=0)

    def crash_at_9(step, metrics):
        if step == 9:
            raise RuntimeError("crash")

    with pytest.raises(RuntimeError):  # a crash saves nothing: log line 8 outlives checkpoint 6
        train(TASK, cfg, batch_fn, callback=crash_at_9)
    assert latest_step(tmp_path) == 6
    assert [r["step"] for r in read_log(tmp_path / "log.jsonl")] == [2, 4, 6, 8]
    _, summary = train(TASK, cfg, batch_fn)
    assert summary["steps_this_call"] == 6
    rows = read_log(tmp_path / "log.jsonl")
    assert [r["step"] for r in rows] == [2, 4, 6, 8, 10, 12, 12]  # the last is the final eval
    assert "eval" in rows[-1] and all("loss" in r for r in rows[:-1])


def test_non_finite_loss_raises_naming_the_step(tmp_path):
    def bad_batch_fn(step):
        batch = batch_fn(step)
        if step == 3:
            batch["y"] = np.full_like(batch["y"], np.nan)
        return batch

    cfg = _config(tmp_path, checkpoint_every=2)
    with pytest.raises(FloatingPointError, match=r"at step 3\b") as info:
        train(TASK, cfg, bad_batch_fn)
    assert info.value.step == 3
    good = info.value.state  # the NaN update was not applied
    assert int(good.step) == 3
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(_host(good.params)))
    assert latest_step(tmp_path) == 2  # nothing saved at or after the bad step


def test_config_round_trip_and_unknown_key():
    cfg = TrainConfig(steps=7, lr=1e-3, clip_norm=1.0, decay_steps=100, out_dir="x", progress=False)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert TrainConfig.from_dict({"lr": "1e-3", "steps": "7"}).lr == 1e-3  # YAML-style strings
    with pytest.raises(ValueError, match="'learning_rate'"):
        TrainConfig.from_dict({"learning_rate": 0.1})
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)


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


def test_save_and_restore_checkpoint_helpers(tmp_path):
    cfg = TrainConfig(steps=1, out_dir=None, progress=False)
    state = Trainer(TASK, cfg).init_state(batch_fn(0))
    path = save_checkpoint(tmp_path / "ck", state, metrics={"mse": 1.0})
    assert path.name == "0" and latest_step(tmp_path / "ck") == 0
    back = restore_checkpoint(path, state)
    _assert_trees_equal(back, state)
    with pytest.raises(FileNotFoundError):
        restore_checkpoint(tmp_path / "empty")
