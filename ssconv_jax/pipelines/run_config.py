"""Shared plumbing of the run configs (instance, category, tracking).

* :func:`check_run_fields` - the range checks of the run-level fields every task shares (each
  run config's ``__post_init__`` calls it; messages name the field);
* :func:`apply_overrides` - ``--set section.key=value`` overrides;
* :func:`config_differences` - what a resumed run's given config changes against the saved one;
* :func:`restore_run` - (meta, variables) of a run folder of a task, or of its exported file;
* :func:`export_run` - a run folder's parameters-only file (``ssconv-jax export``).

The run configs themselves are dataclasses with :class:`~ssconv_jax.common.config.ConfigMixin`
(one generic, typed and validated ``from_dict`` / ``to_dict`` / ``load``).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import yaml

from ssconv_jax.common.config import ConfigError
from ssconv_jax.training.checkpoints import (
    BEST_DIR,
    CHECKPOINT_DIR,
    CheckpointRestoreError,
    latest_step,
    restore_checkpoint,
)
from ssconv_jax.training.export import is_exported, load_exported, save_exported
from ssconv_jax.training.run_files import CONFIG_FILE, load_run_config

__all__ = ["RUN_LOCAL_KEYS", "apply_overrides", "check_run_fields", "config_differences",
           "export_run", "restore_run"]

#: keys of a run config's dict that describe where and how a call runs, not what it trains:
#: they never make a resumed run "different"
RUN_LOCAL_KEYS = ("train.out_dir", "train.progress")

# field -> (lower bound, inclusive, upper bound or None (exclusive)); fields a config lacks are skipped
_RANGES = {
    "augment_rot_deg": (0.0, True, None),
    "augment_trans_m": (0.0, True, None),
    "perturb_rot_deg": (0.0, True, None),
    "perturb_trans_m": (0.0, True, None),
    "perturb_size_log": (0.0, True, None),
    "init_noise_m": (0.0, True, None),
    "vote_weight": (0.0, True, None),
    "nocs_weight": (0.0, True, None),
    "capacity_margin": (1.0, True, None),
    "val_fraction": (0.0, True, 1.0),
    "enlarge": (1.0, True, None),
}
_AT_LEAST_ONE = ("eval_samples", "n_model_points", "max_points", "track_batch")


def check_run_fields(config) -> None:
    """Range checks of the run-level fields of ``config`` (those it has; see ``_RANGES``):
    finite numbers within their ranges, counts >= 1, ``objects`` a non-empty tuple or None.
    Raises ConfigError ``Cls.field: ...``."""
    cls = type(config).__name__
    for name, (lo, _, hi) in _RANGES.items():
        if not hasattr(config, name):
            continue
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{cls}.{name}: must be a finite number, got {v!r}")
        if v < lo or (hi is not None and v >= hi):
            rng = f">= {lo:g}" if hi is None else f"in [{lo:g}, {hi:g})"
            raise ConfigError(f"{cls}.{name}: must be {rng}, got {v!r}")
    for name in _AT_LEAST_ONE:
        if hasattr(config, name):
            v = getattr(config, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{cls}.{name}: must be an int >= 1, got {v!r}")
    objects = getattr(config, "objects", None)
    if objects is not None:
        if len(objects) == 0:
            raise ConfigError(f"{cls}.objects: give at least one object id, or null for all")
        if len(set(objects)) != len(objects):
            raise ConfigError(f"{cls}.objects: repeated ids in {tuple(objects)}")


def apply_overrides(config, overrides):
    """``["train.steps=100", "model.head.kind=mlp", ...]`` applied to a run config (values parsed as
    YAML); returns a new config of the same type. Errors name the key."""
    d = config.to_dict()
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"--set: expected key=value, got {item!r}")
        key, value = item.split("=", 1)
        node, parts = d, key.strip().split(".")
        unset = False  # inside an optional part that was null: from_dict checks its keys
        for i, p in enumerate(parts[:-1]):
            if p in node and node[p] is None:  # e.g. model.steering.head: null (= stage 1's)
                node[p], unset = {}, True
            if not isinstance(node.get(p), dict):
                where = ".".join(parts[:i + 1])
                raise ConfigError(f"--set {key}: unknown section {where!r}")
            node = node[p]
        if parts[-1] not in node and not unset:
            raise ConfigError(f"--set {key}: unknown key; known here: {', '.join(sorted(node))}")
        try:
            node[parts[-1]] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise ConfigError(f"--set {key}: value {value!r} is not valid YAML") from None
    return type(config).from_dict(d)


def _differing(a, b, prefix: str = ""):
    """(dotted key, a's value, b's value) where two nested dicts differ; descends only where
    both sides are dicts, so a value that changed kind (a backbone name -> a spec) is one entry."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            yield from _differing(a.get(k), b.get(k), f"{prefix}{k}.")
    elif a != b:
        yield prefix[:-1], a, b


