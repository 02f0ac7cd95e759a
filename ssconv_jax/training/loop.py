"""A model-agnostic training loop: optax Adam, one jitted :func:`~ssconv_jax.training.state.train_step`,
orbax checkpoints, JSONL logs.

The loop knows nothing about any particular network: a :class:`~ssconv_jax.training.state.TrainTask`
supplies ``init``, ``loss`` and optionally ``evaluate`` / ``best_metric`` / ``best_mode``.

Batches come from ``batch_fn(step) -> {name: np.ndarray}``, which must be a pure function of the
0-based step, and the step's rng is ``fold_in(state.rng_base, step)``: a run resumed from a
checkpoint therefore sees the same data and randomness and ends with the same parameters as an
uninterrupted one.

Devices: the step runs data-parallel over ``TrainConfig.devices`` devices (default all; see
:mod:`ssconv_jax.training.parallel`): the state is replicated, each batch split along its leading
axis, and the loss and batch-norm statistics are means over the global batch, so 1 and N devices
give the same run up to float summation order. One device is the same code path with a 1-device mesh.

Step numbering: ``state.step`` counts applied updates. The update from ``state.step == s`` uses
``batch_fn(s)`` and produces ``state.step == s + 1``; log lines, checkpoints and evaluations are
labelled by the updated count (1 ... ``steps``). The files of ``out_dir`` are described in
:mod:`ssconv_jax.training.run_files` and :mod:`ssconv_jax.training.checkpoints`.

Ctrl-C (KeyboardInterrupt) during the loop checkpoints the last completed step and raises
:class:`TrainingInterrupted`; calling ``train`` again with the same arguments resumes there.
In the main thread the first Ctrl-C (SIGINT) only asks the loop to stop: the step in flight —
most of a step's time is spent inside XLA, where an exception would lose the donated state —
finishes, is logged and checkpointed, then TrainingInterrupted is raised. A second Ctrl-C
interrupts at once (the previous checkpoint is then the resume point).
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ssconv_jax.training.checkpoints import CHECKPOINT_DIR
from ssconv_jax.training.config import TrainConfig, make_optimizer, make_schedule
from ssconv_jax.training.parallel import make_mesh, mesh_size, replicate, replicated_sharding, shard_batch
from ssconv_jax.training.recorder import RunRecorder
from ssconv_jax.training.state import Batch, TrainState, TrainTask, init_train_state, train_step

__all__ = ["NonFiniteLossError", "Trainer", "TrainingInterrupted", "train"]

#: ``batch_fn(step) -> batch``: a pure function of the 0-based step.
BatchFn = Callable[[int], Batch]
Callback = Callable[[int, Mapping[str, float]], None]


class NonFiniteLossError(FloatingPointError):
    """The loss or gradient norm was not finite. ``state`` is the last good state (nothing saved)."""

    def __init__(self, message: str, step: int, state: TrainState | None):
        super().__init__(message)
        self.step = step
        self.state = state


class TrainingInterrupted(KeyboardInterrupt):
    """Training was stopped by a KeyboardInterrupt (Ctrl-C) after saving a resume point.

    A KeyboardInterrupt, so code that does not know it still stops. Attributes:
      step: the step of the checkpoint to resume from (the last completed update); None when
        none could be saved.
      checkpoint_dir: the checkpoint folder (``out_dir/checkpoints``); None when training in memory.
      state: the state at ``step`` when it is still alive (in memory runs can continue from it),
        else None.
    """

    def __init__(self, message: str, step: int | None, checkpoint_dir: Path | None,
                 state: TrainState | None = None):
        super().__init__(message)
        self.step = step
        self.checkpoint_dir = checkpoint_dir
        self.state = state


@contextlib.contextmanager
def _deferred_sigint():
    """While the loop runs: the first SIGINT sets ``flag["stop"]`` (the loop stops after the step
    in flight), a second raises KeyboardInterrupt at once. Only in the main thread and only over
    Python's default handler (a host that installed its own, e.g. a notebook kernel, keeps it)."""
    flag = {"stop": False}
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield flag
        return

    def handler(signum, frame):
        if flag["stop"]:
            raise KeyboardInterrupt
        flag["stop"] = True

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def _due(step: int, every: int, last: int) -> bool:
    """True at multiples of ``every`` (when > 0) and at the run's last step."""
    return step == last or (every > 0 and step % every == 0)


