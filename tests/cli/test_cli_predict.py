"""``ssconv-jax predict`` over a BOP split and a folder of frames (one compilation, a BOP CSV valid
by bop_toolkit's rules, poses.json, overlays), ``ssconv-jax export`` (a parameters-only file that
predict takes in place of the run folder, same poses) and a run folder with old config keys. All
on the session's tiny interrupted run (tests/cli/conftest.py): nothing is trained here."""

import json
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.cli import main
from ssconv_jax.metrics.instance_eval import bop_csv_name
from ssconv_jax.pipelines.instance_run import BOP_METHOD
from tests.metrics.test_bop_results_csv import bop_toolkit_parse
from tests.old_run_layout import old_model_dict

pytestmark = pytest.mark.xdist_group("cli_runs")

#: objects per network call here: a shape no other test compiles, so the count is this call's
BATCH = "3"
GT_COLOUR = (0, 255, 255)
#: a small cloud (metres) for the one-object mode
CLOUD = np.array([[0.0, 0.0, 0.5], [0.01, 0.0, 0.5], [0.0, 0.01, 0.51], [0.01, 0.01, 0.5]],
                 np.float32)  # the overlays' ground-truth outline (documented in predict --help)


@pytest.fixture(scope="module")
def run(interrupted_run, tmp_path_factory):
    """A copy of the session's run (other tests resume the original)."""
    return shutil.copytree(interrupted_run["run"], tmp_path_factory.mktemp("predict") / "run")


def _predict(checkpoint, out, *args):
    return main(["predict", "--checkpoint", str(checkpoint), "--which", "latest", "--out", str(out),
                 "--batch-size", BATCH, "--quiet", *map(str, args)])


def _poses(out):
    return json.loads((out / "poses.json").read_text())


@pytest.fixture(scope="module")
def split_run(run, cli_dataset, tmp_path_factory):
    """predict over the train split (4 objects: a full and a padded batch of 3) with overlays."""
    out = tmp_path_factory.mktemp("predict") / "train"
    rc = _predict(run, out, "--dataset", cli_dataset, "--split", "train", "--viz", out / "viz")
    return {"rc": rc, "out": out}


