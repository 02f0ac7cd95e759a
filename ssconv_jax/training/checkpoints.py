"""Orbax checkpoints of a whole :class:`~ssconv_jax.training.state.TrainState`.

A run folder holds ``checkpoints/<step>`` (periodic and final saves) and ``best/<step>`` (the best
state by the task's metric, one kept). Every function here accepts a run folder, a checkpoint
folder or one step's folder.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from ssconv_jax.training.state import TrainState

__all__ = ["BEST_DIR", "CHECKPOINT_DIR", "abstract_tree", "latest_step", "restore_checkpoint",
           "save_checkpoint"]

#: Sub-folder of a run folder with the periodic and final checkpoints.
CHECKPOINT_DIR = "checkpoints"
#: Sub-folder of a run folder with the best checkpoint.
BEST_DIR = "best"


def _reader(directory: Path) -> ocp.CheckpointManager:
    """A manager for looking up and restoring: creates nothing (orbax's read_only mode only adds
    log warnings)."""
    return ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=False))


def _is_step_dir(path: Path) -> bool:
    return path.name.isdigit() and (path / "_CHECKPOINT_METADATA").exists()


def _resolve(path: str | os.PathLike, step: int | None) -> tuple[Path, int | None]:
    """Map a run folder, a checkpoint folder or one step's folder to (manager folder, step)."""
    path = Path(path).absolute()
    if (path / CHECKPOINT_DIR).is_dir():
        return path / CHECKPOINT_DIR, step
    if _is_step_dir(path):
        return path.parent, int(path.name) if step is None else step
    return path, step


def latest_step(directory: str | os.PathLike) -> int | None:
    """Latest saved step under a run folder (its ``checkpoints/``) or a checkpoint folder; None if none."""
    directory, _ = _resolve(directory, None)
    if not directory.is_dir():
        return None
    manager = _reader(directory)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def abstract_tree(tree: Any, sharding: jax.sharding.Sharding | None = None) -> Any:
    """Shape/dtype/sharding skeleton of ``tree`` (leaves with ``shape`` and ``dtype``, concrete or
    abstract) to restore into: every leaf a ``jax.ShapeDtypeStruct`` laid out as ``sharding``
    (default: the first device)."""
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(tuple(x.shape), x.dtype, sharding=sharding), tree)


def save_checkpoint(directory: str | os.PathLike, state: TrainState, *,
                    metrics: Mapping[str, float] | None = None, max_to_keep: int | None = None) -> Path:
    """Save ``state`` as step ``int(state.step)`` under ``directory`` (blocks until written).

    Returns the step's folder. For repeated saves within a run,
    :class:`~ssconv_jax.training.loop.Trainer` keeps one CheckpointManager open instead.
    """
    directory = Path(directory).absolute()
    step = int(state.step)
    manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep))
    try:
        manager.save(step, args=ocp.args.StandardSave(state), metrics=dict(metrics) if metrics else None)
        manager.wait_until_finished()
    finally:
        manager.close()
    return directory / str(step)


def restore_checkpoint(path: str | os.PathLike, target: TrainState | None = None, *,
                       step: int | None = None) -> Any:
    """Restore a checkpoint saved by :func:`save_checkpoint` or :func:`~ssconv_jax.training.loop.train`.

    Args:
      path: a run folder (uses ``checkpoints/``), a checkpoint folder (``.../checkpoints`` or
        ``.../best``) or one step's folder (``.../checkpoints/120``).
      target: a TrainState (concrete or abstract, e.g. from ``jax.eval_shape``) giving the
        structure; None restores a nested dict ``{'step', 'params', 'batch_stats', 'opt_state',
        'rng_base'}`` of arrays on the default device, enough for inference
        (``{'params': d['params'], 'batch_stats': d['batch_stats']}``); optax states come back
        as lists/dicts in that case.
      step: the step to restore; default the one named by ``path`` or the latest.

    Raises FileNotFoundError when there is no checkpoint under ``path``.
    """
    directory, step = _resolve(path, step)
    manager = _reader(directory)
    try:
        step = manager.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {directory}")
        if target is None:
            # orbax warns that it cannot restore the item without a handler registry while it
            # reads the metadata; the metadata is all we need here, so that warning is noise
            absl_logger = logging.getLogger("absl")
            level = absl_logger.level
            absl_logger.setLevel(logging.ERROR)
            try:
                skeleton = abstract_tree(manager.item_metadata(step))
            finally:
                absl_logger.setLevel(level)
        else:
            skeleton = abstract_tree(target)
        return manager.restore(step, args=ocp.args.StandardRestore(skeleton))
    finally:
        manager.close()