def _alive(tree: Any) -> bool:
    """False if any array was deleted (donated to a step that did not return)."""
    return not any(isinstance(x, jax.Array) and x.is_deleted() for x in jax.tree.leaves(tree))


class Trainer:
    """Owns the optimiser and the jitted train step for one task and config.

    ``trainer.step(state, batch)`` is :func:`~ssconv_jax.training.state.train_step` under one
    ``jax.jit`` with ``state`` donated (its buffers are reused for the output, so do not touch the
    passed-in state afterwards). It is traced once per batch shape; :attr:`compile_count` lets tests
    assert that it is not recompiled.

    The step runs on :attr:`mesh` (``config.devices`` devices): the state is replicated on it,
    each batch sharded along its leading axis (:func:`ssconv_jax.training.parallel.shard_batch`),
    and the output state replicated again.
    """

    def __init__(self, task: TrainTask, config: TrainConfig):
        self.task = task
        self.config = config
        self.schedule = make_schedule(config)
        self.tx = make_optimizer(config)
        self.trace_count = 0
        self.mesh = make_mesh(config.devices)
        n = mesh_size(self.mesh)
        if config.batch_size % n:  # fail before any data is loaded (shard_batch checks each batch)
            raise ValueError(f"TrainConfig.batch_size: {config.batch_size} is not divisible by the {n} "
                             f"devices of the data-parallel mesh (TrainConfig.devices={config.devices})")
        self.replicated = replicated_sharding(self.mesh)
        self._step = jax.jit(self._step_impl, donate_argnums=0, out_shardings=self.replicated)

    @property
    def compile_count(self) -> int:
        """Compiled variants of the train step (the jit cache size; the trace count as fallback)."""
        cache_size = getattr(self._step, "_cache_size", None)
        return cache_size() if cache_size is not None else self.trace_count

    def init_state(self, example_batch: Batch) -> TrainState:
        """:func:`~ssconv_jax.training.state.init_train_state`, replicated on the trainer's mesh."""
        return replicate(init_train_state(self.task, self.config, example_batch), self.mesh)

    def _step_impl(self, state: TrainState, batch: Batch) -> tuple[TrainState, dict[str, jax.Array]]:
        self.trace_count += 1  # python side effect: runs only while tracing
        rng = jax.random.fold_in(state.rng_base, state.step)
        new, metrics = train_step(state, batch, rng, task=self.task, optimizer=self.tx)
        metrics["lr"] = jnp.asarray(self.schedule(state.step), jnp.float32)
        return new, metrics

    def step(self, state: TrainState, batch: Batch) -> tuple[TrainState, dict[str, jax.Array]]:
        """One update: (state at s, batch_fn(s)) -> (state at s + 1, metrics incl. loss/lr/grad_norm).

        ``batch`` is the global batch (in every process, when multi-host); a state not yet on the
        mesh (e.g. from :func:`~ssconv_jax.training.state.init_train_state`) is replicated onto it first."""
        return self._step(replicate(state, self.mesh), shard_batch(batch, self.mesh))

    def train(self, batch_fn: BatchFn, *, resume: bool = True, meta: Mapping[str, Any] | None = None,
              stop_after: int | None = None, callback: Callback | None = None,
              state: TrainState | None = None) -> tuple[TrainState, dict[str, Any]]:
        """Run up to ``config.steps`` updates; see :func:`train`."""
        return _Run(self, batch_fn, resume, meta, stop_after, callback, state).run()


