"""Instance pipeline: batches, augmentation, losses, train -> checkpoint -> resume (identical to
an uninterrupted run; a changed config is refused, more steps extend the run), evaluation per
dataset and split with the dataset's object names, and prediction from an RGB-D frame, on a BOP
dataset written by another tool chain. One tiny run (module fixture) serves all checks."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import ssconv_jax as sj
from ssconv_jax.data.io.inputs import cloud_from_rgbd
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.metrics.instance_eval import bop_csv_name
from ssconv_jax.pipelines.instance_run import (
    BOP_METHOD,
    InstanceRunConfig,
    describe_instance_eval,
    evaluate_instance,
    predict_instance,
    train_instance,
)
from ssconv_jax.pipelines.instance_task import InstanceBatches, dataset_object_names, vote_loss
from ssconv_jax.pipelines.pose_refine import IcpRefine
from ssconv_jax.pipelines.pose_views import ViewConsensus
from ssconv_jax.pipelines.registry import get_task
from ssconv_jax.pipelines.run_config import apply_overrides
from ssconv_jax.pipelines.scaffold import augment
from ssconv_jax.training.checkpoints import restore_checkpoint
from tests.foreign_bop import write_cube_bop_dataset

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("instance_runs")

TINY_RUN = {
    # two stages (Feature-Steering on level 0) on the cheapest backbone: l <= 1, two levels
    "model": {"encoder": {"backbone": {"name": "tiny_l1", "stages": [[[2, 2]], [[2, 2]]]},
                          "voxel_size": 0.01, "grid": 16, "n_points": 64},
              "head": {"hidden": ["8x0e + 4x1o"], "products": 4}, "steering": {"levels": [0]}},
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
    voters = np.ones((2, 64), bool)
    assert float(vote_loss(jnp.asarray(votes), voters, b, scale)) < 1e-8
    assert float(vote_loss(jnp.asarray(votes) + 0.1, voters, b, scale)) > 1e-3
    # points that do not vote (outside the grid) do not count, whatever their votes
    voters[:, 40:] = False
    garbage = votes.copy()
    garbage[:, 40:] += 5.0
    assert float(vote_loss(jnp.asarray(garbage), voters, b, scale)) < 1e-8


def test_object_names_come_from_the_dataset(foreign, tmp_path):
    from ssconv_jax.data.synth.bop_scenes import generate_bop_dataset

    # the foreign boxes are not LineMOD objects, although their ids are LineMOD ids
    assert dataset_object_names(foreign) == {2: "obj_000002", 10: "obj_000010"}
    generate_bop_dataset(tmp_path / "syn", 0, 0, (1, 2), workers=1, progress=False)
    from ssconv_jax.data.synth.meshes import object_library

    lib = object_library((1, 2))
    assert dataset_object_names(tmp_path / "syn") == {1: lib[1].name, 2: lib[2].name}
    # a LineMOD models_info (diameters of the 13-object protocol) gets the LineMOD names
    from ssconv_jax.data.readers.linemod_meta import LINEMOD_DIAMETERS_MM, LINEMOD_NAMES

    (tmp_path / "lm" / "models").mkdir(parents=True)
    info = {str(o): {"diameter": d + 0.3} for o, d in LINEMOD_DIAMETERS_MM.items()}
    (tmp_path / "lm" / "models" / "models_info.json").write_text(json.dumps(info))
    assert dataset_object_names(tmp_path / "lm") == {o: LINEMOD_NAMES[o] for o in LINEMOD_DIAMETERS_MM}


# ------------------------------------------------------------------ one tiny run, many checks
@pytest.fixture(scope="module")
def runs(foreign, tmp_path_factory):
    """4 steps trained uninterrupted ("full"), and ("split") a 3-step run interrupted after 2
    steps, then resumed with train.steps raised to 4 (which extends it): the same 4 updates."""
    base = tmp_path_factory.mktemp("instance_runs")
    cfg = InstanceRunConfig.from_dict({**TINY_RUN, "dataset": str(foreign)})
    full = train_instance(cfg, base / "full", progress=False)
    short = apply_overrides(cfg, ["train.steps=3"])
    first = train_instance(short, base / "split", progress=False, stop_after=2)
    # the checks of a changed config run before any training (nothing compiles)
    refused = {}
    for name, sets in (("changed", ["train.lr=0.001", "n_model_points=16"]),
                       ("fewer_steps", ["train.steps=2"])):
        with pytest.raises(ValueError) as e:
            train_instance(apply_overrides(short, sets), base / "split", progress=False)
        refused[name] = str(e.value)
    second = train_instance(cfg, base / "split", progress=False)
    return {"config": cfg, "full": base / "full", "split": base / "split", "refused": refused,
            "summaries": (full["summary"], first["summary"], second["summary"])}


def test_resumed_and_extended_run_equals_the_uninterrupted_one(runs):
    full, first, second = runs["summaries"]
    assert first["compile_count"] == 1  # no recompilation after the first step
    assert first["steps"] == 2 and not first["completed"]
    assert second["steps"] == 4 and second["steps_this_call"] == 2 and second["completed"]
    a, b = restore_checkpoint(runs["full"] / "checkpoints"), restore_checkpoint(runs["split"] / "checkpoints")
    assert int(a["step"]) == int(b["step"]) == 4
    for key in ("params", "batch_stats"):
        for x, y in zip(jax.tree.leaves(a[key]), jax.tree.leaves(b[key]), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


def test_run_files(runs):
    run_dir = runs["full"]
    assert (run_dir / "training.png").stat().st_size > 0
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]
    # the schedule is the one given, in steps: decay_steps 0 stays 0 (a constant rate), it is not
    # replaced by the steps of one pass over the data (which halved the rate every 2 steps here)
    lrs = [r["lr"] for r in log if "lr" in r]
    assert len(lrs) == 4 and all(lr == pytest.approx(0.01) for lr in lrs), lrs
    assert {"add1", "add2", "rot_deg", "trans_mm", "overflow"} <= set(log[0])
    saved = json.loads((run_dir / "config.json").read_text())
    meta = saved["meta"]
    assert meta["task"] == "instance"
    # the run is stamped with what made it (issue 14): our version and the libraries'
    assert saved["versions"]["ssconv_jax"] == sj.__version__
    assert {"jax", "jaxlib", "flax", "e3nn_jax", "orbax-checkpoint"} <= set(saved["versions"])
    assert "not installed" not in saved["versions"].values()
    assert meta["given"]["objects"] is None and meta["run"]["objects"] == [2, 10]  # resolved
    assert meta["run"]["train"]["decay_steps"] == meta["given"]["train"]["decay_steps"] == 0
    given, resolved = meta["given"]["model"]["encoder"], meta["run"]["model"]["encoder"]
    assert given["input_capacity"] is None and resolved["input_capacity"]


def test_evaluate_writes_per_dataset_and_split_with_dataset_names(runs, foreign):
    spec = get_task("instance")
    run_dir = runs["full"]
    # batch_size 1: the shape of predict_instance, so both share one compiled apply
    rep = spec.evaluate(run_dir, dataset=str(foreign), split="test", which="latest", progress=False,
                        batch_size=1)
    assert "mean ADD(-S) accuracy" in rep.text and rep.text.startswith(f"\n{foreign} / test")
    assert "obj_000002" in rep.text and "benchvise" not in rep.text  # no LineMOD guess
    test_dir = run_dir / "eval" / f"{foreign.name}-test"
    res = json.loads((test_dir / "results.json").read_text())
    assert len(res["rows"]) == 6 and all(np.isfinite(r["error"]) for r in res["rows"])
    assert (test_dir / bop_csv_name(BOP_METHOD, foreign, "test")).exists()
    assert rep.summary["n_test"] == 6 and rep.summary["n_lost"] == 0
    before = (test_dir / "results.json").read_text()
    spec.evaluate(run_dir, split="train", objects=(10,), which="latest", progress=False, batch_size=1)
    train_res = json.loads((run_dir / "eval" / f"{foreign.name}-train" / "results.json").read_text())
    assert {r["obj_id"] for r in train_res["rows"]} == {10}
    assert (test_dir / "results.json").read_text() == before  # another split: not overwritten
    with pytest.raises(ValueError, match="objects"):
        spec.evaluate(run_dir, objects=(5,), which="latest", progress=False)


def test_evaluate_refines_by_icp_and_takes_view_consensus_when_asked_and_says_so(runs, foreign,
                                                                               tmp_path):
    """refine=True: the network's poses refined by ICP (the setting is recorded and printed);
    False: exactly the network's poses; the run's own setting (none here) by default. views=True
    likewise for the view consensus."""
    run_dir = runs["full"]
    kw = dict(dataset=str(foreign), split="test", which="latest", progress=False, batch_size=1)
    plain = evaluate_instance(run_dir, out_dir=tmp_path / "plain", refine=False, **kw)
    default = evaluate_instance(run_dir, out_dir=tmp_path / "default", **kw)
    icp = evaluate_instance(run_dir, out_dir=tmp_path / "icp", refine=True, **kw)
    assert plain.config["refine"] is None and default.config["refine"] is None
    assert icp.config["refine"] == IcpRefine().to_dict()
    assert "refined by ICP" in describe_instance_eval(icp, "t")
    assert "refined by ICP" not in describe_instance_eval(plain, "t")
    for a, b in zip(plain.rows, default.rows, strict=True):
        np.testing.assert_array_equal(a["R"], b["R"])
    moved = [np.abs(np.asarray(a["t"]) - np.asarray(b["t"])).max()
             for a, b in zip(plain.rows, icp.rows, strict=True)]
    assert max(moved) > 1e-4  # ICP moved some pose (a 4-step network is far from the surface)
    voted = evaluate_instance(run_dir, out_dir=tmp_path / "views", views=True, **kw)
    assert plain.config["views"] is None and voted.config["views"] == ViewConsensus().to_dict()
    assert "consensus of the network on 5 views" in describe_instance_eval(voted, "t")
    assert "consensus" not in describe_instance_eval(plain, "t")
    turned = [np.abs(np.asarray(a["R"]) - np.asarray(b["R"])).max()
              for a, b in zip(plain.rows, voted.rows, strict=True)]
    assert max(turned) > 1e-4  # some cloud's pose came from a turned view
    # the demo's lines: each step's share, scored on the same clouds
    icp.config.update(views=ViewConsensus().to_dict(), before_icp=0.75, network_alone=0.5)
    text = describe_instance_eval(icp, "t")
    assert "5 views of each cloud (turned by 15 deg; --views none: one pass): 75.0 % before ICP" in text
    assert "the network alone (one pass, no ICP): 50.0 %" in text


def test_evaluate_counts_lost_detections(runs, foreign, tmp_path):
    root = tmp_path / "lostdata"
    shutil.copytree(foreign, root)
    for folder in ("mask", "mask_visib"):  # one annotation's masks emptied: a lost detection
        path = sorted((root / "test").glob(f"*/{folder}/*.png"))[0]
        Image.fromarray(np.zeros_like(np.asarray(Image.open(path)))).save(path)
    spec = get_task("instance")
    counts = {}
    for lost in ("exclude", "fail"):
        rep = spec.evaluate(runs["full"], dataset=str(root), split="test", which="latest",
                            progress=False, batch_size=1, lost=lost, out_dir=tmp_path / lost)
        doc = json.loads((tmp_path / lost / "results.json").read_text())
        assert doc["summary"]["n_lost"] == rep.summary["n_lost"] == 1 and "1 lost" in rep.text
        assert [r["predicted"] for r in doc["rows"]].count(False) == 1 and len(doc["rows"]) == 6
        assert (tmp_path / lost / bop_csv_name(BOP_METHOD, root, "test")).exists()
        counts[lost] = sum(v["count"] for v in doc["summary"]["per_object"].values())
    assert counts == {"exclude": 5, "fail": 6}  # fail: the lost one is in the denominator


def test_predict_from_an_rgbd_frame(runs, foreign):
    scene = foreign / "test" / "000001"
    points, rgb = cloud_from_rgbd(scene / "rgb" / "000000.png", scene / "depth" / "000000.png",
                                  scene / "mask_visib" / "000000_000000.png", foreign / "camera.json")
    out = predict_instance(runs["full"], points, rgb, obj_id=10, which="latest")
    R = np.asarray(out["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert np.linalg.norm(out["t"]) > 0.2  # in front of the camera, metres
    voted = predict_instance(runs["full"], points, rgb, obj_id=10, which="latest", views=True)
    np.testing.assert_allclose(voted["R1"], out["R1"], atol=1e-6)  # stage 1 of the cloud itself
    Rv = np.asarray(voted["R"])
    np.testing.assert_allclose(Rv @ Rv.T, np.eye(3), atol=1e-4)
    assert np.linalg.norm(np.asarray(voted["t"]) - np.asarray(out["t"])) < 0.05
    with pytest.raises(ValueError, match="obj_id"):
        predict_instance(runs["full"], points, rgb, obj_id=5, which="latest")


def test_resume_refuses_other_settings_and_more_steps_extend_the_run(runs):
    changed = runs["refused"]["changed"]
    assert "train.lr: saved 0.01, given 0.001" in changed and "n_model_points: saved 32, given 16" in changed
    assert "train.steps: saved 3, given 2" in runs["refused"]["fewer_steps"]
    log = [json.loads(x) for x in (runs["split"] / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]
    # the run keeps what it resolved (capacities, object ids): the same network as before
    meta = json.loads((runs["split"] / "config.json").read_text())["meta"]
    assert meta["run"]["model"] == runs["summaries"][1]["config"]["model"]
    assert meta["given"]["train"]["steps"] == 4 and meta["run"]["train"]["steps"] == 4


@pytest.mark.slow
def test_demo_end_to_end_tiny(tmp_path):
    """The demo with a tiny schedule: data generation, training, evaluation, table."""
    import dataclasses

    from ssconv_jax.pipelines.instance_run import demo_instance
    from ssconv_jax.pipelines.presets import instance_cpu

    preset = instance_cpu()
    preset = dataclasses.replace(preset, data=dataclasses.replace(
        preset.data, n_train=6, n_test=2, objects=(1, 2), workers=1),
        run=dataclasses.replace(preset.run, objects=(1, 2)))
    rep = demo_instance(tmp_path / "demo", preset, progress=False, overrides=[
        "train.steps=6", "train.batch_size=4", "train.eval_every=3", "train.checkpoint_every=3",
        "model.encoder.n_points=64"])
    assert "mean ADD(-S) accuracy" in rep.text and "mug" in rep.text and "time: data" in rep.text
    summary = json.loads((tmp_path / "demo" / "demo_summary.json").read_text())
    assert summary["n_test"] == 4 and 0.0 <= summary["mean_accuracy"] <= 1.0
    assert (tmp_path / "demo" / "run" / "training.png").exists()
