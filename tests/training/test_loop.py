"""The generic training loop (ssconv_jax/training/loop.py) on the tiny regression task: files,
single compilation, resume after a stop, a Ctrl-C or a crash, non-finite losses."""

import dataclasses
import signal

import jax
import numpy as np
import pytest

from ssconv_jax.training.checkpoints import latest_step, restore_checkpoint
from ssconv_jax.training.loop import NonFiniteLossError, Trainer, TrainingInterrupted, train
from ssconv_jax.training.run_files import load_run_config, read_log
from ssconv_jax.training.state import TrainState
from tests.training.tiny_regression import TASK, assert_trees_equal, batch_fn, config, evaluate, host

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("loop_runs")


def test_train_end_to_end_files_and_single_compile(tmp_path):
    cfg = config(tmp_path, steps=40, log_every=5, checkpoint_every=10, eval_every=10, lr=0.02)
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
    assert_trees_equal(raw["params"], state.params)
    assert_trees_equal(raw["batch_stats"], state.batch_stats)
    assert int(raw["step"]) == 40
    # restore into a TrainState (abstract target) and from the best folder
    target = jax.eval_shape(Trainer(TASK, cfg).init_state, batch_fn(0))
    restored = restore_checkpoint(tmp_path / "checkpoints", target)
    assert isinstance(restored, TrainState)
    assert_trees_equal(restored, state)
    best = restore_checkpoint(tmp_path / "best", target)
    assert int(best.step) == summary["best_step"]
    assert evaluate(best)["mse"] == pytest.approx(summary["best_value"])
    older = restore_checkpoint(tmp_path / "checkpoints" / "30")
    assert int(older["step"]) == 30

    # an already finished run resumes as a no-op
    state2, summary2 = train(TASK, cfg, batch_fn)
    assert summary2["steps_this_call"] == 0 and int(state2.step) == 40
    assert summary2["final_loss"] == train_rows[-1]["loss"]  # from the log
    assert len(read_log(tmp_path / "log.jsonl")) == len(rows)
    with pytest.raises(FileExistsError):
        train(TASK, cfg, batch_fn, resume=False)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """The uninterrupted 12-step run that the interrupted ones must reproduce: (state, summary, dir)."""
    out = tmp_path_factory.mktemp("full")
    state, summary = train(TASK, config(out), batch_fn)
    return state, summary, out


def _log_steps(d):
    rows = read_log(d / "log.jsonl")
    return [r["step"] for r in rows if "loss" in r], [r["step"] for r in rows if "eval" in r]


def _assert_same_run(resumed, summary, part_dir, full_run):
    full, full_summary, full_dir = full_run
    assert summary["best_step"] == full_summary["best_step"]
    assert_trees_equal(resumed.params, full.params)
    assert_trees_equal(resumed.batch_stats, full.batch_stats)
    assert_trees_equal(resumed.opt_state, full.opt_state)
    assert int(resumed.step) == int(full.step) == 12
    # the resumed log has each step once, the same steps as the uninterrupted one
    assert _log_steps(part_dir) == _log_steps(full_dir) == (list(range(2, 13, 2)), [4, 8, 12])
    full_evals = [r["eval"] for r in read_log(full_dir / "log.jsonl") if "eval" in r]
    part_evals = [r["eval"] for r in read_log(part_dir / "log.jsonl") if "eval" in r]
    for a, b in zip(full_evals, part_evals, strict=True):
        assert a["mse"] == pytest.approx(b["mse"], abs=1e-6)


def test_interrupted_and_resumed_matches_uninterrupted(tmp_path, full_run):
    cfg = config(tmp_path)
    s1, sum1 = train(TASK, cfg, batch_fn, stop_after=4)  # stop on purpose at step 4
    assert int(s1.step) == 4 and not sum1["completed"] and latest_step(tmp_path) == 4

    def interrupt_at_7(step, metrics):
        if step == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as info:  # "Ctrl-C" at step 7: checkpointed, then raised
        train(TASK, cfg, batch_fn, callback=interrupt_at_7)
    assert isinstance(info.value, TrainingInterrupted)
    assert info.value.step == 7 and info.value.checkpoint_dir == tmp_path / "checkpoints"
    assert str(info.value) == "checkpoint at step 7 saved; rerun the same command to resume"
    assert latest_step(tmp_path) == 7

    trainer = Trainer(TASK, cfg)
    resumed, summary = trainer.train(batch_fn)
    assert summary["steps_this_call"] == 5 and trainer.compile_count == 1  # none after a resume
    _assert_same_run(resumed, summary, tmp_path, full_run)


