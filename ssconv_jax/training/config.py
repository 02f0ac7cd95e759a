"""The training run's settings (:class:`TrainConfig`) and the optimiser they describe.

``TrainConfig`` round-trips through plain dicts with the package's one generic config machinery
(:class:`ssconv_jax.common.config.ConfigMixin`): ``from_dict`` converts and type-checks every value
(``"1e-3"`` read by YAML as a string becomes a float, unknown keys and non-finite floats are refused,
naming the field); ``__post_init__`` adds the range checks.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import optax

from ssconv_jax.common.config import ConfigMixin

__all__ = ["TrainConfig", "make_optimizer", "make_schedule"]


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


@dataclasses.dataclass
class TrainConfig(ConfigMixin):
    """Optimiser and loop settings (JSON/YAML friendly: ``to_dict`` / ``from_dict`` / ``load``).

    Attributes:
      steps: total number of updates of the run (a resumed run continues up to this count).
      batch_size: samples per batch; used only for the samples/s throughput.
      lr, b1, b2: Adam learning rate and moment decays.
      decay_steps, decay_rate: staircase schedule ``lr * decay_rate ** (step // decay_steps)``,
        in optimiser steps whatever the dataset size (the original halves every 3000 batches on
        LineMOD, 5000 on REAL275); 0 keeps the rate constant.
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
        # Types are converted and checked by from_dict; direct construction is checked here too,
        # since a float step count would only fail deep inside the loop.
        for name, minimum in (("steps", 1), ("batch_size", 1), ("log_every", 1), ("decay_steps", 0),
                              ("seed", 0), ("checkpoint_every", 0), ("eval_every", 0),
                              ("keep_checkpoints", 0)):
            _check_int(name, getattr(self, name), minimum)
        if self.devices is not None:
            _check_int("devices", self.devices, 1, "None (all devices) or ")
        for name in ("lr", "decay_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("b1", "b2"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be in [0, 1), got {getattr(self, name)!r}")
        if self.clip_norm is not None and not self.clip_norm > 0:
            raise ValueError(f"TrainConfig.clip_norm must be > 0 or None, got {self.clip_norm!r}")


def _check_int(name: str, value, minimum: int, alternative: str = "") -> None:
    if not _is_int(value):
        raise ValueError(f"TrainConfig.{name} must be {alternative}an int, got {value!r}")
    if value < minimum:
        raise ValueError(f"TrainConfig.{name} must be {alternative}>= {minimum}, got {value!r}")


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
