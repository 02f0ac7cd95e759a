"""What a model hands the loop (:class:`TrainTask`), what a run carries (:class:`TrainState`) and
the free, pure update :func:`train_step` (the flax-examples style).

``train_step`` is the whole update: the loop (:class:`ssconv_jax.training.loop.Trainer`) jits it
with the state donated and the batch sharded over its mesh, but it can be called or jitted on its
own::

    state = init_train_state(task, config, batch)
    step = jax.jit(functools.partial(train_step, task=task, optimizer=make_optimizer(config)))
    state, metrics = step(state, batch, jax.random.fold_in(state.rng_base, state.step))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ssconv_jax.training.config import TrainConfig, make_optimizer

__all__ = ["TrainState", "TrainTask", "init_train_state", "train_step"]

#: A batch: named arrays with a common leading (sample) axis.
Batch = Mapping[str, np.ndarray]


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


def train_step(state: TrainState, batch: Batch, rng: jax.Array, *, task: TrainTask,
               optimizer: optax.GradientTransformation) -> tuple[TrainState, dict[str, jax.Array]]:
    """One update: (state at step s, batch, rng) -> (state at s + 1, metrics). Pure and jittable.

    Args:
      state: the :class:`TrainState` before the update.
      batch: the batch for this update (``{name: (B, ...) array}``), passed to ``task.loss``.
      rng: the PRNG key of this update (dropout, augmentation inside the loss); the loop uses
        ``jax.random.fold_in(state.rng_base, state.step)``, so a resumed run repeats it.
      task: supplies ``loss(params, batch_stats, batch, rng, train=True)``.
      optimizer: the optax transformation whose state is ``state.opt_state``
        (:func:`ssconv_jax.training.config.make_optimizer`).

    Returns:
      (new state, metrics): ``metrics`` holds ``task.loss``'s metrics, ``loss`` and ``grad_norm``
      (the global gradient norm before clipping) as float32 scalars. When the loss or the gradient
      norm is not finite the update is not applied: the returned state equals ``state`` (step
      included), so a caller can stop on the last good state.
    """

    def loss_fn(params):
        return task.loss(params, state.batch_stats, batch, rng, True)

    (loss, (batch_stats, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    if batch_stats is None:
        batch_stats = state.batch_stats
    grad_norm = optax.tree.norm(grads)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    new = state.replace(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                        batch_stats=batch_stats, opt_state=opt_state)
    # A non-finite step leaves the state as it was (the loop donates the input buffers, so the
    # last good state exists only if the step returns it).
    ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    new = jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, state)
    out = {k: jnp.asarray(v, jnp.float32) for k, v in dict(metrics).items()}
    out.update(loss=jnp.asarray(loss, jnp.float32), grad_norm=grad_norm)
    return new, out