def config_differences(saved: dict, given: dict, allow_more_steps: bool = True) -> list[str]:
    """``["train.lr: saved 0.01, given 0.001", ...]``: the keys where two run-config dicts
    differ (``RUN_LOCAL_KEYS`` ignored). With ``allow_more_steps`` a larger ``train.steps`` is
    not a difference (it extends the run)."""
    out = []
    for key, x, y in _differing(saved, given):
        if key in RUN_LOCAL_KEYS:
            continue
        if (allow_more_steps and key == "train.steps" and isinstance(x, int) and isinstance(y, int)
                and y > x):
            continue
        out.append(f"{key}: saved {x!r}, given {y!r}")
    return out


def restore_run(run_dir, task: str, which: str = "best"):
    """(meta of config.json, variables {"params", "batch_stats"}) of a run folder of ``task``,
    or of a file exported from one (:func:`export_run`; it holds one set of variables, so
    ``which`` does not apply to it); ``which`` = "best" (falls back to the latest checkpoint
    when the run has no best/, or its best does not restore) or "latest" (the newest step that
    restores). Clear errors for a missing folder, another task's run or no checkpoint; a skipped
    step is a one-line warning."""
    if which not in ("best", "latest"):
        raise ValueError(f"which: expected 'best' or 'latest', got {which!r}")
    run_dir = Path(run_dir)
    if is_exported(run_dir):
        meta, variables, _ = load_exported(run_dir)
        _check_task(run_dir, meta, task)
        return meta, variables
    if not (run_dir / CONFIG_FILE).exists():
        raise FileNotFoundError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    _, meta = load_run_config(run_dir)
    _check_task(run_dir, meta, task)
    _, variables = _restore_variables(run_dir, which)
    return meta, variables


def _check_task(where, meta: dict, task: str) -> None:
    if meta.get("task") != task:
        raise ValueError(f"checkpoint: {where} holds a {meta.get('task')!r} run, not {task!r}")


def _restore_variables(run_dir: Path, which: str):
    """(step, {"params", "batch_stats"}) of the checkpoint ``which`` of a run folder."""
    where = run_dir / BEST_DIR
    if which == "latest" or not where.exists() or latest_step(where) is None:
        where = run_dir / CHECKPOINT_DIR
    if latest_step(where) is None:
        raise FileNotFoundError(f"checkpoint: no checkpoint under {run_dir}")
    try:  # the newest step that restores (a damaged newer one is skipped with a warning)
        ckpt = restore_checkpoint(where)
    except CheckpointRestoreError as exc:
        if where.name != BEST_DIR or latest_step(run_dir / CHECKPOINT_DIR) is None:
            raise
        warnings.warn(f"{exc}; using the latest checkpoint instead", stacklevel=3)
        ckpt = restore_checkpoint(run_dir / CHECKPOINT_DIR)
    return int(ckpt["step"]), {"params": ckpt["params"], "batch_stats": ckpt["batch_stats"]}


def export_run(run_dir, out, which: str = "best") -> dict:
    """Write the parameters-only file ``out`` of a run folder (params + batch_stats of its
    ``which`` checkpoint, as :func:`restore_run` picks it, and its config.json; format:
    :mod:`ssconv_jax.training.export`), which :func:`restore_run` (so ``predict`` and
    ``evaluate``) accepts in place of the folder. Returns {"path", "bytes", "step", "task"}."""
    run_dir = Path(run_dir)
    if which not in ("best", "latest"):
        raise ValueError(f"which: expected 'best' or 'latest', got {which!r}")
    if is_exported(run_dir):
        raise ValueError(f"run_dir: {run_dir} is already an exported file")
    path = run_dir / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"out: {out} is a folder; give the file to write")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from None
    _, meta = load_run_config(run_dir)  # validates it (and warns about old key names)
    step, variables = _restore_variables(run_dir, which)
    save_exported(out, variables, config, {"run": str(run_dir), "checkpoint": which, "step": step})
    return {"path": out, "bytes": out.stat().st_size, "step": step, "task": meta.get("task")}
