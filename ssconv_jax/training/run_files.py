"""The plain files of a run folder: ``config.json``, ``log.jsonl`` and ``training.png``.

All JSON goes through the package's one JSON policy (:mod:`ssconv_jax.common.jsonio`: strict JSON,
non-finite floats written as null, atomic rewrites)::

    config.json   {"train": TrainConfig.to_dict(), "meta": user meta, "versions": {package:
                  version} of ssconv_jax, jax, jaxlib, flax, e3nn_jax, orbax}   (load_run_config)
    log.jsonl     one JSON object a line: {"step", "loss", "lr", "grad_norm", "samples_per_s",
                  "time", ...task metrics} and {"step", "eval": {...}}
    training.png  plot_log(log.jsonl)

Run configs written under older key names still load: :data:`RENAMED_KEYS` (the one table of
renamed run-config keys) moves them to the current names, with one warning per file
(:func:`parse_run_config`).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ssconv_jax.common.config import ConfigError, rename_keys
from ssconv_jax.common.jsonio import dumps, write_json
from ssconv_jax.common.versions import package_versions
from ssconv_jax.training.config import TrainConfig

__all__ = ["CONFIG_FILE", "LOG_FILE", "PLOT_FILE", "RENAMED_KEYS", "load_run_config", "log_line",
           "parse_run_config", "plot_log", "read_log", "save_run_config", "truncate_log"]

CONFIG_FILE = "config.json"
LOG_FILE = "log.jsonl"
PLOT_FILE = "training.png"


#: Run-config keys renamed since runs were first saved: (old dotted key, new dotted key[, a value
#: conversion of common.config.KEY_CONVERSIONS]), applied in order to the run configs of
#: ``meta["run"]`` / ``meta["given"]`` (all tasks: the pose network is ``model`` in each).
#: Commit f2d6062 ("models: composed configs") split the flat pose-network config into encoder /
#: head / steering parts; ``two_stage`` comes first (a one-stage network's old steering keys are
#: then dropped), ``head`` (a string then) before ``head_hidden``.
RENAMED_KEYS = (
    ("model.two_stage", "model.steering", "flag_to_section"),
    ("model.head", "model.head.kind"),
    ("model.head_hidden", "model.head.hidden"),
    *((f"model.{k}", f"model.encoder.{k}") for k in (
        "backbone", "variant", "voxel_size", "grid", "n_points", "input_capacity",
        "level_capacities", "interpolation", "dropout", "bn_momentum", "dataflow")),
    ("model.steer_levels", "model.steering.levels"),
    ("model.steer_capacities", "model.steering.capacities"),
    ("model.dilate_capacities", "model.steering.dilate_capacities"),
    ("model.n_iter", "model.steering.n_iter"),
    ("model.steer_voxel_size", "model.steering.voxel_size"),  # category networks
)


def save_run_config(out_dir: str | os.PathLike, config: TrainConfig, meta: Mapping[str, Any] | None) -> Path:
    """Write ``out_dir/config.json`` = {"train": config, "meta": meta, "versions": the installed
    versions that made it} atomically; returns its path."""
    return write_json(Path(out_dir) / CONFIG_FILE, {"train": config.to_dict(), "meta": dict(meta or {}),
                                                    "versions": package_versions()})


def load_run_config(out_dir: str | os.PathLike) -> tuple[TrainConfig, dict[str, Any]]:
    """(TrainConfig, meta dict) from a run folder's ``config.json``; a file that is not valid
    JSON or whose ``train`` section does not validate is a ConfigError naming the file. Old key
    names are moved to the current ones (:func:`parse_run_config`)."""
    path = Path(out_dir) / CONFIG_FILE
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from None
    return parse_run_config(data, path)


def parse_run_config(data, where) -> tuple[TrainConfig, dict[str, Any]]:
    """(TrainConfig, meta dict) of the parsed content of a ``config.json`` (``where`` names it in
    errors and warnings). Keys of :data:`RENAMED_KEYS` under an older name in ``meta["run"]`` /
    ``meta["given"]`` are moved to the current name, with one warning listing them."""
    if not isinstance(data, dict) or not isinstance(data.get("train"), dict):
        raise ConfigError(f"{where}: not a run config (no 'train' section)")
    meta = data.get("meta") or {}
    if not isinstance(meta, dict):
        raise ConfigError(f"{where}: 'meta' must be a mapping")
    meta, moved = dict(meta), []
    for part in ("run", "given"):
        if isinstance(meta.get(part), dict):
            meta[part], done = rename_keys(meta[part], RENAMED_KEYS, f"{where}: meta.{part}")
            moved += [m for m in done if m not in moved]
    if moved:
        warnings.warn(f"{where}: written with older key names, read as the current ones ("
                      + ", ".join(moved) + ")", stacklevel=3)
    try:
        return TrainConfig.from_dict(data["train"]), meta
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def log_line(row: Mapping[str, Any]) -> str:
    """One ``log.jsonl`` line (with its newline) for ``row``."""
    return dumps(row, indent=None) + "\n"


def read_log(log_path: str | os.PathLike) -> list[dict[str, Any]]:
    """Parsed lines of a ``log.jsonl`` (unparsable lines, e.g. a torn last line, are skipped)."""
    rows = []
    with open(log_path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def truncate_log(log_path: str | os.PathLike, last_step: int) -> float:
    """Drop the lines of ``log_path`` after step ``last_step`` (they belong to a future lost when
    a run died after its last checkpoint) and return the ``time`` of the last line kept (0 if none)."""
    log_path = Path(log_path)
    if not log_path.exists():
        return 0.0
    rows = [r for r in read_log(log_path) if isinstance(r.get("step"), int) and r["step"] <= last_step]
    tmp = log_path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(log_line(r) for r in rows))
    os.replace(tmp, log_path)
    times = [r["time"] for r in rows if isinstance(r.get("time"), (int, float))]
    return float(times[-1]) if times else 0.0


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def plot_log(log_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Plot loss (log scale) vs step and, when present, the eval metrics vs step below it.

    Uses matplotlib's Agg canvas directly, so it never changes the global pyplot backend. Values
    written as null (undefined) are left out.
    """
    rows = read_log(log_path)
    train_rows = [r for r in rows if _is_number(r.get("loss"))]
    eval_rows = [r for r in rows if isinstance(r.get("eval"), dict)]
    names = sorted({k for r in eval_rows for k, v in r["eval"].items() if _is_number(v)})
    fig = Figure(figsize=(7, 6 if names else 3.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_loss = fig.add_subplot(2 if names else 1, 1, 1)
    steps = [r["step"] for r in train_rows]
    losses = [r["loss"] for r in train_rows]
    ax_loss.plot(steps, losses, lw=1.2)
    if losses and min(losses) > 0:  # log scale needs positive losses
        ax_loss.set_yscale("log")
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("train loss")
    ax_loss.grid(alpha=0.3)
    if names:
        ax_eval = fig.add_subplot(2, 1, 2, sharex=ax_loss)
        for name in names:
            pts = [(r["step"], r["eval"][name]) for r in eval_rows if _is_number(r["eval"].get(name))]
            ax_eval.plot(*zip(*pts, strict=True), marker="o", ms=3, label=name)
        ax_eval.set_xlabel("step")
        ax_eval.set_ylabel("eval")
        ax_eval.grid(alpha=0.3)
        ax_eval.legend()
    fig.savefig(png_path, dpi=100)
    return Path(png_path)
