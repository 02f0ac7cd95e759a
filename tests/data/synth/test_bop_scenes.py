"""Synthetic dataset: BOP layout written exactly, read back identically, deterministic."""

import argparse
import json
import os

import numpy as np
import pytest
from conftest import SYNTH_OBJECTS, SYNTH_SEED, SYNTH_SIZE
from helpers import file_tree

from ssconv_jax.cli.synth import add_synth_parser
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.data.sample import depth_to_points, read_png
from ssconv_jax.data.synth import render as rd
from ssconv_jax.data.synth.bop_scenes import frame_rng, generate_bop_dataset, render_frame

N = {"train": 3, "test": 2}


def test_layout(synth_root):
    root = str(synth_root)
    cam = json.load(open(os.path.join(root, "camera.json")))
    assert set(cam) == {"cx", "cy", "depth_scale", "fx", "fy", "height", "width"}
    assert (cam["width"], cam["height"]) == SYNTH_SIZE
    info = json.load(open(os.path.join(root, "models", "models_info.json")))
    assert sorted(info) == sorted(str(o) for o in SYNTH_OBJECTS)
    for o in SYNTH_OBJECTS:
        assert os.path.isfile(os.path.join(root, "models", f"obj_{o:06d}.ply"))
    for split, n in N.items():
        for o in SYNTH_OBJECTS:
            sdir = os.path.join(root, split, f"{o:06d}")
            gt = json.load(open(os.path.join(sdir, "scene_gt.json")))
            cams = json.load(open(os.path.join(sdir, "scene_camera.json")))
            gti = json.load(open(os.path.join(sdir, "scene_gt_info.json")))
            assert list(gt) == [str(i) for i in range(n)] == list(cams) == list(gti)
            for im in range(n):
                for sub in ("rgb", "depth"):
                    assert os.path.isfile(os.path.join(sdir, sub, f"{im:06d}.png"))
                for sub in ("mask", "mask_visib"):
                    assert os.path.isfile(os.path.join(sdir, sub, f"{im:06d}_000000.png"))
                (ann,) = gt[str(im)]
                assert len(ann["cam_R_m2c"]) == 9 and len(ann["cam_t_m2c"]) == 3
                assert ann["obj_id"] == o
                assert 600 <= ann["cam_t_m2c"][2] <= 1200  # mm
                assert len(cams[str(im)]["cam_K"]) == 9
                vis = read_png(os.path.join(sdir, "mask_visib", f"{im:06d}_000000.png"), "mask")
                full = read_png(os.path.join(sdir, "mask", f"{im:06d}_000000.png"), "mask")
                depth = read_png(os.path.join(sdir, "depth", f"{im:06d}.png"), "depth")
                e = gti[str(im)][0]
                assert e["px_count_visib"] == vis.sum()
                assert e["px_count_all"] == full.sum()
                assert e["px_count_valid"] == (full & (depth > 0)).sum()
                ys, xs = np.nonzero(vis)
                assert e["bbox_visib"] == [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1]
                assert e["visib_fract"] == pytest.approx(vis.sum() / full.sum())


@pytest.mark.parametrize("split", ["train", "test"])
def test_round_trip(synth_root, split):
    ds = BopDataset(synth_root, split)
    assert len(ds) == N[split] * len(SYNTH_OBJECTS)
    cam = rd.Camera.linemod(*SYNTH_SIZE)
    for s in ds:
        frame = render_frame(s.obj_id, cam, frame_rng(SYNTH_SEED, split, s.obj_id, s.im_id),
                             backend="numpy")
        np.testing.assert_allclose(s.K, cam.K, rtol=1e-6)
        np.testing.assert_allclose(s.R, frame.R[0], atol=1e-7)
        np.testing.assert_allclose(s.t, frame.t[0], atol=1e-7)
        pts, pix = depth_to_points(frame.depth, cam.K, 1.0, frame.masks_visib[0])
        np.testing.assert_array_equal(s.points, pts)
        np.testing.assert_array_equal(s.pixels, pix)
        np.testing.assert_array_equal(s.rgb, frame.rgb[pix[:, 0], pix[:, 1]] / np.float32(255))
        # the stored images are the rendered ones
        fr = ds.read_frame(s.scene_id, s.im_id)
        np.testing.assert_array_equal(fr["depth"], frame.depth)
        np.testing.assert_array_equal(fr["rgb"], frame.rgb)
        np.testing.assert_array_equal(fr["masks"][0], frame.masks[0])
        np.testing.assert_array_equal(fr["masks_visib"][0], frame.masks_visib[0])
        # points lie within the object's extent around t (up to sensor noise)
        dist = np.linalg.norm(s.points - s.t, axis=1)
        assert np.quantile(dist, 0.95) < s.diameter / 2 + 0.01
        assert s.symmetric == (s.obj_id in (2, 5))


def test_train_and_test_disjoint(synth_root):
    poses = {}
    for split in ("train", "test"):
        ds = BopDataset(synth_root, split)
        poses[split] = [(a.obj_id, a.R, a.t) for a in ds.index]
    for o, R, t in poses["test"]:
        for o2, R2, t2 in poses["train"]:
            if o == o2:
                assert np.abs(R - R2).max() > 1e-3 or np.abs(t - t2).max() > 1e-3


def test_deterministic_per_seed(tmp_path):
    kw = dict(n_train=1, n_test=1, objects=[8], image_size=(96, 72), progress=False,
              backend="numpy")
    generate_bop_dataset(tmp_path / "a", seed=1, **kw)
    generate_bop_dataset(tmp_path / "b", seed=1, **kw)
    generate_bop_dataset(tmp_path / "c", seed=2, **kw)
    a, b, c = file_tree(tmp_path / "a"), file_tree(tmp_path / "b"), file_tree(tmp_path / "c")
    assert a == b
    assert a.keys() == c.keys()
    assert a["test/000008/depth/000000.png"] != c["test/000008/depth/000000.png"]


def test_cli_synth(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_synth_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["synth", str(tmp_path / "ds"), "--n-train", "1", "--n-test", "0",
                              "--objects", "2,3", "--width", "64", "--height", "48",
                              "--quiet", "--backend", "numpy", "--clean"])
    assert args.func(args) == 0
    assert "frames/s" in capsys.readouterr().out
    ds = BopDataset(tmp_path / "ds", "train")
    assert sorted(a.obj_id for a in ds.index) == [2, 3]
    assert not os.path.exists(tmp_path / "ds" / "test")


def test_generate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="obj_id"):
        generate_bop_dataset(tmp_path, 1, 1, objects=[42], progress=False)
    with pytest.raises(ValueError, match="n_train"):
        generate_bop_dataset(tmp_path, -1, 1, progress=False)


@pytest.mark.slow
def test_workers_do_not_change_results(tmp_path):
    kw = dict(n_train=2, n_test=0, objects=[1, 4], image_size=(96, 72), progress=False,
              backend="numpy", seed=3)
    generate_bop_dataset(tmp_path / "a", workers=1, **kw)
    generate_bop_dataset(tmp_path / "b", workers=2, **kw)
    assert file_tree(tmp_path / "a") == file_tree(tmp_path / "b")


def test_top_level_cli_registers_synth():
    pytest.importorskip("ssconv_jax.pipelines.selftest")  # the top-level CLI also needs the self-test
    from ssconv_jax.cli import build_parser

    args = build_parser().parse_args(["synth", "out", "--n-train", "2"])
    assert args.func.__name__ == "run_synth" and args.n_train == 2