def test_predict_over_a_split_compiles_once_and_writes_bop_files(split_run, run, cli_dataset, capsys):
    assert split_run["rc"] == 0
    out = split_run["out"]
    doc = _poses(out)
    s = doc["summary"]
    assert s["n_objects"] == 4 and s["n_lost"] == 0 and s["compilations"] == 1
    rows = doc["rows"]
    for r in rows:
        R = np.asarray(r["R"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
        assert np.asarray(r["t_m"])[2] > 0.1 and "R_gt" in r  # in front of the camera; GT kept
    parsed = bop_toolkit_parse(out / bop_csv_name(BOP_METHOD, cli_dataset, "train"))
    assert (parsed["method"], parsed["split"]) == (BOP_METHOD, "train")
    assert len(parsed["ests"]) == 4
    for est, r in zip(parsed["ests"], rows, strict=True):
        assert (est["scene_id"], est["im_id"], est["obj_id"]) == (r["scene_id"], r["im_id"], r["obj_id"])
        np.testing.assert_allclose(est["R"], r["R"], atol=1e-6)
        np.testing.assert_allclose(est["t"], 1000.0 * np.asarray(r["t_m"]), atol=1e-3)  # mm
    # the same shape on another split: nothing compiles again
    assert _predict(run, out / "test", "--dataset", cli_dataset, "--split", "test") == 0
    assert _poses(out / "test")["summary"]["compilations"] == 0
    # results are not replaced silently
    capsys.readouterr()
    assert _predict(run, out, "--dataset", cli_dataset, "--split", "train") == 2
    assert "exists; pass overwrite=True (--overwrite)" in capsys.readouterr().err


def test_predict_writes_one_overlay_per_image_with_the_ground_truth(split_run, cli_dataset):
    viz = split_run["out"] / "viz"
    rows = _poses(split_run["out"])["rows"]
    images = {(r["scene_id"], r["im_id"]) for r in rows}
    pngs = sorted(viz.glob("*.png"))
    assert [p.name for p in pngs] == sorted(f"{s:06d}_{i:06d}.png" for s, i in images)
    for p in pngs:
        scene, im = (int(x) for x in p.stem.split("_"))
        rgb = np.asarray(Image.open(cli_dataset / "train" / f"{scene:06d}" / "rgb" / f"{im:06d}.png"))
        drawn = np.asarray(Image.open(p))
        assert drawn.shape == rgb.shape and np.any(drawn != rgb)
        assert np.any(np.all(drawn == GT_COLOUR, axis=-1))  # the ground truth's outline


def _frames_folder(cli_dataset, root):
    """The test split of the BOP fixture as a frames folder (the documented layout), written
    from the files with PIL and json only; plus one frame whose mask selects nothing."""
    scene = next((cli_dataset / "test").iterdir())
    cams = json.loads((scene / "scene_camera.json").read_text())
    gts = json.loads((scene / "scene_gt.json").read_text())
    K = np.reshape(cams["0"]["cam_K"], (3, 3))
    (root / "mask").mkdir(parents=True)
    (root / "camera.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2],
                                                  "cy": K[1, 2],
                                                  "depth_scale": cams["0"]["depth_scale"]}))
    for sub in ("rgb", "depth"):
        shutil.copytree(scene / sub, root / sub)
    for im, anns in gts.items():
        for gt_id, a in enumerate(anns):
            shutil.copy(scene / "mask_visib" / f"{int(im):06d}_{gt_id:06d}.png",
                        root / "mask" / f"{int(im):06d}_{a['obj_id']}.png")
    depth = np.asarray(Image.open(root / "depth" / "000000.png"))
    Image.fromarray(depth).save(root / "depth" / "000007.png")
    Image.fromarray(np.zeros(depth.shape, np.uint8)).save(root / "mask" / "000007_2.png")
    return root


def test_predict_over_a_frames_folder_equals_the_split(run, cli_dataset, tmp_path):
    frames = _frames_folder(cli_dataset, tmp_path / "myframes")
    assert _predict(run, tmp_path / "f", "--frames", frames, "--viz", tmp_path / "f" / "viz",
                    "--models", cli_dataset / "models") == 0
    doc = _poses(tmp_path / "f")
    assert _predict(run, tmp_path / "b", "--dataset", cli_dataset, "--split", "test") == 0
    split = _poses(tmp_path / "b")["rows"]
    got = doc["rows"]
    assert [r["im_id"] for r in got] == [0, 1, 7] and doc["summary"]["n_lost"] == 1
    assert not got[2]["predicted"] and "R" not in got[2]  # lost: no pose, not in the CSV
    for a, b in zip(got[:2], split, strict=True):  # the same clouds give the same poses
        np.testing.assert_allclose(a["R"], b["R"], atol=1e-6)
        np.testing.assert_allclose(a["t_m"], b["t_m"], atol=1e-7)
    parsed = bop_toolkit_parse(tmp_path / "f" / bop_csv_name(BOP_METHOD, "myframes", "frames"))
    assert [e["im_id"] for e in parsed["ests"]] == [0, 1]
    assert sorted(p.name for p in (tmp_path / "f" / "viz").glob("*.png")) == [
        "000000_000000.png", "000000_000001.png", "000000_000007.png"]


