"""A model-agnostic training loop: optax Adam, one jitted step, orbax checkpoints, JSONL logs.

The loop knows nothing about any particular network. A :class:`TrainTask` supplies

* ``init(rng, batch) -> variables`` (a dict with ``'params'`` and optionally ``'batch_stats'``),
* ``loss(params, batch_stats, batch, rng, train) -> (loss, (new_batch_stats, metrics))`` where
  ``loss`` is a float scalar and ``metrics`` a dict of float scalars,
* optionally ``evaluate(state) -> {name: float}`` (host-side, every ``eval_every`` steps) and a
  ``best_metric`` / ``best_mode`` pair that selects the ``best`` checkpoint.

Batches come from ``batch_fn(step) -> {name: np.ndarray}``, which must be a pure function of the
0-based step, and the step's rng is ``fold_in(state.rng_base, step)``: a run resumed from a
checkpoint therefore sees the same data and randomness and ends with the same parameters as an
uninterrupted one.

Devices: the step runs data-parallel over ``TrainConfig.devices`` devices (default all; see
:mod:`ssconv_jax.training.parallel`): the state is replicated, each batch split along its leading axis, and
the loss and batch-norm statistics are means over the global batch, so 1 and N devices give the
same run up to float summation order. One device is the same code path with a 1-device mesh.

Step numbering: ``state.step`` counts applied updates. The update from ``state.step == s`` uses
``batch_fn(s)`` and produces ``state.step == s + 1``; log lines, checkpoints and evaluations are
labelled by the updated count (1 ... ``steps``).

Files under ``out_dir``::

    config.json        {"train": TrainConfig.to_dict(), "meta": user meta}  (load_run_config)
    checkpoints/<step> periodic + final orbax checkpoints of the whole TrainState
    best/<step>        the best state by task.best_metric (one kept)
    log.jsonl          {"step", "loss", "lr", "grad_norm", "samples_per_s", "time", ...metrics}
                       and {"step", "eval": {...}} lines
    training.png       plot_log(log.jsonl)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tqdm.auto import tqdm

from ssconv_jax.training.parallel import make_mesh, mesh_size, replicate, replicated_sharding, shard_batch

Batch = Mapping[str, np.ndarray]
BatchFn = Callable[[int], Batch]

CONFIG_FILE = "config.json"
LOG_FILE = "log.jsonl"
PLOT_FILE = "training.png"
CHECKPOINT_DIR = "checkpoints"
BEST_DIR = "best"

# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

_INT_FIELDS = ("steps", "batch_size", "decay_steps", "seed", "log_every", "checkpoint_every",
               "eval_every", "keep_checkpoints")
_FLOAT_FIELDS = ("lr", "b1", "b2", "decay_rate")


@dataclasses.dataclass
class TrainConfig:
    """Optimiser and loop settings (JSON/YAML friendly: see :meth:`to_dict` / :meth:`from_dict`).

    Attributes:
      steps: total number of updates of the run (a resumed run continues up to this count).
      batch_size: samples per batch; used only for the samples/s throughput.
      lr, b1, b2: Adam learning rate and moment decays.
      decay_steps, decay_rate: staircase schedule ``lr * decay_rate ** (step // decay_steps)``;
        set ``decay_steps`` to the steps of one epoch; 0 keeps the rate constant.
      clip_norm: clip gradients to this global norm first; None disables clipping.
      seed: seeds the parameter init and the per-step rng.
      log_every: a log line every this many steps (and at the last step).
      checkpoint_every: a checkpoint every this many steps (and at the last step); 0 = last only.
      eval_every: ``task.evaluate`` every this many steps (and at the last step); 0 = last only.
      keep_checkpoints: periodic checkpoints kept; 0 keeps all.
      out_dir: run folder; None trains in memory and writes nothing.
      progress: show a tqdm progress bar.
      devices: data-parallel devices (:func:`ssconv_jax.training.parallel.make_mesh`): None for all
        devices, or a number n (the first n); every batch's leading axis must be divisible by
        it. The state is replicated, each batch sharded along its leading axis.
    """

    steps: int = 1000
    batch_size: int = 1
    lr: float = 0.01
    b1: float = 0.5
    b2: float = 0.999
    decay_steps: int = 0
    decay_rate: float = 0.5
    clip_norm: float | None = None
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 1000
    eval_every: int = 0
    keep_checkpoints: int = 3
    out_dir: str | None = "runs/train"
    progress: bool = True
    devices: int | None = None

    def __post_init__(self):
        for name in _INT_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"TrainConfig.{name} must be a non-negative int, got {value!r}")
        if self.steps < 1 or self.batch_size < 1 or self.log_every < 1:
            raise ValueError("TrainConfig.steps, batch_size and log_every must be >= 1")
        if self.clip_norm is not None and not self.clip_norm > 0:
            raise ValueError(f"TrainConfig.clip_norm must be > 0 or None, got {self.clip_norm!r}")
        if not (self.lr > 0 and self.decay_rate > 0):
            raise ValueError("TrainConfig.lr and decay_rate must be > 0")
        if self.devices is not None and (isinstance(self.devices, bool)
                                         or not isinstance(self.devices, (int, np.integer))
                                         or self.devices < 1):
            raise ValueError(f"TrainConfig.devices must be None (all devices) or an int >= 1, "
                             f"got {self.devices!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the fields (JSON serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Build from a mapping (e.g. parsed YAML/JSON); missing keys take their defaults.

        Numbers given as strings (PyYAML reads ``1e-3`` as a string) are converted.
        Raises ValueError naming any unknown key.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig key(s): {', '.join(map(repr, unknown))}; "
                             f"known keys: {', '.join(sorted(names))}")
        kwargs = dict(data)
        for name in (*_INT_FIELDS, "devices"):
            if isinstance(kwargs.get(name), str):
                kwargs[name] = int(kwargs[name])
        for name in (*_FLOAT_FIELDS, "clip_norm"):
            if kwargs.get(name) is not None:
                kwargs[name] = float(kwargs[name])
        if kwargs.get("out_dir") is not None:
            kwargs["out_dir"] = os.fspath(kwargs["out_dir"])
        return cls(**kwargs)


# ---------------------------------------------------------------------------------------------
# Task, state, optimiser
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrainTask:
    """What the loop needs from a model (any object with these attributes works too).

    Attributes:
      init: ``init(rng, batch) -> {'params': ..., 'batch_stats': ...}`` ('batch_stats' optional),
        e.g. ``lambda rng, batch: model.init(rng, batch['x'], train=False)``.
      loss: ``loss(params, batch_stats, batch, rng, train) -> (loss, (new_batch_stats, metrics))``;
        jax-traceable; ``loss`` a float scalar, ``metrics`` a dict of float scalars,
        ``new_batch_stats`` the updated statistics (``{}`` or None when the model has none).
      evaluate: optional host-side ``evaluate(state: TrainState) -> {name: float}``; the state's
        buffers are donated to the next step, so it must not keep references to them.
      best_metric: key of ``evaluate``'s dict that selects the best checkpoint (None: no best).
      best_mode: ``"max"`` or ``"min"``.
    """

    init: Callable[[jax.Array, Batch], Mapping[str, Any]]
    loss: Callable[..., tuple[jax.Array, tuple[Any, Mapping[str, jax.Array]]]]
    evaluate: Callable[[TrainState], Mapping[str, float]] | None = None
    best_metric: str | None = None
    best_mode: str = "max"


@struct.dataclass
class TrainState:
    """Everything a run needs to continue bit-exactly (a pytree; saved whole by orbax).

    Attributes:
      step: int32 scalar, the number of updates applied.
      params: the model parameters (pytree).
      batch_stats: BatchNorm statistics (pytree; ``{}`` when the model has none).
      opt_state: the optax state.
      rng_base: uint32 (2,) PRNG key; step s uses ``jax.random.fold_in(rng_base, s)``.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng_base: jax.Array


def make_schedule(config: TrainConfig) -> optax.Schedule:
    """Staircase ``lr * decay_rate ** (step // decay_steps)``; constant when decay_steps == 0."""
    if config.decay_steps == 0 or config.decay_rate == 1.0:
        return optax.constant_schedule(config.lr)
    return optax.exponential_decay(init_value=config.lr, transition_steps=config.decay_steps,
                                   decay_rate=config.decay_rate, staircase=True)


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam(schedule, b1, b2), preceded by global-norm clipping when ``clip_norm`` is set."""
    adam = optax.adam(make_schedule(config), b1=config.b1, b2=config.b2)
    if config.clip_norm is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), adam)


def init_train_state(task: TrainTask, config: TrainConfig, example_batch: Batch) -> TrainState:
    """Initialise parameters from ``config.seed`` and ``example_batch`` (step 0).

    The same seed and batch shapes give the same state. ``rng_base`` is split off the seed so the
    per-step randomness is independent of the initialisation's.
    """
    init_rng, rng_base = jax.random.split(jax.random.PRNGKey(config.seed))
    # Jitted: one compilation instead of one per eager op, and cached across calls with the same
    # init function (the loss is traced inside the train step anyway, so init is traceable too).
    variables = dict(jax.jit(task.init)(init_rng, example_batch))
    if "params" not in variables:
        raise ValueError(f"task.init must return a dict with 'params', got keys {sorted(variables)}")
    params = variables["params"]
    batch_stats = variables.get("batch_stats", {})
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=batch_stats,
                      opt_state=make_optimizer(config).init(params), rng_base=rng_base)


class NonFiniteLossError(FloatingPointError):
    """The loss or gradient norm was not finite. ``state`` is the last good state (nothing saved)."""

    def __init__(self, message: str, step: int, state: TrainState | None):
        super().__init__(message)
        self.step = step
        self.state = state


# ---------------------------------------------------------------------------------------------
# Checkpoints and run files
# ---------------------------------------------------------------------------------------------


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


def _abstract(tree: Any, sharding: jax.sharding.Sharding | None = None) -> Any:
    """Shape/dtype/sharding skeleton to restore into (default: on the default device)."""
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(tuple(x.shape), x.dtype, sharding=sharding), tree)


def save_checkpoint(directory: str | os.PathLike, state: TrainState, *,
                    metrics: Mapping[str, float] | None = None, max_to_keep: int | None = None) -> Path:
    """Save ``state`` as step ``int(state.step)`` under ``directory`` (blocks until written).

    Returns the step's folder. For repeated saves within a run, :class:`Trainer` keeps one
    CheckpointManager open instead.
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
    """Restore a checkpoint saved by :func:`save_checkpoint` or :func:`train`.

    Args:
      path: a run folder (uses ``checkpoints/``), a checkpoint folder (``.../checkpoints`` or
        ``.../best``) or one step's folder (``.../checkpoints/120``).
      target: a TrainState (concrete or abstract, e.g. from ``jax.eval_shape``) giving the
        structure; None restores a nested dict ``{'step', 'params', 'batch_stats', 'opt_state',
        'rng_base'}`` of arrays on the default device, enough for inference
        (``{'params': d['params'], 'batch_stats': d['batch_stats']}``); optax states come back
        as lists/dicts in that case.
      step: the step to restore; default the one named by ``path`` or the latest.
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
                skeleton = _abstract(manager.item_metadata(step))
            finally:
                absl_logger.setLevel(level)
        else:
            skeleton = _abstract(target)
        return manager.restore(step, args=ocp.args.StandardRestore(skeleton))
    finally:
        manager.close()


def _json_default(value):
    if isinstance(value, (np.generic, jax.Array)):
        return np.asarray(value).item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def save_run_config(out_dir: str | os.PathLike, config: TrainConfig, meta: Mapping[str, Any] | None) -> Path:
    """Write ``out_dir/config.json`` = {"train": config, "meta": meta} atomically."""
    path = Path(out_dir) / CONFIG_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"train": config.to_dict(), "meta": dict(meta or {})}, indent=2,
                              default=_json_default) + "\n")
    os.replace(tmp, path)
    return path


def load_run_config(out_dir: str | os.PathLike) -> tuple[TrainConfig, dict[str, Any]]:
    """(TrainConfig, meta dict) from a run folder's ``config.json``."""
    data = json.loads((Path(out_dir) / CONFIG_FILE).read_text())
    return TrainConfig.from_dict(data["train"]), dict(data.get("meta") or {})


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


def _truncate_log(log_path: Path, last_step: int) -> float:
    """Drop log lines after ``last_step`` (they belong to a lost future); return their last time."""
    if not log_path.exists():
        return 0.0
    rows = [r for r in read_log(log_path) if isinstance(r.get("step"), int) and r["step"] <= last_step]
    tmp = log_path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r, default=_json_default) + "\n" for r in rows))
    os.replace(tmp, log_path)
    times = [r["time"] for r in rows if "time" in r]
    return float(times[-1]) if times else 0.0


