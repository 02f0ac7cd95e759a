"""The run drivers every task shares: :func:`fit` (train a run folder, resumable), :func:`demo`
(synthetic data -> fit -> evaluate -> summary), :func:`eval_folder` (one results folder per
dataset and split) and :class:`Report` (what a command prints, and its summary).

A task plugs in through :class:`TaskHooks`: how to read its training samples, resolve the model
config from them, build its batches and its training task. Everything else (resume checks,
object ids, the validation split, the trainer call and its metadata, the summary) is here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax

from ssconv_jax.common.config import ConfigError
from ssconv_jax.common.filelock import folder_lock
from ssconv_jax.common.jsonio import write_json
from ssconv_jax.pipelines.run_config import apply_overrides, config_differences
from ssconv_jax.pipelines.scaffold import check_overflow, objects_of, split_train_val
from ssconv_jax.training.checkpoints import latest_step
from ssconv_jax.training.loop import train as run_training
from ssconv_jax.training.run_files import CONFIG_FILE, load_run_config

__all__ = ["DemoConfig", "Report", "TaskHooks", "demo", "eval_folder", "fit", "results_folder",
           "time_lines"]

EVAL_DIR = "eval"
SOURCE_FILE = "source.json"
DEMO_SUMMARY = "demo_summary.json"


@dataclass(frozen=True)
class Report:
    """What a command prints (``text``: tables and timing lines) and a JSON-ready ``summary``;
    ``result`` is the task's own result object (e.g. an EvalResult) for library use."""

    text: str
    summary: dict
    result: Any = None


@dataclass(frozen=True)
class DemoConfig:
    """A demo preset: the run config (``run``; its ``dataset`` is set to the generated data)
    and the synthetic data to generate (``data``: an object with ``present(root) -> bool``,
    ``generate(root, progress) -> str`` (a line to print), ``test_root(root) -> Path`` and
    ``describe() -> dict``; see :mod:`ssconv_jax.pipelines.presets`)."""

    name: str
    run: Any
    data: Any


@dataclass(frozen=True)
class TaskHooks:
    """The task-specific steps of :func:`fit`.

    name: the task ("instance", ...), stored as ``meta["task"]`` of the run folder.
    config_class: its run config class (``from_dict`` of the saved config).
    load_samples(config, progress) -> samples of the train split (each with ``obj_id``).
    build_model(config, model, train_samples) -> the model config with everything the data
        decides filled in (capacities, size priors); ``model`` already has the ``object_ids``.
    batches(config, model, train_samples) -> a StepBatches.
    task(config, val_samples) -> the TrainTask (``config`` is resolved: model, objects, train).
    """

    name: str
    config_class: type
    load_samples: Callable
    build_model: Callable
    batches: Callable
    task: Callable


def fit(hooks: TaskHooks, config, out_dir, *, resume: bool = True, progress: bool = True,
        stop_after: int | None = None, samples=None) -> dict:
    """Train ``config`` into the run folder ``out_dir``; returns {"state", "summary"}.

    A folder that already holds a run of this task (a checkpoint) is resumed: the given config
    must equal the one the run was started with (otherwise ValueError listing each differing
    key), except for a larger ``train.steps``, which extends the run. The run keeps the config
    it resolved (measured capacities, object ids, decay steps), so it rebuilds the identical
    network. ``config.json`` stores ``meta = {"task", "run": resolved config, "given": config as
    given}``; the saved configs are validated as a fresh one is (errors name config.json). A
    ``config.json`` without any checkpoint (a run that died before its first one) is not
    resumed: the given config replaces it, with a warning.

    The folder is locked for the call (``run.lock``): a second process training into it gets
    FolderLockedError naming the first one's pid. ``samples`` (optional) are trained on
    instead of reading ``config.dataset``.
    """
    out_dir = Path(out_dir)
    # one process at a time in a run folder (process 0 of a multi-process run holds it for all)
    lock = folder_lock(out_dir) if jax.process_index() == 0 else contextlib.nullcontext()
    with lock:
        given = config
        if resume and (out_dir / CONFIG_FILE).exists():
            if latest_step(out_dir) is None:
                # a run that died before its first checkpoint has nothing to resume: its config
                # must not stand in for the given one (which is validated and used instead)
                warnings.warn(f"{out_dir / CONFIG_FILE}: that run saved no checkpoint; starting "
                              "afresh with the given settings (its config.json is replaced)",
                              stacklevel=3)
            else:
                config = _resumed_config(hooks, out_dir, given)
        if samples is None:
            samples = hooks.load_samples(config, progress)
        objects, samples = objects_of(samples, config.objects)
        train_s, val_s = split_train_val(samples, getattr(config, "val_fraction", 0.0),
                                         config.train.seed)
        model = hooks.build_model(config, dataclasses.replace(config.model, object_ids=objects),
                                  train_s)
        batches = hooks.batches(config, model, train_s)
        tcfg = dataclasses.replace(config.train, out_dir=os.fspath(out_dir), progress=progress)
        config = dataclasses.replace(config, objects=objects, model=model, train=tcfg)
        # what config.json will hold must load back (resume, evaluate): checked before writing
        hooks.config_class.from_dict(config.to_dict())
        task = hooks.task(config, val_s)
        t0 = time.time()
        state, summary = run_training(task, tcfg, batches, resume=resume,
                                      meta={"task": hooks.name, "run": config.to_dict(),
                                            "given": given.to_dict()},
                                      stop_after=stop_after, callback=check_overflow)
    summary["train_seconds"] = time.time() - t0
    summary["config"] = config.to_dict()
    summary["n_train"], summary["n_val"] = len(train_s), len(val_s)
    return {"state": state, "summary": summary}