@pytest.mark.slow  # ~8 s: one more compilation of the exported network
def test_export_round_trip_gives_the_same_poses(run, split_run, cli_dataset, tmp_path, capsys):
    exported = tmp_path / "tiny.msgpack"
    assert main(["export", str(run), str(exported), "--which", "latest"]) == 0
    assert "MB" in capsys.readouterr().out
    size = exported.stat().st_size
    run_size = sum(f.stat().st_size for f in run.rglob("*") if f.is_file())
    assert 0 < size < run_size / 2  # no optimiser state, no history
    assert _predict(exported, tmp_path / "p", "--dataset", cli_dataset, "--split", "train") == 0
    for a, b in zip(_poses(tmp_path / "p")["rows"], _poses(split_run["out"])["rows"], strict=True):
        np.testing.assert_array_equal(a["R"], b["R"])
        np.testing.assert_array_equal(a["t_m"], b["t_m"])
    cloud = tmp_path / "c.npy"
    np.save(cloud, CLOUD)
    # refusals: an existing file, a file that is not an export
    assert main(["export", str(run), str(exported)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    bogus = tmp_path / "bogus.msgpack"
    bogus.write_bytes(b"not msgpack at all")
    assert main(["predict", "--checkpoint", str(bogus), "--cloud", str(cloud)]) == 2
    assert str(bogus) in capsys.readouterr().err


def test_a_run_folder_with_old_config_keys_still_predicts(run, split_run, cli_dataset, tmp_path,
                                                         capsys):
    old = shutil.copytree(run, tmp_path / "old_run")
    doc = json.loads((old / "config.json").read_text())
    for part in ("run", "given"):
        doc["meta"][part]["model"] = old_model_dict(doc["meta"][part]["model"])
    (old / "config.json").write_text(json.dumps(doc))
    capsys.readouterr()
    assert _predict(old, tmp_path / "p", "--dataset", cli_dataset, "--split", "train") == 0
    err = capsys.readouterr().err
    assert "older key names" in err and "model.head -> model.head.kind" in err
    for a, b in zip(_poses(tmp_path / "p")["rows"], _poses(split_run["out"])["rows"], strict=True):
        np.testing.assert_array_equal(a["R"], b["R"])


def test_predict_refuses_mixed_modes(run, cli_dataset, tmp_path, capsys):
    assert main(["predict", "--checkpoint", str(run), "--dataset", str(cli_dataset),
                 "--cloud", "c.npy", "--out", str(tmp_path)]) == 2
    assert "--cloud does not go with --dataset" in capsys.readouterr().err
    assert main(["predict", "--checkpoint", str(run), "--dataset", str(cli_dataset)]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["predict", "--checkpoint", str(run), "--cloud", "c.npy", "--viz", "v"]) == 2
    assert "--viz does not go with --cloud" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_predict_refine_icp_keeps_the_network_pose_and_needs_meshes(split_run, run, cli_dataset,
                                                                     tmp_path, capsys):
    """--refine icp: every row keeps the network's pose (R_net, t_net_m, equal to the unrefined
    call's) beside the refined one; the meshes come from the dataset, and a missing mesh is a
    clear error (exit 2) before anything is written."""
    out = tmp_path / "icp"
    assert _predict(run, out, "--dataset", cli_dataset, "--split", "train", "--refine", "icp") == 0
    doc = _poses(out)
    assert doc["summary"]["refine"]["iters"] > 0 and doc["summary"]["icp_accepted"] is not None
    plain = _poses(split_run["out"])["rows"]
    for r, p in zip(doc["rows"], plain, strict=True):
        np.testing.assert_array_equal(r["R_net"], p["R"])
        np.testing.assert_array_equal(r["t_net_m"], p["t_m"])
        R = np.asarray(r["R"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
        assert r["icp_accepted"] or np.array_equal(r["R"], r["R_net"])
    assert any(not np.array_equal(r["t_m"], r["t_net_m"]) for r in doc["rows"])
    empty = tmp_path / "no_meshes"
    empty.mkdir()
    capsys.readouterr()
    assert _predict(run, tmp_path / "x", "--dataset", cli_dataset, "--split", "train", "--refine",
                    "icp", "--models", empty) == 2
    err = capsys.readouterr().err
    assert "ICP needs the mesh" in err and "--refine none" in err
    assert not (tmp_path / "x").exists()