def plot_log(log_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Plot loss (log scale) vs step and, when present, the eval metrics vs step below it.

    Uses matplotlib's Agg canvas directly, so it never changes the global pyplot backend.
    """

    rows = read_log(log_path)
    train_rows = [r for r in rows if "loss" in r]
    eval_rows = [r for r in rows if isinstance(r.get("eval"), dict)]
    names = sorted({k for r in eval_rows for k, v in r["eval"].items() if isinstance(v, (int, float))})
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
            pts = [(r["step"], r["eval"][name]) for r in eval_rows if name in r["eval"]]
            ax_eval.plot(*zip(*pts, strict=True), marker="o", ms=3, label=name)
        ax_eval.set_xlabel("step")
        ax_eval.set_ylabel("eval")
        ax_eval.grid(alpha=0.3)
        ax_eval.legend()
    fig.savefig(png_path, dpi=100)
    return Path(png_path)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


def _due(step: int, every: int, last: int) -> bool:
    """True at multiples of ``every`` (when > 0) and at the run's last step."""
    return step == last or (every > 0 and step % every == 0)


def _is_better(value: float, best: float | None, mode: str) -> bool:
    return best is None or (value > best if mode == "max" else value < best)


def _alive(tree: Any) -> bool:
    """False if any array was deleted (donated to a step that did not return)."""
    return not any(isinstance(x, jax.Array) and x.is_deleted() for x in jax.tree.leaves(tree))


_OPTIMIZER_FIELDS = ("batch_size", "lr", "b1", "b2", "decay_steps", "decay_rate", "clip_norm", "seed")


class Trainer:
    """Owns the optimiser and the jitted train step for one task and config.

    ``trainer.step(state, batch)`` is a single ``jax.jit`` with ``state`` donated (its buffers are
    reused for the output, so do not touch the passed-in state afterwards). It is traced once per
    batch shape; :attr:`compile_count` lets tests assert that it is not recompiled.

    The step runs on :attr:`mesh` (``config.devices`` devices): the state is replicated on it,
    each batch sharded along its leading axis (:func:`ssconv_jax.training.parallel.shard_batch`), and the
    output state replicated again.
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
        """:func:`init_train_state`, replicated on the trainer's mesh."""
        return replicate(init_train_state(self.task, self.config, example_batch), self.mesh)

    def _step_impl(self, state: TrainState, batch: Batch) -> tuple[TrainState, dict[str, jax.Array]]:
        self.trace_count += 1  # python side effect: runs only while tracing
        rng = jax.random.fold_in(state.rng_base, state.step)

        def loss_fn(params):
            return self.task.loss(params, state.batch_stats, batch, rng, True)

        (loss, (batch_stats, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        if batch_stats is None:
            batch_stats = state.batch_stats
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = self.tx.update(grads, state.opt_state, state.params)
        new = state.replace(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                            batch_stats=batch_stats, opt_state=opt_state)
        # A non-finite step leaves the state as it was, so the caller can stop on the last good
        # state (the input buffers are donated and gone otherwise).
        ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        new = jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, state)
        out = {k: jnp.asarray(v, jnp.float32) for k, v in dict(metrics).items()}
        out.update(loss=jnp.asarray(loss, jnp.float32), grad_norm=grad_norm,
                   lr=jnp.asarray(self.schedule(state.step), jnp.float32))
        return new, out

    def step(self, state: TrainState, batch: Batch) -> tuple[TrainState, dict[str, jax.Array]]:
        """One update: (state at s, batch_fn(s)) -> (state at s + 1, metrics incl. loss/lr/grad_norm).

        ``batch`` is the global batch (in every process, when multi-host); a state not yet on the
        mesh (e.g. from :func:`init_train_state`) is replicated onto it first."""
        return self._step(replicate(state, self.mesh), shard_batch(batch, self.mesh))

    def train(self, batch_fn: BatchFn, *, resume: bool = True, meta: Mapping[str, Any] | None = None,
              stop_after: int | None = None,
              callback: Callable[[int, Mapping[str, float]], None] | None = None,
              state: TrainState | None = None) -> tuple[TrainState, dict[str, Any]]:
        """Run up to ``config.steps`` updates; see :func:`train`."""
        return _Run(self, batch_fn, resume, meta, stop_after, callback, state).run()


class _Run:
    """The state of one ``train`` call (files, managers, counters), split off for readability."""

    def __init__(self, trainer, batch_fn, resume, meta, stop_after, callback, state):
        self.trainer, self.cfg, self.task = trainer, trainer.config, trainer.task
        self.batch_fn, self.resume, self.meta = batch_fn, resume, meta
        self.stop_after, self.callback, self.state = stop_after, callback, state
        self.out = None if self.cfg.out_dir is None else Path(self.cfg.out_dir).absolute()
        self.ckpt = self.best_mngr = self.log_file = None
        self.best_value = self.best_step = None
        self.last_saved = -1
        self.time_offset = 0.0
        self.writer = True

    # -- setup -----------------------------------------------------------------------------

    def _open(self, start_state: TrainState) -> TrainState:
        """Create the run files and managers; restore the latest checkpoint when resuming."""
        cfg, out = self.cfg, self.out
        if out is None:
            return start_state
        out.mkdir(parents=True, exist_ok=True)
        keep = cfg.keep_checkpoints or None
        self.ckpt = ocp.CheckpointManager(out / CHECKPOINT_DIR,
                                          options=ocp.CheckpointManagerOptions(max_to_keep=keep))
        latest = self.ckpt.latest_step()
        if latest is not None and not self.resume:
            raise FileExistsError(f"{out / CHECKPOINT_DIR} already holds step {latest}; "
                                  "pass resume=True or use a fresh out_dir")
        meta = self.meta
        if (out / CONFIG_FILE).exists():
            old_cfg, old_meta = load_run_config(out)
            meta = old_meta if meta is None else meta
            changed = [f for f in _OPTIMIZER_FIELDS if getattr(old_cfg, f) != getattr(cfg, f)]
            if changed and latest is not None:
                warnings.warn(f"resuming {out} with changed settings {changed}: the run will not "
                              "match an uninterrupted one", stacklevel=4)
        # multi-host: every process saves checkpoints (orbax coordinates them); only process 0
        # writes the plain files, so processes sharing out_dir do not interleave lines
        self.writer = jax.process_index() == 0
        if self.writer:
            save_run_config(out, cfg, meta)
        state = start_state
        if latest is not None:
            skeleton = _abstract(start_state, self.trainer.replicated)  # straight onto the mesh
            state = self.ckpt.restore(latest, args=ocp.args.StandardRestore(skeleton))
            self.last_saved = latest
        restored = int(state.step)
        name = self.task_best_metric
        if name is not None and getattr(self.task, "evaluate", None) is not None:
            self.best_mngr = ocp.CheckpointManager(out / BEST_DIR, options=ocp.CheckpointManagerOptions(
                max_to_keep=1, best_fn=lambda m: m[name], best_mode=self.task_best_mode))
            for s in self.best_mngr.all_steps():  # a best from after the restore point is stale
                if s > restored:
                    self.best_mngr.delete(s)
            self.best_step = self.best_mngr.best_step()
            if self.best_step is not None:
                self.best_value = float(self.best_mngr.metrics(self.best_step)[name])
        if self.writer:
            self.time_offset = _truncate_log(out / LOG_FILE, restored)
            self.log_file = open(out / LOG_FILE, "a")  # noqa: SIM115 - closed in _close
        return state

    @property
    def task_best_metric(self) -> str | None:
        return getattr(self.task, "best_metric", None)

    @property
    def task_best_mode(self) -> str:
        mode = getattr(self.task, "best_mode", "max")
        if mode not in ("max", "min"):
            raise ValueError(f"best_mode must be 'max' or 'min', got {mode!r}")
        return mode

    def _close(self):
        for manager in (self.ckpt, self.best_mngr):
            if manager is not None:
                manager.wait_until_finished()  # async saves must land before we return or raise
                manager.close()
        if self.log_file is not None:
            self.log_file.close()

    # -- per-step actions ------------------------------------------------------------------

    def _log(self, row: Mapping[str, Any]):
        if self.log_file is not None:
            self.log_file.write(json.dumps(row, default=_json_default) + "\n")
            self.log_file.flush()

    def _save(self, state: TrainState):
        step = int(state.step)
        if self.ckpt is not None and step > self.last_saved:
            self.ckpt.save(step, args=ocp.args.StandardSave(state))
            self.last_saved = step

    def _evaluate(self, state: TrainState, step: int) -> dict[str, float]:
        metrics = {k: float(v) for k, v in dict(self.task.evaluate(state)).items()}
        self._log({"step": step, "eval": metrics})
        name = self.task_best_metric
        if name is not None:
            if name not in metrics:
                raise KeyError(f"task.evaluate returned {sorted(metrics)}, no best_metric {name!r}")
            if _is_better(metrics[name], self.best_value, self.task_best_mode):
                self.best_value, self.best_step = metrics[name], step
                if self.best_mngr is not None:
                    self.best_mngr.save(step, args=ocp.args.StandardSave(state), metrics=metrics)
        return metrics

    # -- the loop --------------------------------------------------------------------------

    def run(self) -> tuple[TrainState, dict[str, Any]]:

        cfg, trainer = self.cfg, self.trainer
        t_call = time.perf_counter()
        batch = self.batch_fn(0)
        state = self.state if self.state is not None else trainer.init_state(batch)
        bar = None
        last_loss, last_eval, steps_done = None, None, 0
        window: dict[str, list[float]] = {}
        window_time, window_steps = 0.0, 0
        try:
            state = self._open(state)
            start = int(state.step)
            end = cfg.steps if self.stop_after is None else min(cfg.steps, start + self.stop_after)
            bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, desc="train",
                       dynamic_ncols=True)
            if start < end and start != 0:
                batch = self.batch_fn(start)
            for s in range(start, end):
                t0 = time.perf_counter()
                state, metrics = trainer.step(state, batch)
                if s + 1 < end:  # build the next batch while the device runs this step
                    batch = self.batch_fn(s + 1)
                # One host sync per step: the loss is checked before anything is logged or saved.
                metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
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
                           "samples_per_s": sps,
                           "time": self.time_offset + time.perf_counter() - t_call}
                    self._log(row)
                    bar.set_postfix(loss=f"{row['loss']:.4g}",
                                    **({"samples/s": f"{sps:.1f}"} if sps else {}))
                    window, window_time, window_steps = {}, 0.0, 0
                if getattr(self.task, "evaluate", None) is not None and _due(step, cfg.eval_every,
                                                                             cfg.steps):
                    last_eval = self._evaluate(state, step)
                if _due(step, cfg.checkpoint_every, cfg.steps):
                    self._save(state)
                if self.callback is not None:
                    self.callback(step, metrics)
            if self.stop_after is not None:
                self._save(state)  # an intentional stop is a resume point
        except KeyboardInterrupt:
            if _alive(state):
                self._save(state)
            else:
                warnings.warn("interrupted inside a train step: no checkpoint for the current step",
                              stacklevel=2)
            raise
        finally:
            if bar is not None:
                bar.close()
            self._close()
        return state, self._summary(state, steps_done, time.perf_counter() - t_call, last_loss, last_eval)

    def _summary(self, state, steps_done, seconds, last_loss, last_eval) -> dict[str, Any]:
        step = int(state.step)
        paths = {}
        if self.out is not None:
            log = self.out / LOG_FILE
            if last_loss is None and log.exists():  # nothing ran in this call: the log's last loss
                losses = [r["loss"] for r in read_log(log) if "loss" in r]
                last_loss = losses[-1] if losses else None
            paths = {"out_dir": str(self.out), "checkpoints": str(self.out / CHECKPOINT_DIR),
                     "log": str(log), "config": str(self.out / CONFIG_FILE)}
            if self.best_step is not None:
                paths["best"] = str(self.out / BEST_DIR)
            if self.writer and log.exists() and log.stat().st_size > 0:
                paths["plot"] = str(plot_log(log, self.out / PLOT_FILE))
        return {"steps": step, "steps_this_call": steps_done, "completed": step >= self.cfg.steps,
                "seconds": seconds, "final_loss": last_loss, "last_eval": last_eval,
                "best_metric": self.task_best_metric, "best_value": self.best_value,
                "best_step": self.best_step, "compile_count": self.trainer.compile_count,
                "paths": paths}


