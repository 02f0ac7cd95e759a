"""What one ``train`` call records in its run folder: ``config.json``, log lines, the periodic and
the best checkpoints, and, when resuming, the restore of the newest checkpoint that restores.
The folder is locked from :meth:`RunRecorder.open` to :meth:`RunRecorder.close`
(:mod:`ssconv_jax.common.filelock`), so two processes never train into it at once.

:class:`RunRecorder` is the stateful side of :mod:`ssconv_jax.training.run_files` (plain files)
and :mod:`ssconv_jax.training.checkpoints` (orbax); the loop (:mod:`ssconv_jax.training.loop`)
drives it. With ``out_dir=None`` it writes nothing and only keeps track of the best evaluation.
"""

from __future__ import annotations

import contextlib
import shutil
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import jax
import orbax.checkpoint as ocp

from ssconv_jax.common.filelock import folder_lock
from ssconv_jax.training.checkpoints import (
    BEST_DIR,
    CHECKPOINT_DIR,
    abstract_tree,
    restore_newest,
    skipped_message,
)
from ssconv_jax.training.config import TrainConfig
from ssconv_jax.training.run_files import (
    CONFIG_FILE,
    LOG_FILE,
    PLOT_FILE,
    load_run_config,
    log_line,
    plot_log,
    read_log,
    save_run_config,
    truncate_log,
)
from ssconv_jax.training.state import TrainState, TrainTask

__all__ = ["OPTIMIZER_FIELDS", "SKIPPED_DIR", "RunRecorder"]

#: Sub-folder of a run folder where the checkpoints that did not restore on resume are kept.
SKIPPED_DIR = "skipped_checkpoints"
#: TrainConfig fields that change the trajectory: resuming with other values warns.
OPTIMIZER_FIELDS = ("batch_size", "lr", "b1", "b2", "decay_steps", "decay_rate", "clip_norm", "seed")


