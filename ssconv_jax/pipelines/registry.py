"""The task registry: what the ``ssconv-jax`` command (and any other front end) needs to know
about each task, so that it has no per-task branches.

>>> from ssconv_jax.pipelines.registry import get_task, task_of_run
>>> spec = get_task("category")
>>> cfg = spec.presets["cpu"]().run            # a CategoryRunConfig
>>> out = spec.train(cfg, "runs/cat")          # {"state", "summary"}
>>> print(spec.evaluate("runs/cat").text)      # the tables the CLI prints
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from ssconv_jax.pipelines.category_predict import predict_many_category
from ssconv_jax.pipelines.category_run import (
    CategoryRunConfig,
    demo_category,
    describe_category_eval,
    evaluate_category,
    train_category,
)
from ssconv_jax.pipelines.driver import DemoConfig, Report
from ssconv_jax.pipelines.instance_predict import predict_many_instance
from ssconv_jax.pipelines.instance_run import (
    InstanceRunConfig,
    demo_instance,
    describe_instance_eval,
    evaluate_instance,
    evaluation_summary,
    predict_instance,
    train_instance,
)
from ssconv_jax.pipelines.presets import (
    category_cpu,
    category_gpu,
    instance_cpu,
    instance_gpu,
    tracking_cpu,
)
from ssconv_jax.pipelines.tracking_predict import track_frames_folder
from ssconv_jax.pipelines.tracking_run import (
    TrackingRunConfig,
    demo_tracking,
    describe_tracking_eval,
    evaluate_tracking,
    train_tracking,
)
from ssconv_jax.training.export import is_exported, load_exported
from ssconv_jax.training.run_files import CONFIG_FILE

__all__ = ["TASKS", "DemoConfig", "Report", "TaskSpec", "get_task", "task_of_run"]


@dataclass(frozen=True)
class TaskSpec:
    """One task.

    name: "instance" | "category" | "tracking" (``meta["task"]`` of its run folders).
    run_config: its run config class (ConfigMixin: ``to_dict`` / ``from_dict`` / ``load``).
    presets: preset name -> function returning a DemoConfig (``.run`` is the run config).
    train(config, out_dir, *, resume=True, progress=True, stop_after=None, samples=None)
        -> {"state", "summary"}.
    evaluate(run_dir, *, dataset=None, split=None, objects=None, out_dir=None, progress=True,
        which="best", overwrite=False, **task_options) -> Report (``.text`` what to print,
        ``.summary``); existing results are replaced only with ``overwrite``.
    demo(out_dir, preset="cpu", *, progress=True, overrides=None, resume=True) -> Report.
    predict(run_dir, points, rgb=None, obj_id=None, n_iter=None, which="best") -> dict, or None
        where the task has no single-cloud prediction (``run_dir``: a run folder or its
        exported file, as for every function here that reads a run).
    predict_many(run_dir, detections, *, out_dir, batch_size, n_iter, which, viz_dir, models,
        progress) -> Report: poses of many segmented objects (a dataset split or a folder of
        frames) in one compiled batch shape, with result files; None where the task has none.
    track(run_dir, *, frames, init, out_dir, which, viz_dir, progress, overwrite) -> Report:
        one object tracked through a frames folder from its initial pose file ``init``; None
        where the task does not track.
    """

    name: str
    run_config: type
    presets: Mapping[str, Callable[[], DemoConfig]]
    train: Callable
    evaluate: Callable
    demo: Callable
    predict: Callable | None = None
    predict_many: Callable | None = None
    track: Callable | None = None


def _reporting(evaluate: Callable, describe: Callable, summarize: Callable) -> Callable:
    def report(run_dir, *, dataset=None, split=None, objects=None, out_dir=None,
               progress: bool = True, which: str = "best", overwrite: bool = False,
               **task_options) -> Report:
        res = evaluate(run_dir, dataset=dataset, split=split, objects=objects, out_dir=out_dir,
                       progress=progress, which=which, overwrite=overwrite, **task_options)
        title = f"{dataset or 'run dataset'} / {split or 'test split'}"
        return Report(describe(res, title), summarize(res), res)

    report.__doc__ = f"{evaluate.__name__} as a Report (what the CLI prints).\n\n{evaluate.__doc__}"
    report.__wrapped__ = evaluate  # inspect.signature shows the task's own options (the CLI checks them)
    return report


def _demo(run_demo: Callable, presets: Mapping[str, Callable[[], DemoConfig]]) -> Callable:
    def demo(out_dir, preset: str = "cpu", *, progress: bool = True, overrides=None,
             resume: bool = True) -> Report:
        if preset not in presets:
            raise ValueError(f"preset: unknown {preset!r}; choose one of {sorted(presets)}")
        return run_demo(out_dir, presets[preset](), progress=progress, overrides=overrides,
                        resume=resume)

    demo.__doc__ = run_demo.__doc__
    return demo


def _instance_presets():
    return {"cpu": instance_cpu, "gpu": instance_gpu}


TASKS: dict[str, TaskSpec] = {
    "instance": TaskSpec(
        "instance", InstanceRunConfig, _instance_presets(), train_instance,
        _reporting(evaluate_instance, describe_instance_eval, evaluation_summary),
        _demo(demo_instance, _instance_presets()), predict_instance, predict_many_instance),
    "category": TaskSpec(
        "category", CategoryRunConfig, {"cpu": category_cpu, "gpu": category_gpu}, train_category,
        _reporting(evaluate_category, describe_category_eval, lambda r: r["summary"]),
        _demo(demo_category, {"cpu": category_cpu, "gpu": category_gpu}),
        predict_many=predict_many_category),
    "tracking": TaskSpec(
        "tracking", TrackingRunConfig, {"cpu": tracking_cpu}, train_tracking,
        _reporting(evaluate_tracking, describe_tracking_eval, lambda r: r["summary"]),
        _demo(demo_tracking, {"cpu": tracking_cpu}), track=track_frames_folder),
}


def get_task(name: str) -> TaskSpec:
    """The TaskSpec of ``name``; ValueError naming the known tasks."""
    if name not in TASKS:
        raise ValueError(f"task: unknown {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[name]


def task_of_run(run_dir) -> str:
    """The task of a run folder (``meta["task"]`` of its config.json), or of a file exported
    from one (``ssconv-jax export``)."""
    if is_exported(run_dir):
        task = load_exported(run_dir)[0].get("task")
    else:
        path = Path(run_dir) / CONFIG_FILE
        if not path.exists():
            raise FileNotFoundError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
        task = (json.loads(path.read_text()).get("meta") or {}).get("task")
    if task not in TASKS:
        raise ValueError(f"{run_dir}: config.json names no known task ({task!r}); known: "
                         f"{', '.join(TASKS)}")
    return task