def _resumed_config(hooks: TaskHooks, out_dir: Path, given):
    """The resolved config of the run in ``out_dir`` (which has a checkpoint), validated the
    same way as a fresh one (errors name config.json); ``given`` must equal the config the run
    was started with, except for a larger ``train.steps``."""
    path = out_dir / CONFIG_FILE
    _, meta = load_run_config(out_dir)
    if meta.get("task") != hooks.name:
        raise ValueError(f"out_dir: {out_dir} holds a {meta.get('task')!r} run, not {hooks.name!r}")
    try:
        saved = hooks.config_class.from_dict(meta["run"])
        # compared in its current form: a field added since the run was started reads as its
        # default, which the given config then also has unless it sets it
        saved_given = hooks.config_class.from_dict(meta["given"]) if "given" in meta else None
    except KeyError:
        raise ConfigError(f"{path}: meta has no 'run' config") from None
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    if saved_given is not None:
        diffs = config_differences(saved_given.to_dict(), given.to_dict())
        if diffs:
            raise ValueError(f"out_dir: {out_dir} holds a run started with other settings "
                             f"(only a larger train.steps may change): {'; '.join(diffs)}")
        saved = dataclasses.replace(saved, train=dataclasses.replace(
            saved.train, steps=given.train.steps))
    return saved


def eval_folder(run_dir, dataset, split: str) -> Path:
    """``<run>/eval/<dataset folder name>-<split>/`` (``/`` of a split as ``_``), created, with
    ``source.json`` naming the dataset and split; a folder of the same name that holds another
    dataset's results gets a suffix of the dataset path's hash instead (never overwritten)."""
    source = {"dataset": None if dataset is None else os.path.abspath(os.fspath(dataset)),
              "split": split}
    base = (Path(source["dataset"]).name if dataset is not None else "samples") or "dataset"
    name = f"{base}-{split.replace('/', '_').replace(os.sep, '_')}"
    folder = Path(run_dir) / EVAL_DIR / name
    marker = folder / SOURCE_FILE
    if marker.exists():
        if json.loads(marker.read_text()) != source:
            digest = hashlib.sha1(str(source).encode()).hexdigest()[:8]
            folder = folder.with_name(f"{name}-{digest}")
            marker = folder / SOURCE_FILE
    if not marker.exists():
        write_json(marker, source)
    return folder


def results_folder(run_dir, dataset, split: str, files, *, out_dir=None,
                   overwrite: bool = False) -> Path:
    """The folder an evaluation writes ``files`` into: ``out_dir``, else
    :func:`eval_folder`. Checked before the evaluation runs: results already there are not
    replaced unless ``overwrite`` (FileExistsError naming the file)."""
    folder = Path(out_dir) if out_dir else eval_folder(run_dir, dataset, split)
    existing = [folder / f for f in files if (folder / f).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} holds the results of an earlier evaluation; pass "
                              "overwrite=True (--overwrite) to replace them, or another out_dir "
                              "(--out)")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def time_lines(seconds: dict, run_dir) -> str:
    """The demo's timing line and run folder line."""
    return (f"time: data {seconds['data']:.0f} s, training {seconds['train']:.0f} s, evaluation "
            f"{seconds['eval']:.0f} s, total {seconds['total'] / 60:.1f} min\n"
            f"run folder: {run_dir} (checkpoints, training.png, log.jsonl, {EVAL_DIR}/)")


@dataclass
class _Timer:
    start: float = field(default_factory=time.time)

    def lap(self) -> float:
        now = time.time()
        dt, self.start = now - self.start, now
        return dt


def demo(config: DemoConfig, out_dir, *, train: Callable, evaluate: Callable, progress: bool = True,
         overrides=None, resume: bool = True) -> Report:
    """Generate ``config.data`` under ``out_dir/data`` unless it is there, train ``config.run``
    (with ``overrides``) into ``out_dir/run``, evaluate it and write ``demo_summary.json``.

    ``train`` is the task's train function; ``evaluate(run_dir, test_root, progress) ->
    Report`` scores the held-out data. Returns a Report of the evaluation text plus the timing
    lines, and the summary (preset, data, evaluation, seconds, run_dir, training summary).
    """
    out_dir = Path(out_dir)
    data_dir = out_dir / "data"
    t0 = time.time()
    timer = _Timer()
    if not config.data.present(data_dir):
        print(f"generating the synthetic dataset in {data_dir} ...")
        print(config.data.generate(data_dir, progress))
    t_data = timer.lap()
    run = apply_overrides(dataclasses.replace(config.run, dataset=os.fspath(data_dir)), overrides)
    run_dir = out_dir / "run"
    trained = train(run, run_dir, resume=resume, progress=progress)
    t_train = timer.lap()
    ev = evaluate(run_dir, config.data.test_root(data_dir), progress)
    seconds = {"data": t_data, "train": t_train, "eval": timer.lap(), "total": time.time() - t0}
    summary = {"preset": config.name, "data": config.data.describe(), **ev.summary,
               "seconds": seconds, "run_dir": os.fspath(run_dir),
               "train": {k: v for k, v in trained["summary"].items() if k != "config"}}
    write_json(out_dir / DEMO_SUMMARY, summary)
    return Report(f"{ev.text}\n{time_lines(seconds, run_dir)}", summary, ev.result)