class RunRecorder:
    """The run folder of one ``train`` call, from :meth:`open` to :meth:`close`.

    Attributes:
      out: the absolute run folder, or None (in memory: nothing is written).
      writer: whether this process writes the plain files (process 0; every process saves
        checkpoints, orbax coordinates them).
      time_offset: seconds already spent on the run by earlier calls (from the kept log).
      last_saved: the latest step with a periodic checkpoint (-1 if none).
      best_value, best_step: the best evaluation so far by ``task.best_metric`` (None if none).
    """

    def __init__(self, config: TrainConfig, task: TrainTask, sharding: jax.sharding.Sharding):
        self.config, self.task, self.sharding = config, task, sharding
        self.out = None if config.out_dir is None else Path(config.out_dir).absolute()
        self.ckpt: ocp.CheckpointManager | None = None
        self.best_mngr: ocp.CheckpointManager | None = None
        self.log_file: IO[str] | None = None
        self.best_value: float | None = None
        self.best_step: int | None = None
        self.last_saved = -1
        self.time_offset = 0.0
        self.writer = True
        self._lock = contextlib.ExitStack()  # the run folder's lock, from open() to close()
        self.best_metric: str | None = getattr(task, "best_metric", None)
        self.best_mode: str = getattr(task, "best_mode", "max")
        if self.best_metric is not None and self.best_mode not in ("max", "min"):
            raise ValueError(f"best_mode must be 'max' or 'min', got {self.best_mode!r}")

    def open(self, start_state: TrainState, resume: bool, meta: Mapping[str, Any] | None) -> TrainState:
        """Lock the run folder, create the run files and managers; returns the newest checkpoint
        that restores when resuming (a damaged newer one is moved to ``skipped_checkpoints/``
        with a warning saying why), else ``start_state``.

        Raises FolderLockedError when another process trains into the folder, FileExistsError
        over existing checkpoints when not ``resume``, CheckpointRestoreError when no
        checkpoint restores."""
        cfg, out = self.config, self.out
        if out is None:
            return start_state
        # only process 0 writes the plain files, so processes sharing out_dir do not interleave
        # lines; it alone holds the folder's lock (the others are the same run)
        self.writer = jax.process_index() == 0
        if self.writer:
            self._lock.enter_context(folder_lock(out))
        out.mkdir(parents=True, exist_ok=True)
        keep = cfg.keep_checkpoints or None
        self.ckpt = ocp.CheckpointManager(out / CHECKPOINT_DIR,
                                          options=ocp.CheckpointManagerOptions(max_to_keep=keep))
        latest = self.ckpt.latest_step()
        if latest is not None and not resume:
            raise FileExistsError(f"{out / CHECKPOINT_DIR} already holds step {latest}; "
                                  "pass resume=True or use a fresh out_dir")
        state = start_state
        if latest is not None:  # restored before anything is written: a refusal changes nothing
            latest, state = self._restore_newest(start_state)
            self.last_saved = latest
        if (out / CONFIG_FILE).exists():
            old_cfg, old_meta = load_run_config(out)
            meta = old_meta if meta is None else meta
            changed = [f for f in OPTIMIZER_FIELDS if getattr(old_cfg, f) != getattr(cfg, f)]
            if changed and latest is not None:
                warnings.warn(f"resuming {out} with changed settings {changed}: the run will not "
                              "match an uninterrupted one", stacklevel=4)
        if self.writer:
            save_run_config(out, cfg, meta)
        restored = int(state.step)
        name = self.best_metric
        if name is not None and getattr(self.task, "evaluate", None) is not None:
            self.best_mngr = ocp.CheckpointManager(out / BEST_DIR, options=ocp.CheckpointManagerOptions(
                max_to_keep=1, best_fn=lambda m: m[name], best_mode=self.best_mode))
            for s in self.best_mngr.all_steps():  # a best from after the restore point is stale
                if s > restored:
                    self.best_mngr.delete(s)
            self.best_step = self.best_mngr.best_step()
            if self.best_step is not None:
                self.best_value = float(self.best_mngr.metrics(self.best_step)[name])
        if self.writer:
            self.time_offset = truncate_log(out / LOG_FILE, restored)
            self.log_file = open(out / LOG_FILE, "a")  # noqa: SIM115 - closed in close()
        return state

    def _restore_newest(self, start_state: TrainState) -> tuple[int, TrainState]:
        """(step, state) of the newest checkpoint that restores, straight onto the mesh. Newer
        steps that do not restore are moved out of ``checkpoints/`` (the run saves those step
        numbers again) into ``skipped_checkpoints/``, not deleted, with one warning line."""
        skeleton = abstract_tree(start_state, self.sharding)
        step, state, skipped = restore_newest(self.ckpt, lambda _: skeleton)
        if skipped:
            moved = []
            if self.writer:
                for s, _ in skipped:
                    dest = self.out / SKIPPED_DIR / str(s)
                    n = 1
                    while dest.exists():  # an earlier skip of the same step number
                        dest, n = self.out / SKIPPED_DIR / f"{s}-{n}", n + 1
                    dest.parent.mkdir(exist_ok=True)
                    shutil.move(self.out / CHECKPOINT_DIR / str(s), dest)
                    moved.append(dest.name)
                self.ckpt.reload()
            where = f"; moved to {SKIPPED_DIR}/{', '.join(moved)}" if moved else ""
            warnings.warn(skipped_message(self.out / CHECKPOINT_DIR, skipped, step) + where,
                          stacklevel=5)
        return step, state

    def close(self):
        """Wait for pending checkpoint writes, close the managers and the log, release the
        folder's lock."""
        try:
            for manager in (self.ckpt, self.best_mngr):
                if manager is not None:
                    manager.wait_until_finished()  # async saves must land before we return or raise
                    manager.close()
            self.ckpt = self.best_mngr = None
            if self.log_file is not None:
                self.log_file.close()
                self.log_file = None
        finally:
            self._lock.close()

    def log(self, row: Mapping[str, Any]):
        """Append one line to ``log.jsonl`` (flushed, so a crash keeps it)."""
        if self.log_file is not None:
            self.log_file.write(log_line(row))
            self.log_file.flush()

    def save(self, state: TrainState) -> bool:
        """Checkpoint ``state`` (asynchronously) unless its step is already saved; True if it is
        (or was) saved, False in memory."""
        step = int(state.step)
        if self.ckpt is None:
            return False
        if step > self.last_saved:
            self.ckpt.save(step, args=ocp.args.StandardSave(state))
            self.last_saved = step
        return True

    def record_eval(self, state: TrainState, step: int, metrics: Mapping[str, float]):
        """Log an evaluation and checkpoint ``state`` as the best when it beats the best so far."""
        self.log({"step": step, "eval": dict(metrics)})
        name = self.best_metric
        if name is None:
            return
        if name not in metrics:
            raise KeyError(f"task.evaluate returned {sorted(metrics)}, no best_metric {name!r}")
        value = metrics[name]
        if self.best_value is None or (value > self.best_value if self.best_mode == "max"
                                       else value < self.best_value):
            self.best_value, self.best_step = value, step
            if self.best_mngr is not None:
                self.best_mngr.save(step, args=ocp.args.StandardSave(state), metrics=dict(metrics))

    def last_logged_loss(self) -> float | None:
        """The loss of the log's last training line (None without one)."""
        log = None if self.out is None else self.out / LOG_FILE
        if log is None or not log.exists():
            return None
        losses = [r["loss"] for r in read_log(log) if "loss" in r]
        return losses[-1] if losses else None

    def finish(self) -> dict[str, str]:
        """Plot the log (process 0) and return the run's paths: out_dir, checkpoints, log,
        config, best (when there is one) and plot (when drawn); ``{}`` in memory."""
        if self.out is None:
            return {}
        log = self.out / LOG_FILE
        paths = {"out_dir": str(self.out), "checkpoints": str(self.out / CHECKPOINT_DIR),
                 "log": str(log), "config": str(self.out / CONFIG_FILE)}
        if self.best_step is not None:
            paths["best"] = str(self.out / BEST_DIR)
        if self.writer and log.exists() and log.stat().st_size > 0:
            paths["plot"] = str(plot_log(log, self.out / PLOT_FILE))
        return paths