def train(task: TrainTask, config: TrainConfig, batch_fn: BatchFn, *, resume: bool = True,
          meta: Mapping[str, Any] | None = None, stop_after: int | None = None,
          callback: Callable[[int, Mapping[str, float]], None] | None = None,
          state: TrainState | None = None) -> tuple[TrainState, dict[str, Any]]:
    """Train ``task`` for ``config.steps`` updates on ``batch_fn(step)`` batches.

    Args:
      task: a :class:`TrainTask` (or any object with its attributes).
      config: the :class:`TrainConfig`.
      batch_fn: ``batch_fn(step) -> {name: np.ndarray}``, a pure function of the 0-based step with
        the same shapes every step (a new shape recompiles the step).
      resume: continue from the latest checkpoint in ``out_dir/checkpoints`` when there is one
        (log lines after it are dropped); False refuses to start over existing checkpoints.
      meta: JSON-serialisable dict stored in ``config.json`` (e.g. the model config); None keeps
        the one already there.
      stop_after: run at most this many updates in this call, then checkpoint and return
        (``summary['completed']`` is False); a later call resumes.
      callback: ``callback(step, metrics)`` after each update (host floats). A KeyboardInterrupt
        raised in it (or by Ctrl-C) saves a checkpoint of the current state and is re-raised.
      state: start from this state instead of initialising from ``config.seed`` (ignored when a
        checkpoint is resumed). It is donated.

    Returns:
      (final TrainState, summary) with summary keys ``steps``, ``steps_this_call``, ``completed``,
      ``seconds``, ``final_loss``, ``last_eval``, ``best_metric``, ``best_value``, ``best_step``,
      ``compile_count`` and ``paths`` (out_dir, checkpoints, best, log, config, plot).

    Raises:
      NonFiniteLossError (a FloatingPointError) naming the step whose loss or gradient was not
      finite; the non-finite update is not applied and not saved.
    """
    return Trainer(task, config).train(batch_fn, resume=resume, meta=meta, stop_after=stop_after,
                                       callback=callback, state=state)
