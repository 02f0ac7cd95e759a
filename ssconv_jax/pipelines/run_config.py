"""Shared plumbing of the run configs (instance, category, tracking): dict / YAML / JSON round
trips with nested ``model`` and ``train`` sections, and ``--set section.key=value`` overrides."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import ClassVar

import yaml

from ssconv_jax.training.trainer import (
    BEST_DIR,
    CHECKPOINT_DIR,
    TrainConfig,
    latest_step,
    load_run_config,
    restore_checkpoint,
)

__all__ = ["RunConfigMixin", "apply_overrides"]


class RunConfigMixin:
    """For a dataclass with a ``model`` field (of ``model_class``) and a ``train`` field
    (:class:`~ssconv_jax.training.trainer.TrainConfig`); ``int_tuple_fields`` hold tuples of ints or None."""

    model_class: ClassVar[type]
    int_tuple_fields: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["model"] = self.model.to_dict()
        d["train"] = self.train.to_dict()
        for name in self.int_tuple_fields:
            d[name] = None if d[name] is None else list(d[name])
        return d

    @classmethod
    def from_dict(cls, d: dict):

        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown keys {unknown}; known: {sorted(names)}")
        d = dict(d)
        if isinstance(d.get("model"), dict):
            d["model"] = cls.model_class.from_dict(d["model"])
        if isinstance(d.get("train"), dict):
            d["train"] = TrainConfig.from_dict(d["train"])
        for name in cls.int_tuple_fields:
            if d.get(name) is not None:
                d[name] = tuple(int(o) for o in d[name])
        return cls(**d)

    @classmethod
    def load(cls, path):
        """From a YAML or JSON file."""

        with open(path) as f:
            data = yaml.safe_load(f) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of config keys")
        return cls.from_dict(data)


def apply_overrides(config, overrides):
    """``["train.steps=100", "model.head=mlp", ...]`` applied to a run config (values parsed as
    YAML); returns a new config of the same type."""

    d = config.to_dict()
    for item in overrides or ():
        if "=" not in item:
            raise ValueError(f"--set: expected key=value, got {item!r}")
        key, value = item.split("=", 1)
        node, parts = d, key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"--set: unknown section {p!r} in {key!r}")
            node = node[p]
        if parts[-1] not in node:
            raise ValueError(f"--set: unknown key {key!r}")
        node[parts[-1]] = yaml.safe_load(value)
    return type(config).from_dict(d)


def restore_run(run_dir, task: str, which: str = "best"):
    """(meta of config.json, variables {"params", "batch_stats"}) of a run folder of ``task``;
    ``which`` = "best" (falls back to the latest checkpoint when the run has no best/) or
    "latest". Clear errors for a missing folder, another task's run or no checkpoint."""


    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise FileNotFoundError(f"checkpoint: {run_dir} is not a run folder (no config.json)")
    _, meta = load_run_config(run_dir)
    if meta.get("task") != task:
        raise ValueError(f"checkpoint: {run_dir} holds a {meta.get('task')!r} run, not {task!r}")
    where = run_dir / BEST_DIR
    if which == "latest" or not where.exists() or latest_step(where) is None:
        where = run_dir / CHECKPOINT_DIR
    if latest_step(where) is None:
        raise FileNotFoundError(f"checkpoint: no checkpoint under {run_dir}")
    ckpt = restore_checkpoint(where)
    return meta, {"params": ckpt["params"], "batch_stats": ckpt["batch_stats"]}
