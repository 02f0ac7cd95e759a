"""TrainState, init_train_state and the free pure train_step (ssconv_jax/training/state.py)."""

import dataclasses
import functools

import jax
import numpy as np
import pytest

from ssconv_jax.training.config import TrainConfig, make_optimizer
from ssconv_jax.training.loop import Trainer, train
from ssconv_jax.training.state import TrainState, init_train_state, train_step
from tests.training.tiny_regression import TASK, assert_trees_equal, batch_fn, host

CFG = TrainConfig(steps=5, batch_size=16, out_dir=None, progress=False, seed=3)


def test_same_seed_same_params_and_different_seed_differs():
    a, _ = train(TASK, CFG, batch_fn)
    b, _ = train(TASK, CFG, batch_fn)
    jax.tree.map(np.testing.assert_array_equal, host(a.params), host(b.params))
    jax.tree.map(np.testing.assert_array_equal, host(a.batch_stats), host(b.batch_stats))
    init3 = init_train_state(TASK, CFG, batch_fn(0))
    init4 = init_train_state(TASK, dataclasses.replace(CFG, seed=4), batch_fn(0))
    assert not np.array_equal(init3.params["Dense_0"]["kernel"], init4.params["Dense_0"]["kernel"])
    assert not np.array_equal(init3.rng_base, init4.rng_base)


@pytest.fixture(scope="module")
def jitted_step():
    return jax.jit(functools.partial(train_step, task=TASK, optimizer=make_optimizer(CFG)))


def test_train_step_called_directly_is_pure(jitted_step):
    state = init_train_state(TASK, CFG, batch_fn(0))
    assert isinstance(state, TrainState) and int(state.step) == 0
    rng = jax.random.fold_in(state.rng_base, state.step)
    before = host(state)
    new_a, metrics_a = jitted_step(state, batch_fn(0), rng)
    new_b, metrics_b = jitted_step(state, batch_fn(0), rng)  # not donated: the input is unchanged
    assert_trees_equal(state, before, atol=0)
    assert_trees_equal(new_a, new_b, atol=0)
    assert host(metrics_a) == host(metrics_b)
    assert int(new_a.step) == 1
    assert sorted(metrics_a) == ["grad_norm", "loss", "mae"]
    assert float(metrics_a["grad_norm"]) > 0
    for a, b in zip(jax.tree.leaves(host(new_a.params)), jax.tree.leaves(before.params), strict=True):
        assert not np.array_equal(a, b)  # every parameter moved
    assert not np.array_equal(host(new_a.batch_stats)["BatchNorm_0"]["mean"],
                              before.batch_stats["BatchNorm_0"]["mean"])
    # another rng gives another dropout mask, so another update
    other, _ = jitted_step(state, batch_fn(0), jax.random.PRNGKey(123))
    kernel = host(new_a.params)["Dense_1"]["kernel"]
    assert not np.array_equal(host(other.params)["Dense_1"]["kernel"], kernel)


def test_train_step_keeps_the_state_on_a_non_finite_loss(jitted_step):
    state = init_train_state(TASK, CFG, batch_fn(0))
    batch = batch_fn(0)
    batch["y"] = np.full_like(batch["y"], np.nan)
    new, metrics = jitted_step(state, batch, jax.random.PRNGKey(0))
    assert not np.isfinite(float(metrics["loss"]))
    assert_trees_equal(new, state, atol=0)  # step included: still 0


def test_the_loop_runs_train_step(jitted_step):
    """Trainer.step is train_step with the rng fold_in(rng_base, step), plus the learning rate."""
    trainer = Trainer(TASK, CFG)
    state = trainer.init_state(batch_fn(0))
    rng = jax.random.fold_in(state.rng_base, state.step)
    expected, expected_metrics = jitted_step(state, batch_fn(0), rng)
    expected, expected_metrics = host(expected), host(expected_metrics)
    got, metrics = trainer.step(state, batch_fn(0))
    assert_trees_equal(got, expected, atol=0)
    assert float(metrics["lr"]) == pytest.approx(CFG.lr)
    assert {k: float(v) for k, v in host(metrics).items() if k != "lr"} == expected_metrics
