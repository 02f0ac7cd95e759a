"""A tiny Dense-BatchNorm-Dropout regression task shared by the training tests (not a test file).

It has everything the loop handles: parameters, batch statistics, dropout randomness, an
evaluation and a best metric, and it compiles in well under a second.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.training.config import TrainConfig
from ssconv_jax.training.state import TrainTask

W_TRUE = np.array([[1.0], [-2.0], [0.5], [3.0]], np.float32)


class TinyNet(nn.Module):
    @nn.compact
    def __call__(self, x, train: bool):
        x = nn.Dense(16)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
        x = nn.relu(x)
        x = nn.Dropout(0.1, deterministic=not train)(x)
        return nn.Dense(1)(x)


MODEL = TinyNet()


def batch_fn(step: int) -> dict:
    """Deterministic in the step: a resumed run sees the same data. x (16, 4), y (16, 1)."""
    rng = np.random.default_rng(step)
    x = rng.normal(size=(16, 4)).astype(np.float32)
    return {"x": x, "y": x @ W_TRUE + 0.05 * rng.normal(size=(16, 1)).astype(np.float32)}


def init(rng, batch):
    return MODEL.init(rng, batch["x"], train=False)


def loss(params, batch_stats, batch, rng, train):
    variables = {"params": params, "batch_stats": batch_stats}
    if train:
        pred, updates = MODEL.apply(variables, batch["x"], train=True, rngs={"dropout": rng},
                                    mutable=["batch_stats"])
        batch_stats = updates["batch_stats"]
    else:
        pred = MODEL.apply(variables, batch["x"], train=False)
    mse = jnp.mean((pred - batch["y"]) ** 2)
    return mse, (batch_stats, {"mae": jnp.mean(jnp.abs(pred - batch["y"]))})


EVAL_BATCH = batch_fn(10_000)
_eval_mse = jax.jit(lambda p, bs: loss(p, bs, EVAL_BATCH, None, False)[0])


def evaluate(state):
    """{"mse": float} on a held-out batch."""
    return {"mse": float(_eval_mse(state.params, state.batch_stats))}


TASK = TrainTask(init=init, loss=loss, evaluate=evaluate, best_metric="mse", best_mode="min")


def config(out_dir, **kw) -> TrainConfig:
    """A 12-step run: log every 2, checkpoint every 6, eval every 4, 2 checkpoints kept."""
    base = dict(steps=12, batch_size=16, lr=0.01, log_every=2, checkpoint_every=6, eval_every=4,
                keep_checkpoints=2, out_dir=None if out_dir is None else str(out_dir), progress=False,
                seed=0)
    base.update(kw)
    return TrainConfig(**base)


def host(tree):
    return jax.tree.map(np.asarray, tree)


def assert_trees_equal(a, b, atol=1e-6):
    la, ta = jax.tree.flatten(host(a))
    lb, tb = jax.tree.flatten(host(b))
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=atol)
