"""``ssconv-jax predict`` with category and tracking runs on a folder of RGB-D frames: per mask
class, pose and size with NOCS result dicts and box overlays; one object tracked from an
initial pose file, which reproduces the tracking evaluation's poses on the same sequence.

The frames folders are written here from a synthetic NOCS scene by plain numpy / PIL / json
(the layout a user writes: camera.json, rgb/, depth/, mask/<frame>_<class_id>.png), importing
nothing from ssconv_jax. Tiny networks, 2 training steps: plumbing, not accuracy (slow: two
trainings and three compilations)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.cli import main
from ssconv_jax.pipelines.category_run import CategoryRunConfig
from ssconv_jax.pipelines.registry import get_task
from ssconv_jax.pipelines.run_config import apply_overrides
from ssconv_jax.pipelines.tracking_run import TrackingRunConfig
from tests.helpers import small_nocs_root

TINY = "{name: tiny_l1, stages: [[[2, 2]], [[2, 2]]]}"
TINY_SETS = [f"model.encoder.backbone={TINY}", "model.encoder.n_points=64", "model.head.kind=mlp",
             "model.head.hidden=[16]", "model.encoder.grid=16", "train.steps=2", "train.batch_size=4"]


def nocs_scene_to_frames(scene: Path, out: Path, masks: bool) -> dict:
    """A NOCS scene folder (``NNNN_{color,depth,mask}.png``, ``_meta.txt``, ``_gt.json``) as a
    frames folder; returns {frame: [(class_id, inst_id), ...]} of the masks written."""
    prefixes = sorted(p.name[:-len("_color.png")] for p in scene.glob("*_color.png"))
    gt = json.loads((scene / f"{prefixes[0]}_gt.json").read_text())
    (fx, _, cx), (_, fy, cy), _ = gt["intrinsics"]
    out.mkdir(parents=True)
    (out / "camera.json").write_text(json.dumps({"fx": fx, "fy": fy, "cx": cx, "cy": cy,
                                                 "depth_scale": 1000.0 * gt["depth_unit_m"]}))
    for sub in ("rgb", "depth", "mask"):
        (out / sub).mkdir()
    written = {}
    for p in prefixes:
        shutil.copy(scene / f"{p}_color.png", out / "rgb" / f"{p}.png")
        shutil.copy(scene / f"{p}_depth.png", out / "depth" / f"{p}.png")
        if not masks:
            continue
        ids = np.asarray(Image.open(scene / f"{p}_mask.png"))
        meta = [line.split() for line in (scene / f"{p}_meta.txt").read_text().splitlines()]
        written[p] = []
        for inst, cls, _ in meta:
            inst, cls = int(inst), int(cls)
            if cls == 0 or not np.any(ids == inst):  # distractors have no class
                continue
            k = sum(c == cls for c, _ in written[p])
            name = f"{p}_{cls}.png" if k == 0 else f"{p}_{cls}_{k}.png"
            Image.fromarray(np.where(ids == inst, 255, 0).astype(np.uint8)).save(out / "mask" / name)
            written[p].append((cls, inst))
    return written


@pytest.fixture(scope="module")
def nocs_root(tmp_path_factory):
    return small_nocs_root(tmp_path_factory)


def _srt(RT):
    RT = np.asarray(RT, np.float64)
    s = np.cbrt(np.linalg.det(RT[:3, :3]))
    return RT[:3, :3] / s, RT[:3, 3], s


@pytest.mark.slow
def test_predict_category_frames(nocs_root, tmp_path):
    run = tmp_path / "cat"
    cfg = apply_overrides(CategoryRunConfig(dataset=str(nocs_root)),
                          TINY_SETS + ["model.encoder.voxel_size=0.03", "model.steering=null",
                                       "eval_samples=8"])
    get_task("category").train(cfg, run, progress=False)
    frames = tmp_path / "frames"
    masks = nocs_scene_to_frames(nocs_root / "real" / "test" / "scene_1", frames, masks=True)
    out, viz = tmp_path / "pred", tmp_path / "viz"
    assert main(["predict", "--checkpoint", str(run), "--task", "category", "--frames",
                 str(frames), "--out", str(out), "--viz", str(viz), "--quiet",
                 "--batch-size", "4"]) == 0
    doc = json.loads((out / "poses.json").read_text())
    rows, summary = doc["rows"], doc["summary"]
    assert len(rows) == sum(map(len, masks.values())) > 4  # more than one batch of 4
    assert summary["compilations"] == 1 and summary["n_images"] == len(masks)
    names = {2: "bowl", 3: "camera", 4: "can", 5: "laptop", 6: "mug", 1: "bottle"}
    for r in rows:
        assert r["predicted"] and r["class_name"] == names[r["class_id"]]
        R = np.asarray(r["R"])
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0
        assert np.all(np.asarray(r["size_m"]) > 0)
    # one NOCS result dict per frame, its poses the rows' (sRT with s = |size|)
    files = sorted((out / "predictions").glob("*.npz"))
    assert [f.name for f in files] == [f"results_frames_frames_{p}.npz" for p in sorted(masks)]
    for f in files:
        frame = f.name.split("_")[-1][:-4]
        mine = [r for r in rows if r["frame"] == frame]
        with np.load(f, allow_pickle=False) as z:
            assert z["gt_class_ids"].shape == (0,) and z["pred_RTs"].shape == (len(mine), 4, 4)
            assert z["pred_class_ids"].tolist() == [r["class_id"] for r in mine]
            for RT, sc, r in zip(z["pred_RTs"], z["pred_scales"], mine, strict=True):
                R, t, s = _srt(RT)
                assert np.allclose(R, r["R"], atol=1e-6) and np.allclose(t, r["t_m"], atol=1e-9)
                assert np.allclose(s * sc, r["size_m"], atol=1e-9)
    for p in masks:  # overlays drawn over the colour image
        shown = np.asarray(Image.open(viz / f"{p}.png"))
        rgb = np.asarray(Image.open(frames / "rgb" / f"{p}.png"))[..., :3]
        assert shown.shape == rgb.shape and np.any(shown != rgb)
    # the files of a first call are kept unless --overwrite
    assert main(["predict", "--checkpoint", str(run), "--frames", str(frames), "--out", str(out),
                 "--quiet"]) == 2


@pytest.mark.slow
def test_track_reproduces_the_evaluation(nocs_root, tmp_path):
    run = tmp_path / "trk"
    spec = get_task("tracking")
    cfg = apply_overrides(TrackingRunConfig(dataset=str(nocs_root)),
                          TINY_SETS + ["model.encoder.voxel_size=0.09375"])
    spec.train(cfg, run, progress=False)
    spec.evaluate(run, progress=False)
    seqs = run / "eval" / f"{nocs_root.name}-real_test" / "sequences"
    scene = nocs_root / "real" / "test" / "scene_1"
    frames = tmp_path / "frames"
    nocs_scene_to_frames(scene, frames, masks=False)
    n_frames = len(list((frames / "depth").glob("*.png")))
    checked = tracked = 0
    for seq in sorted(seqs.glob("scene_1_inst*.npz")):
        with np.load(seq) as z:
            track = {k: z[k] for k in z.files}
        if len(track["pred_RTs"]) != n_frames - 1:  # the object left a frame: rows missing
            continue
        R, t, s = _srt(track["init_pred_RT"])
        g = track["init_gt_scales"]
        init = tmp_path / f"{seq.stem}.json"
        init.write_text(json.dumps({"R": R.tolist(), "t_m": t.tolist(),
                                    "size_m": (s * g / np.linalg.norm(g)).tolist(),
                                    "class_id": int(track["class_id"])}))
        out = tmp_path / seq.stem
        argv = ["predict", "--checkpoint", str(run), "--frames", str(frames), "--init", str(init),
                "--out", str(out), "--quiet"]
        if not checked:
            argv += ["--viz", str(out / "viz")]
        assert main(argv) == 0
        doc = json.loads((out / "track.json").read_text())
        rows = doc["frames"]
        assert [r["status"] for r in rows][:1] == ["init"] and len(rows) == n_frames
        tracked += sum(r["status"] == "tracked" for r in rows)
        for r, RT, sc in zip(rows[1:], track["pred_RTs"], track["pred_scales"], strict=True):
            Re, te, se = _srt(RT)
            size = np.asarray(r["size_m"])
            assert np.allclose(np.asarray(r["R"]), Re, atol=1e-4), seq.name
            assert np.allclose(np.asarray(r["t_m"]), te, atol=1e-5), seq.name
            assert np.allclose(size, se * sc, atol=1e-5), seq.name
        if not checked:
            assert len(list((out / "viz").glob("*.png"))) == n_frames
        checked += 1
    assert checked > 0 and tracked > 0  # the network moved the estimates it reproduced
    # masks are optional: with one per frame, only its pixels are cropped
    masked = tmp_path / "masked"
    written = nocs_scene_to_frames(scene, masked, masks=True)
    in_all = set.intersection(*({c for c, _ in v} for v in written.values()))
    init = tmp_path / "masked.json"  # instance 0: mask/<frame>_<class>.png
    init.write_text(json.dumps({"R": np.eye(3).tolist(), "t_m": [0.0, 0.0, 0.5],
                                "size_m": [0.1, 0.1, 0.1], "class_id": min(in_all)}))
    assert main(["predict", "--checkpoint", str(run), "--frames", str(masked), "--init",
                 str(init), "--out", str(tmp_path / "m"), "--quiet"]) == 0
    rows = json.loads((tmp_path / "m" / "track.json").read_text())["frames"]
    assert [r["masked"] for r in rows] == [True] * len(rows)