class _Run:
    """The counters and host-side bookkeeping of one ``train`` call (files: :class:`RunRecorder`)."""

    def __init__(self, trainer: Trainer, batch_fn: BatchFn, resume: bool, meta, stop_after, callback,
                 state: TrainState | None):
        self.trainer, self.cfg, self.task = trainer, trainer.config, trainer.task
        self.batch_fn, self.resume, self.meta = batch_fn, resume, meta
        self.stop_after, self.callback, self.state = stop_after, callback, state
        self.rec = RunRecorder(self.cfg, self.task, trainer.replicated)
        self.opened = False

    def run(self) -> tuple[TrainState, dict[str, Any]]:
        cfg, trainer, rec = self.cfg, self.trainer, self.rec
        t_call = time.perf_counter()
        batch = self.batch_fn(0)
        state = self.state if self.state is not None else trainer.init_state(batch)
        evaluate = getattr(self.task, "evaluate", None)
        bar = None
        last_loss, last_eval, steps_done = None, None, 0
        window: dict[str, list[float]] = {}
        window_time, window_steps = 0.0, 0
        stack = contextlib.ExitStack()
        try:
            sigint = stack.enter_context(_deferred_sigint())
            state = rec.open(state, self.resume, self.meta)
            self.opened = True
            start = int(state.step)
            end = cfg.steps if self.stop_after is None else min(cfg.steps, start + self.stop_after)
            bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, desc="train",
                       dynamic_ncols=True)
            if start < end and start != 0:
                batch = self.batch_fn(start)
            for s in range(start, end):
                t0 = time.perf_counter()
                state, metrics = trainer.step(state, batch)
                interrupt = None
                try:
                    if s + 1 < end:  # build the next batch while the device runs this step
                        batch = self.batch_fn(s + 1)
                    # One host sync per step: the loss is checked before anything is logged or saved.
                    host = jax.device_get(metrics)
                except KeyboardInterrupt as e:
                    # The step's input state is donated and gone: finish this step's bookkeeping
                    # (log, eval, checkpoint) so that the resume point is a completed step.
                    interrupt, host = e, jax.device_get(metrics)
                metrics = {k: float(v) for k, v in host.items()}
                dt = time.perf_counter() - t0
                step = s + 1
                if not (math.isfinite(metrics["loss"]) and math.isfinite(metrics["grad_norm"])):
                    raise NonFiniteLossError(
                        f"non-finite training loss {metrics['loss']} (gradient norm "
                        f"{metrics['grad_norm']}) at step {s} (the update with batch_fn({s}) from "
                        f"state.step={s}); stopped, nothing saved for it, state kept at step {s}",
                        step=s, state=state)
                last_loss, steps_done = metrics["loss"], steps_done + 1
                for k, v in metrics.items():
                    window.setdefault(k, []).append(v)
                if steps_done > 1:  # the first step of a call includes compilation
                    window_time, window_steps = window_time + dt, window_steps + 1
                bar.update(1)
                if _due(step, cfg.log_every, cfg.steps):
                    sps = cfg.batch_size * window_steps / window_time if window_time > 0 else None
                    row = {"step": step, **{k: float(np.mean(v)) for k, v in window.items()},
                           "samples_per_s": sps, "time": rec.time_offset + time.perf_counter() - t_call}
                    rec.log(row)
                    bar.set_postfix(loss=f"{row['loss']:.4g}",
                                    **({"samples/s": f"{sps:.1f}"} if sps else {}))
                    window, window_time, window_steps = {}, 0.0, 0
                if evaluate is not None and _due(step, cfg.eval_every, cfg.steps):
                    last_eval = {k: float(v) for k, v in dict(evaluate(state)).items()}
                    rec.record_eval(state, step, last_eval)
                if _due(step, cfg.checkpoint_every, cfg.steps):
                    rec.save(state)
                if self.callback is not None:
                    self.callback(step, metrics)
                if interrupt is None and sigint["stop"]:  # Ctrl-C during the step: it is saved now
                    interrupt = KeyboardInterrupt()
                if interrupt is not None:
                    raise interrupt
            if self.stop_after is not None:
                rec.save(state)  # an intentional stop is a resume point
        except KeyboardInterrupt as e:
            raise self._interrupted(state) from e
        finally:
            stack.close()  # Python's SIGINT handler is back
            if bar is not None:
                bar.close()
            rec.close()
        if last_loss is None:  # nothing ran in this call: the log's last loss
            last_loss = rec.last_logged_loss()
        return state, {
            "steps": int(state.step), "steps_this_call": steps_done,
            "completed": int(state.step) >= cfg.steps, "seconds": time.perf_counter() - t_call,
            "final_loss": last_loss, "last_eval": last_eval, "best_metric": rec.best_metric,
            "best_value": rec.best_value, "best_step": rec.best_step,
            "compile_count": trainer.compile_count, "paths": rec.finish()}

    def _interrupted(self, state: TrainState) -> TrainingInterrupted:
        """Checkpoint ``state`` (the last completed step) if it is still alive; the exception to raise."""
        rec = self.rec
        ckpt_dir = None if rec.out is None else rec.out / CHECKPOINT_DIR
        if not self.opened:  # e.g. while restoring: whatever was saved before is untouched
            return TrainingInterrupted("interrupted before the first step; nothing saved; rerun the "
                                       "same command to resume", None, ckpt_dir)
        if not _alive(state):  # interrupted while a step was being dispatched: its input is gone
            step = rec.last_saved if rec.last_saved >= 0 else None
            where = f"checkpoint at step {step} is the latest" if step is not None else "no checkpoint saved"
            warnings.warn("interrupted inside a train step: no checkpoint for the current step",
                          stacklevel=3)
            return TrainingInterrupted(f"interrupted inside a train step; {where}; rerun the same "
                                       "command to resume", step, ckpt_dir)
        step = int(state.step)
        if not rec.save(state):
            return TrainingInterrupted(f"interrupted at step {step}; nothing saved (TrainConfig.out_dir "
                                       "is None)", step, None, state)
        return TrainingInterrupted(f"checkpoint at step {step} saved; rerun the same command to resume",
                                   step, ckpt_dir, state)