def test_ctrl_c_in_batch_fn_saves_the_last_completed_step_and_resumes_identically(tmp_path, full_run):
    """A KeyboardInterrupt while batch 8 is built (step 8 is running on the device): step 8 is
    finished (its log line, eval and checkpoint), saved, and TrainingInterrupted raised."""
    cfg = config(tmp_path)
    calls = []

    def interrupted_batch_fn(step):
        calls.append(step)
        if step == 8 and calls.count(8) == 1:
            raise KeyboardInterrupt
        return batch_fn(step)

    with pytest.raises(TrainingInterrupted, match=r"^checkpoint at step 8 saved; rerun the same command "
                                                  r"to resume$") as info:
        train(TASK, cfg, interrupted_batch_fn)
    assert info.value.step == 8 and latest_step(tmp_path) == 8  # not a periodic checkpoint step
    assert info.value.checkpoint_dir == tmp_path / "checkpoints"
    assert _log_steps(tmp_path) == ([2, 4, 6, 8], [4, 8])
    assert int(info.value.state.step) == 8

    resumed, summary = train(TASK, cfg, interrupted_batch_fn)
    assert summary["steps_this_call"] == 4 and calls[-6:] == [8, 0, 8, 9, 10, 11]  # 0: init shapes
    _assert_same_run(resumed, summary, tmp_path, full_run)
    # log windows start at the resume point, which is a log step here: every line is identical
    full_rows = [r for r in read_log(full_run[2] / "log.jsonl") if "loss" in r]
    part_rows = [r for r in read_log(tmp_path / "log.jsonl") if "loss" in r]
    for a, b in zip(full_rows, part_rows, strict=True):
        for key in ("loss", "mae", "grad_norm", "lr"):
            assert a[key] == pytest.approx(b[key], abs=1e-6)


def test_ctrl_c_in_memory_keeps_the_state():
    cfg = config(None, eval_every=0)

    def interrupt_at_3(step, metrics):
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted, match="interrupted at step 3; nothing saved") as info:
        train(TASK, cfg, batch_fn, callback=interrupt_at_3)
    assert info.value.step == 3 and info.value.checkpoint_dir is None
    state, summary = train(TASK, cfg, batch_fn, state=info.value.state)  # continue in memory
    assert int(state.step) == 12 and summary["steps_this_call"] == 9


def test_crash_then_resume_drops_log_lines_after_the_checkpoint(tmp_path):
    cfg = config(tmp_path, eval_every=0)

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

    cfg = config(tmp_path, checkpoint_every=2)
    with pytest.raises(FloatingPointError, match=r"at step 3\b") as info:
        train(TASK, cfg, bad_batch_fn)
    assert isinstance(info.value, NonFiniteLossError) and info.value.step == 3
    good = info.value.state  # the NaN update was not applied
    assert int(good.step) == 3
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(host(good.params)))
    assert latest_step(tmp_path) == 2  # nothing saved at or after the bad step


def test_ctrl_c_inside_the_device_step_finishes_and_saves_that_step(tmp_path, full_run):
    """SIGINT delivered while step 5 runs inside XLA (a host callback of the loss raises it):
    the step in flight completes, is checkpointed, and TrainingInterrupted names it; the resumed
    run equals the uninterrupted one. (Raised as an exception there, it would lose the donated
    state.)"""
    calls = []

    def sigint_at_step_5(step):
        calls.append(int(step))
        if int(step) == 5 and calls.count(5) == 1:
            signal.raise_signal(signal.SIGINT)

    def loss(params, batch_stats, batch, rng, train):
        jax.debug.callback(sigint_at_step_5, batch["step"])
        return TASK.loss(params, batch_stats, batch, rng, train)

    task = dataclasses.replace(TASK, loss=loss)
    cfg = config(tmp_path)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a plain process
    try:
        with pytest.raises(TrainingInterrupted, match=r"^checkpoint at step 6 saved") as info:
            train(task, cfg, lambda s: {**batch_fn(s), "step": np.int32(s)})
        assert latest_step(tmp_path) == 6 and info.value.step == 6
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
        resumed, summary = train(task, cfg, lambda s: {**batch_fn(s), "step": np.int32(s)})
    finally:
        signal.signal(signal.SIGINT, previous)
    assert summary["steps_this_call"] == 6
    assert_trees_equal(host(resumed.params), host(full_run[0].params))
