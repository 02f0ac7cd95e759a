"""Data parallelism: the same Trainer on 1 and 2 (simulated CPU) devices gives the same run.

jax is already initialised with one CPU device in the pytest process, so the 2-device runs are
one subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` executing this file; it
runs every check and writes one JSON that the tests read (module-scoped fixture). To keep it
cheap, the 1- and 2-device runs share one instance task (its jitted init compiles once), the
resumed run reuses the stopped run's Trainer (one compilation), and XLA compiles without backend
optimisation (a few tiny steps: compilation is nearly all the time).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ssconv_jax.models.backbones import BackboneSpec
from ssconv_jax.models.instance import InstancePoseNet
from ssconv_jax.pipelines.instance_run import InstanceRunConfig
from ssconv_jax.pipelines.instance_task import instance_task
from ssconv_jax.pipelines.run_config import apply_overrides
from ssconv_jax.training.config import TrainConfig
from ssconv_jax.training.loop import Trainer, train
from ssconv_jax.training.parallel import make_mesh, shard_batch
from tests.pose_helpers import N_POINTS, surface_cloud, tiny_config
from tests.training.tiny_regression import TASK
from tests.training.tiny_regression import batch_fn as regression_batches

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("parallel")

ROOT = Path(__file__).resolve().parents[2]
STEPS = 4
BATCH = 4
#: the subprocess's XLA flags: 2 host devices, compiled as in conftest.py (much faster)
SUBPROCESS_XLA_FLAGS = ("--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0 "
                        "--xla_cpu_use_fusion_emitters=false")


def batch_fn(step: int) -> dict:
    """Posed tiny-object clouds (two objects, random rotations); a pure function of the step."""
    rng = np.random.default_rng(step)
    out = {k: [] for k in ("points", "rgb", "R", "t", "model_points")}
    for _ in range(BATCH):
        p, rgb = surface_cloud(int(rng.integers(1 << 30)), center=(0.0, 0.0, 0.0))
        R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix().astype(np.float32)
        t = np.array([0.0, 0.0, 0.7], np.float32) + rng.uniform(-0.02, 0.02, 3).astype(np.float32)
        out["points"].append(p @ R.T + t)
        out["rgb"].append(rgb)
        out["R"].append(R)
        out["t"].append(t)
        out["model_points"].append(p[:32])
    b = {k: np.stack(v).astype(np.float32) for k, v in out.items()}
    b.update(obj_index=np.arange(BATCH, dtype=np.int32) % 2, valid_points=np.ones((BATCH, N_POINTS), bool),
             symmetric=np.zeros(BATCH, bool), valid=np.ones(BATCH, bool))
    return b


def _instance_task():
    """The tiny one-stage instance net (batch norm, dropout, vote loss) as a task; data
    parallelism is under test, not the network: the cheapest backbone (l <= 1, two levels)."""
    spec = BackboneSpec("tiny_l1", (((2, 2),), ((2, 2),)))
    net = InstancePoseNet(tiny_config(backbone=spec, head="equivariant", bn_momentum=0.9,
                                      two_stage=False))
    return instance_task(net, vote_weight=1.0)


def _run(devices: int, task) -> dict:
    """Train ``task`` on ``devices`` devices."""
    cfg = TrainConfig(steps=STEPS, batch_size=BATCH, lr=0.01, out_dir=None, progress=False,
                      devices=devices)
    losses = []
    trainer = Trainer(task, cfg)
    state, summary = trainer.train(batch_fn, callback=lambda step, m: losses.append(m["loss"]))
    batch = shard_batch(batch_fn(0), trainer.mesh)
    leaf = jax.tree.leaves(state.params)[0]
    return {
        "losses": losses,
        "params": [np.asarray(x).tolist() for x in jax.tree.leaves(state.params)],
        "batch_stats": [np.asarray(x).tolist() for x in jax.tree.leaves(state.batch_stats)],
        "compile_count": summary["compile_count"],
        "mesh_devices": int(trainer.mesh.devices.size),
        "param_devices": len(leaf.sharding.device_set),
        "param_replicated": bool(leaf.sharding.is_fully_replicated),
        "batch_shard_rows": sorted({s.data.shape[0] for s in batch["points"].addressable_shards}),
        "batch_devices": len(batch["points"].sharding.device_set),
    }


def _divisibility_errors() -> list[str]:
    errors = []
    for attempt in (lambda: shard_batch({"x": np.zeros((3, 2))}, make_mesh(2)),
                    lambda: Trainer(None, TrainConfig(batch_size=3, devices=2, out_dir=None))):
        try:
            attempt()
            errors.append("")
        except ValueError as e:
            errors.append(str(e))
    return errors


def _resume_on_two_devices(tmp: Path) -> dict:
    """Stopped + resumed on 2 devices (checkpoint restored onto the mesh) vs uninterrupted."""

    def cfg(out):
        return TrainConfig(steps=6, batch_size=16, out_dir=out and str(tmp / out), progress=False,
                           devices=2, checkpoint_every=3)

    full, _ = train(TASK, cfg(None), regression_batches)
    split = Trainer(TASK, cfg("split"))  # one compilation for both calls
    split.train(regression_batches, stop_after=3)
    resumed, summary = split.train(regression_batches)
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params), strict=True))
    return {"steps_this_call": summary["steps_this_call"], "max_param_diff": diff,
            "resumed_devices": len(jax.tree.leaves(resumed.params)[0].sharding.device_set)}


def main(out_path: str):
    """Every check, in the subprocess with 2 devices."""
    task = _instance_task()  # shared: its jitted init is compiled once for both runs
    result = {"n_devices": jax.device_count(), "one": _run(1, task), "two": _run(2, task),
              "divisibility_errors": _divisibility_errors(),
              "resume": _resume_on_two_devices(Path(out_path).parent)}
    Path(out_path).write_text(json.dumps(result))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("parallel") / "result.json"
    env = dict(os.environ, XLA_FLAGS=SUBPROCESS_XLA_FLAGS, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, __file__, str(out)], env=env, cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(out.read_text())


def test_two_devices_really_used(runs):
    assert runs["n_devices"] == 2
    one, two = runs["one"], runs["two"]
    assert one["mesh_devices"] == one["param_devices"] == one["batch_devices"] == 1
    assert two["mesh_devices"] == two["param_devices"] == two["batch_devices"] == 2
    assert two["param_replicated"]
    assert two["batch_shard_rows"] == [BATCH // 2] and one["batch_shard_rows"] == [BATCH]
    assert one["compile_count"] == two["compile_count"] == 1


def test_same_losses_and_parameters_on_one_and_two_devices(runs):
    one, two = runs["one"], runs["two"]
    assert len(one["losses"]) == len(two["losses"]) == STEPS
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-5)
    assert one["losses"][0] != one["losses"][-1]  # it trained
    for name in ("params", "batch_stats"):
        assert len(one[name]) == len(two[name]) > 0
        for a, b in zip(one[name], two[name], strict=True):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)


def test_batch_not_divisible_by_devices_is_a_clear_error(runs):
    batch_error, config_error = runs["divisibility_errors"]
    assert "not divisible by the 2 devices" in batch_error and "batch['x']" in batch_error
    assert "TrainConfig.batch_size: 3 is not divisible by the 2" in config_error


def test_device_count_checks_and_cli_override():
    with pytest.raises(ValueError, match="devices: asked for"):
        make_mesh(jax.device_count() + 1)
    with pytest.raises(ValueError, match="TrainConfig.devices"):
        TrainConfig(devices=0)
    run = apply_overrides(InstanceRunConfig(), ["train.devices=2"])
    assert run.train.devices == 2
    assert InstanceRunConfig.from_dict(run.to_dict()).train.devices == 2
    assert TrainConfig.from_dict({"devices": "2"}).devices == 2


def test_resume_on_two_devices_matches_uninterrupted(runs):
    r = runs["resume"]
    assert r["steps_this_call"] == 3 and r["resumed_devices"] == 2
    assert r["max_param_diff"] <= 1e-6


if __name__ == "__main__":
    main(sys.argv[1])