def train(task: TrainTask, config: TrainConfig, batch_fn: BatchFn, *, resume: bool = True,
          meta: Mapping[str, Any] | None = None, stop_after: int | None = None,
          callback: Callback | None = None,
          state: TrainState | None = None) -> tuple[TrainState, dict[str, Any]]:
    """Train ``task`` for ``config.steps`` updates on ``batch_fn(step)`` batches.

    Args:
      task: a :class:`~ssconv_jax.training.state.TrainTask` (or any object with its attributes).
      config: the :class:`~ssconv_jax.training.config.TrainConfig`.
      batch_fn: ``batch_fn(step) -> {name: np.ndarray}``, a pure function of the 0-based step with
        the same shapes every step (a new shape recompiles the step).
      resume: continue from the latest checkpoint in ``out_dir/checkpoints`` when there is one
        (log lines after it are dropped); a newer step that does not restore is moved to
        ``out_dir/skipped_checkpoints/`` with a warning saying why, and the run continues from
        the newest one that does. False refuses to start over existing checkpoints.
      meta: JSON-serialisable dict stored in ``config.json`` (e.g. the model config); None keeps
        the one already there.
      stop_after: run at most this many updates in this call, then checkpoint and return
        (``summary['completed']`` is False); a later call resumes.
      callback: ``callback(step, metrics)`` after each update (host floats).
      state: start from this state instead of initialising from ``config.seed`` (ignored when a
        checkpoint is resumed). It is donated.

    Returns:
      (final TrainState, summary) with summary keys ``steps``, ``steps_this_call``, ``completed``,
      ``seconds``, ``final_loss``, ``last_eval``, ``best_metric``, ``best_value``, ``best_step``,
      ``compile_count`` and ``paths`` (out_dir, checkpoints, best, log, config, plot).

    Raises:
      NonFiniteLossError (a FloatingPointError) naming the step whose loss or gradient was not
      finite; the non-finite update is not applied and not saved.
      FolderLockedError naming the pid of another process that trains into ``out_dir`` (the
      folder is locked for the call: ``out_dir/run.lock``); CheckpointRestoreError when no
      checkpoint of ``out_dir`` restores.
      TrainingInterrupted (a KeyboardInterrupt) on Ctrl-C, or a KeyboardInterrupt raised in
      ``batch_fn`` or ``callback``: the last completed step is checkpointed first (an interrupt
      while the next batch is built waits for the running step's log, eval and checkpoint).
    """
    return Trainer(task, config).train(batch_fn, resume=resume, meta=meta, stop_after=stop_after,
                                       callback=callback, state=state)
