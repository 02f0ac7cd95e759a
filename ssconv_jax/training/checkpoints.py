"""Orbax checkpoints of a whole :class:`~ssconv_jax.training.state.TrainState`.

A run folder holds ``checkpoints/<step>`` (periodic and final saves) and ``best/<step>`` (the best
state by the task's metric, one kept). Every function here accepts a run folder, a checkpoint
folder or one step's folder.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from ssconv_jax.training.state import TrainState

__all__ = ["BEST_DIR", "CHECKPOINT_DIR", "CheckpointRestoreError", "abstract_tree", "latest_step",
           "restore_checkpoint", "restore_newest", "save_checkpoint", "skipped_message"]

#: Sub-folder of a run folder with the periodic and final checkpoints.
CHECKPOINT_DIR = "checkpoints"
#: Sub-folder of a run folder with the best checkpoint.
BEST_DIR = "best"


class CheckpointRestoreError(ValueError):
    """No checkpoint of a folder restores; the message names the folder and, per step, why."""


#: What restoring a damaged step raises (tensorstore: ValueError with a DATA_LOSS / OUT_OF_RANGE
#: status; a missing item: KeyError; a truncated metadata file: JSONDecodeError, a ValueError).
_RESTORE_ERRORS = (ValueError, KeyError, OSError, EOFError)


def _reason(exc: BaseException) -> str:
    """One short line of why a step did not restore (tensorstore appends its whole spec)."""
    text = str(exc).split(" [tensorstore_spec", 1)[0].strip()
    text = " ".join(text.split())
    if len(text) > 240:  # tensorstore nests its context first and the cause last: keep both ends
        text = f"{text[:100]} ... {text[-135:]}"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def restore_newest(manager: ocp.CheckpointManager, skeleton: Callable[[int], Any]) -> tuple[int, Any, list]:
    """Restore the newest step of ``manager`` that restores: a damaged newer step (a crash
    while it was written, a disk fault) is skipped instead of blocking the run.

    Args:
      manager: an orbax CheckpointManager.
      skeleton: ``skeleton(step)`` -> the abstract tree to restore that step into.

    Returns:
      (step, restored tree, skipped) with ``skipped`` = [(step, one-line reason), ...], newest
      first; the caller reports them.

    Raises:
      FileNotFoundError when the manager has no step; CheckpointRestoreError naming each
      step's reason when none restores.
    """
    steps = sorted(manager.all_steps(), reverse=True)
    if not steps:
        raise FileNotFoundError(f"no checkpoint under {manager.directory}")
    _drop_closed_loop_callbacks()  # before the first attempt: a failing one reports at once
    skipped = []
    for step in steps:
        try:
            return step, manager.restore(step, args=ocp.args.StandardRestore(skeleton(step))), skipped
        except _RESTORE_ERRORS as exc:
            skipped.append((step, _reason(exc)))
    raise CheckpointRestoreError(f"{manager.directory}: no checkpoint restores (" + "; ".join(
        f"step {s}: {r}" for s, r in skipped) + ")")


def _is_closed_loop_callback(unraisable) -> bool:
    """An "Event loop is closed" RuntimeError raised in asyncio's call_soon_threadsafe."""
    if not (isinstance(unraisable.exc_value, RuntimeError)
            and str(unraisable.exc_value) == "Event loop is closed"):
        return False
    tb = unraisable.exc_traceback
    while tb is not None:
        if tb.tb_frame.f_code.co_name == "call_soon_threadsafe":
            return True
        tb = tb.tb_next
    return False


def _drop_closed_loop_callbacks() -> None:
    """When a restore fails, tensorstore still completes the reads that orbax no longer waits
    for, and each completion posts to orbax's already closed event loop: Python reports every
    one as an unraisable RuntimeError with its traceback (some 40 for one train state, printed
    whenever they land, even after the restore returned). They say nothing that the failure
    did not; this drops them, and only them, from then on (installed once per process, by the
    first restore of :func:`restore_newest`)."""
    global _DROPPING
    if _DROPPING:
        return
    previous = sys.unraisablehook

    def hook(unraisable):
        if not _is_closed_loop_callback(unraisable):
            previous(unraisable)

    sys.unraisablehook = hook
    _DROPPING = True


_DROPPING = False


def skipped_message(directory, skipped: list, used: int) -> str:
    """The one line that reports the steps :func:`restore_newest` skipped."""
    what = ", ".join(f"step {s} ({r})" for s, r in skipped)
    return f"{directory}: checkpoint {what} does not restore; skipped, using step {used}"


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
      step: the step to restore; default the one named by ``path``, else the newest step
        that restores (a damaged newer one is skipped with a warning naming it and why).

    Raises FileNotFoundError when there is no checkpoint under ``path``, CheckpointRestoreError
    when none restores.
    """
    directory, step = _resolve(path, step)
    manager = _reader(directory)

    def skeleton(s: int):
        if target is not None:
            return abstract_tree(target)
        # orbax warns that it cannot restore the item without a handler registry while it
        # reads the metadata; the metadata is all we need here, so that warning is noise
        absl_logger = logging.getLogger("absl")
        level = absl_logger.level
        absl_logger.setLevel(logging.ERROR)
        try:
            return abstract_tree(manager.item_metadata(s))
        finally:
            absl_logger.setLevel(level)

    try:
        if step is None:
            used, tree, skipped = restore_newest(manager, skeleton)
            if skipped:
                warnings.warn(skipped_message(directory, skipped, used), stacklevel=2)
            return tree
        return manager.restore(step, args=ocp.args.StandardRestore(skeleton(step)))
    finally:
        manager.close()
