"""Multi-process data parallelism: 2 CPU processes joined by ``jax.distributed`` (localhost
coordinator, gloo collectives) train the tiny net to the parameters of one process.

Three subprocesses run tests/training/distributed_worker.py at once: processes 0 and 1 of the
2-process run, and the single-process reference with 2 simulated devices (the same global batch
and partitioning, so the same float summation order). The 2-process run must equal it exactly,
and a 1-device run (in this process) up to float summation order.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from ssconv_jax.training.loop import train
from ssconv_jax.training.state import init_train_state
from tests.training import distributed_worker as worker
from tests.training.tiny_regression import batch_fn, config

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 180


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _spawn(args, out: Path, xla_flags: str = "") -> subprocess.Popen:
    env = {**os.environ, "XLA_FLAGS": xla_flags, "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-m", "tests.training.distributed_worker", *map(str, args),
                             str(out)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _leaves(result: dict, key: str) -> list[np.ndarray]:
    return [np.asarray(x) for x in result[key]]


@pytest.mark.slow  # three subprocesses each compile and train (~15-25 s on 2 shared cores)
def test_two_processes_train_like_one(tmp_path):
    port = _free_port()
    procs = {
        "p0": _spawn((0, 2, port), tmp_path / "p0.json"),
        "p1": _spawn((1, 2, port), tmp_path / "p1.json"),
        "ref2": _spawn((0, 1, 0), tmp_path / "ref2.json", "--xla_force_host_platform_device_count=2"),
    }
    for name, p in procs.items():
        try:
            log, _ = p.communicate(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            for q in procs.values():
                q.kill()
            pytest.fail(f"{name} did not finish in {TIMEOUT_S} s")
        assert p.returncode == 0, f"{name} failed:\n{log[-3000:]}"
    res = {n: json.loads((tmp_path / f"{n}.json").read_text()) for n in procs}
    for n in ("p0", "p1"):
        assert res[n]["process_count"] == 2 and res[n]["devices"] == 2
        assert res[n]["local_devices"] == 1 and res[n]["steps"] == worker.STEPS
    assert [res[n]["process_index"] for n in ("p0", "p1")] == [0, 1]
    assert res["ref2"]["process_count"] == 1 and res["ref2"]["devices"] == 2
    # both processes hold the same replicated state, equal to the single-process 2-device run
    for key in ("params", "batch_stats", "losses"):
        for n in ("p1", "ref2"):
            for a, b in zip(_leaves(res["p0"], key), _leaves(res[n], key), strict=True):
                np.testing.assert_array_equal(a, b, err_msg=f"{key}: p0 vs {n}")
    # and, up to summation order, to one process on one device
    losses: list[float] = []
    cfg = config(None, steps=worker.STEPS, log_every=1, eval_every=0)
    state, _ = train(worker._task(), cfg, batch_fn, callback=lambda step, m: losses.append(float(m["loss"])))
    np.testing.assert_allclose(res["p0"]["losses"], losses, rtol=1e-5)
    one = {"params": jax.tree.leaves(state.params), "batch_stats": jax.tree.leaves(state.batch_stats)}
    for key, leaves in one.items():
        for a, b in zip(_leaves(res["p0"], key), leaves, strict=True):
            np.testing.assert_allclose(a, np.asarray(b), rtol=0, atol=1e-5, err_msg=key)
    # the run changed the parameters (the comparison is not between two initial states)
    init = init_train_state(worker._task(), cfg, batch_fn(0)).params
    moved = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(state.params), strict=True))
    assert moved > 1e-3
