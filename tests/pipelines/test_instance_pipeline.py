"""Instance pipeline: batches, augmentation, losses, train -> checkpoint -> resume, and the
train / evaluate / predict commands on a BOP dataset written by another tool chain."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from ssconv_jax.cli import main
from ssconv_jax.core.checks import CapacityOverflowError
from ssconv_jax.data.io.inputs import read_pose_json
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.pipelines.instance_task import InstanceBatches, augment, check_overflow, vote_loss
from tests.foreign_bop import write_cube_bop_dataset
from tests.pose_helpers import TINY_SPEC

TINY_RUN = {
    "model": {"backbone": {"name": "tiny", "stages": [list(map(list, s)) for s in TINY_SPEC.stages]},
              "voxel_size": 0.01, "grid": 16, "n_points": 64, "head_hidden": ["8x0e + 4x1o"],
              "steer_levels": [0]},
    "train": {"steps": 4, "batch_size": 2, "log_every": 1, "checkpoint_every": 2, "seed": 3},
    "n_model_points": 32,
    "val_fraction": 0.0,
}


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    root = tmp_path_factory.mktemp("foreign_bop")
    write_cube_bop_dataset(root, n_images=3, split="train")
    write_cube_bop_dataset(root, n_images=3, split="test")
    return root


@pytest.fixture(scope="module")
def samples(foreign):
    ds = BopDataset(foreign, "train")
    return [ds[i] for i in range(len(ds))]


def test_batches_are_a_pure_function_of_the_step(samples):
    b = InstanceBatches(samples, (2, 10), batch_size=2, n_points=64, n_model_points=16, seed=1)
    x, y = b(5), b(5)
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])
    assert not np.array_equal(b(5)["points"], b(6)["points"])
    assert set(np.unique(x["obj_index"])) <= {0, 1}
    with pytest.raises(ValueError, match="obj_id"):
        InstanceBatches(samples, (2,), 2, 64, 16)


def test_augment_moves_labels_with_the_cloud(samples):
    b = InstanceBatches(samples, (2, 10), 2, 64, 16)(0)
    a = augment({k: jnp.asarray(v) for k, v in b.items()}, jax.random.PRNGKey(0), so3=True)
    # the cloud in the object's frame, R^T (p - t), is unchanged: labels moved with the cloud
    before = np.einsum("bji,bnj->bni", b["R"], b["points"] - b["t"][:, None])
    pa, ra, ta = (np.asarray(a[k]) for k in ("points", "R", "t"))
    after = np.einsum("bji,bnj->bni", ra, pa - ta[:, None])
    np.testing.assert_allclose(after, before, atol=2e-6)
    assert np.abs(np.asarray(a["points"]) - b["points"]).max() > 1e-2  # it did move


def test_vote_loss_is_zero_for_perfect_votes(samples):
    b = InstanceBatches(samples, (2, 10), 2, 64, 16)(0)
    scale = 0.1
    off = (b["t"][:, None] - b["points"]) / scale
    axes = np.swapaxes(b["R"][:, :, :2], 1, 2)
    votes = np.concatenate([off[:, :, None], np.broadcast_to(axes[:, None], (2, 64, 2, 3))], 2)
    assert float(vote_loss(jnp.asarray(votes), None, b, scale)) < 1e-8
    assert float(vote_loss(jnp.asarray(votes) + 0.1, None, b, scale)) > 1e-3


def test_check_overflow_raises():
    check_overflow(3, {"overflow": 0.0})
    with pytest.raises(CapacityOverflowError, match="step 7"):
        check_overflow(7, {"overflow": 0.5})


def _params_of(run_dir):
    from ssconv_jax.training.trainer import restore_checkpoint

    return restore_checkpoint(run_dir / "checkpoints")


def test_train_resume_evaluate_predict_cli(foreign, tmp_path, capsys):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY_RUN))
    base = ["train", "--config", str(cfg), "--dataset", str(foreign), "--quiet"]
    # uninterrupted 4 steps
    assert main(base + ["--out", str(tmp_path / "full")]) == 0
    # interrupted after 2 steps, then resumed to 4
    from ssconv_jax.pipelines.instance_run import InstanceRunConfig, train_instance

    run = InstanceRunConfig.from_dict({**TINY_RUN, "dataset": str(foreign)})
    first = train_instance(run, tmp_path / "split", progress=False, stop_after=2)
    assert first["summary"]["compile_count"] == 1  # no recompilation after the first step
    assert main(base + ["--out", str(tmp_path / "split")]) == 0
    a, b = _params_of(tmp_path / "full"), _params_of(tmp_path / "split")
    assert int(a["step"]) == int(b["step"]) == 4
    for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"]), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    for x, y in zip(jax.tree.leaves(a["batch_stats"]), jax.tree.leaves(b["batch_stats"]), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    run_dir = tmp_path / "full"
    assert (run_dir / "training.png").stat().st_size > 0
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]
    assert {"add1", "add2", "rot_deg", "trans_mm", "overflow"} <= set(log[0])

    # evaluate on the foreign test split through the CLI
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run_dir), "--dataset", str(foreign),
                 "--split", "test", "--which", "latest", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "mean ADD(-S) accuracy" in text and "benchvise" in text and "eggbox" in text
    res = json.loads((run_dir / "results.json").read_text())
    assert len(res["rows"]) == 6 and all(np.isfinite(r["error"]) for r in res["rows"])

    # predict from an RGB-D frame + mask of the foreign test split
    scene = foreign / "test" / "000001"
    out = tmp_path / "pose.json"
    assert main(["predict", "--checkpoint", str(run_dir), "--which", "latest",
                 "--depth", str(scene / "depth" / "000000.png"),
                 "--mask", str(scene / "mask_visib" / "000000_000000.png"),
                 "--rgb", str(scene / "rgb" / "000000.png"),
                 "--camera", str(foreign / "camera.json"), "--obj-id", "10", "--out", str(out)]) == 0
    pose = read_pose_json(out)
    R = np.asarray(pose["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert np.linalg.norm(pose["t"]) > 0.2  # in front of the camera, metres
    with pytest.raises(ValueError, match="obj_id"):
        main(["predict", "--checkpoint", str(run_dir), "--which", "latest",
              "--depth", str(scene / "depth" / "000000.png"),
              "--mask", str(scene / "mask_visib" / "000000_000000.png"),
              "--camera", str(foreign / "camera.json"), "--obj-id", "5"])


@pytest.mark.slow
def test_demo_end_to_end_tiny(tmp_path, capsys):
    """The demo command with a tiny schedule: data generation, training, evaluation, table."""
    args = ["demo", "--out", str(tmp_path / "demo"), "--quiet",
            "--set", "train.steps=6", "--set", "train.batch_size=4", "--set", "train.eval_every=3",
            "--set", "train.checkpoint_every=3", "--set", "model.n_points=64"]
    from ssconv_jax.pipelines import instance_run

    old = instance_run.PRESETS["cpu"]["synth"]
    instance_run.PRESETS["cpu"]["synth"] = dict(old, n_train=6, n_test=2, objects=(1, 2), workers=1)
    try:
        assert main(args) == 0
    finally:
        instance_run.PRESETS["cpu"]["synth"] = old
    out = capsys.readouterr().out
    assert "mean ADD(-S) accuracy" in out and "mug" in out
    summary = json.loads((tmp_path / "demo" / "demo_summary.json").read_text())
    assert summary["n_test"] == 4 and 0.0 <= summary["mean_accuracy"] <= 1.0
    assert (tmp_path / "demo" / "run" / "training.png").exists()
