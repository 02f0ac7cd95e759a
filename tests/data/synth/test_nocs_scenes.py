"""Synthetic NOCS data: category shape families, scenes/videos in the NOCS layout, read back by
the NOCS reader, geometry of the coord images, handle visibility, determinism, CLI."""

import argparse
import json
import os

import numpy as np
import pytest
from helpers import file_tree
from PIL import Image

from ssconv_jax.cli.errors import UsageError
from ssconv_jax.cli.synth import add_synth_parser
from ssconv_jax.data.readers.nocs import NOCS_CLASS_IDS, NOCS_CLASSES, NocsDataset, instance_points
from ssconv_jax.data.synth import render as rd
from ssconv_jax.data.synth.category_meshes import category_model, sample_category_model
from ssconv_jax.data.synth.nocs_scenes import (
    CameraPath,
    NocsScene,
    NocsSynthConfig,
    SceneObject,
    frame_rng,
    generate_nocs_dataset,
    make_scene,
    nocs_camera,
    render_nocs_frame,
    single_threaded_blas,
)

SIZE = (160, 120)
SEED = 5
FRAMES = 3
SUFFIXES = ("color.png", "depth.png", "mask.png", "coord.png", "meta.txt", "gt.json")
# png quantisation of a NOCS coordinate (half a step per axis), in units of the diagonal
COORD_Q = np.sqrt(3) * 0.5 / 255


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory):
    """1 train + 1 test video of 3 frames, clean depth (mm quantisation only), distractors."""
    root = tmp_path_factory.mktemp("nocs_clean")
    summary = generate_nocs_dataset(root, 1, 1, FRAMES, seed=SEED, image_size=SIZE,
                                    config=NocsSynthConfig.clean(max_distractors=2),
                                    progress=False)
    return root, summary


def _frames(root, split):
    sdir = os.path.join(root, "real", split, "scene_1")
    return [os.path.join(sdir, f"{f:04d}") for f in range(FRAMES)]


def _read(prefix):
    img = {s: np.array(Image.open(f"{prefix}_{s}.png")) for s in ("color", "depth", "mask", "coord")}
    meta = [line.split() for line in open(prefix + "_meta.txt").read().splitlines()]
    return img, [(int(a), int(b), c) for a, b, c in meta], json.load(open(prefix + "_gt.json"))


def test_layout_and_summary(clean_root):
    root, summary = clean_root
    for split in ("train", "test"):
        assert sorted(os.listdir(os.path.join(root, "real", split))) == ["scene_1"]
        names = sorted(os.listdir(os.path.join(root, "real", split, "scene_1")))
        assert names == sorted(f"{f:04d}_{s}" for f in range(FRAMES) for s in SUFFIXES)
    n_models = {"train": NocsSynthConfig().train_models, "test": NocsSynthConfig().test_models}
    for split, n in n_models.items():
        objs = sorted(os.listdir(os.path.join(root, "obj_models", f"real_{split}")))
        assert len(objs) == 6 * n and objs == sorted(m + ".obj" for m in summary["models"][split])
    assert not set(summary["models"]["train"]) & set(summary["models"]["test"])
    info = json.load(open(os.path.join(root, "synth_info.json")))
    assert info["seed"] == SEED and info["image_size"] == list(SIZE)
    assert info["frames"] == {"train": FRAMES, "test": FRAMES} and info["frames_per_second"] > 0
    assert info["config"]["max_distractors"] == 2
    # the written obj is the normalised mesh: centred, diagonal 1
    v = np.array([[float(x) for x in line.split()[1:4]] for line in
                  open(os.path.join(root, "obj_models", "real_test", objs[0]))
                  if line.startswith("v ")])
    np.testing.assert_allclose((v.max(0) + v.min(0)) / 2, 0, atol=1e-7)
    assert np.linalg.norm(v.max(0) - v.min(0)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("split", ["train", "test"])
def test_meta_gt_mask_consistent(clean_root, split):
    root, summary = clean_root
    cam = nocs_camera(*SIZE)
    classes_seen = set()
    for prefix in _frames(root, split):
        img, meta, gt = _read(prefix)
        classes_seen |= {m[1] for m in meta}
        assert img["color"].shape == (SIZE[1], SIZE[0], 3) and img["color"].dtype == np.uint8
        assert img["depth"].dtype == np.uint16 and img["mask"].dtype == np.uint8
        assert img["coord"].shape == (SIZE[1], SIZE[0], 3) and img["coord"].dtype == np.uint8
        ids = set(np.unique(img["mask"]).tolist()) - {255}
        assert ids == {i for i, _, _ in meta}  # every listed instance is visible, and only those
        annotated = [m for m in meta if m[1] > 0]
        assert gt["inst_ids"] == [m[0] for m in annotated]
        assert gt["class_ids"] == [m[1] for m in annotated]
        assert gt["model_names"] == [m[2] for m in annotated]
        assert all(name in summary["models"][split] for name in gt["model_names"])
        assert all(m[2].startswith("distractor") for m in meta if m[1] == 0)
        np.testing.assert_allclose(gt["intrinsics"], cam.K)
        assert gt["depth_unit_m"] == 0.001
        ups = []
        for c, name, sRT, scales, hv, vf in zip(
                gt["class_ids"], gt["model_names"], gt["RTs"], gt["scales"],
                gt["handle_visible"], gt["visib_fract"], strict=True):
            assert name.startswith(NOCS_CLASSES[c] + f"_{split}_")
            model = category_model(c, split, int(name.rsplit("_", 1)[1]), SEED)
            sRT = np.asarray(sRT)
            np.testing.assert_array_equal(sRT[3], [0, 0, 0, 1])
            s = np.linalg.norm(sRT[:3, 0])
            assert s == pytest.approx(model.scale, rel=1e-9)
            R = sRT[:3, :3] / s
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(R) == pytest.approx(1.0)
            np.testing.assert_allclose(scales, model.scales, atol=1e-12)
            assert np.linalg.norm(scales) == pytest.approx(1.0)
            assert 0 < vf <= 1.0
            if c != 6:
                assert hv is True
            ups.append(R[:, 1])
        # upright on the table: every model's y axis is the same camera-frame direction
        np.testing.assert_allclose(ups, np.broadcast_to(ups[0], np.shape(ups)), atol=1e-9)
    assert {0, 6} <= classes_seen  # this seed's scenes hold distractors and a mug


def _coords(img, inst_id):
    sel = img["mask"] == inst_id
    rgb = img["coord"][sel].astype(np.float64) / 255.0
    rgb[:, 2] = 1.0 - rgb[:, 2]
    return sel, rgb


@pytest.mark.parametrize("split", ["train", "test"])
def test_coord_maps_through_sRT_to_the_depth(clean_root, split):
    root, _ = clean_root
    K = nocs_camera(*SIZE).K
    n_checked = 0
    for prefix in _frames(root, split):
        img, meta, gt = _read(prefix)
        for inst_id, sRT, scales in zip(gt["inst_ids"], gt["RTs"], gt["scales"], strict=True):
            sel, nocs = _coords(img, inst_id)
            rows, cols = np.nonzero(sel)
            z = img["depth"][rows, cols] / 1000.0
            assert (z > 0).all()  # clean config: every object pixel has depth
            pts = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], 1)
            sRT = np.asarray(sRT)
            s = np.linalg.norm(sRT[:3, 0])
            mapped = (nocs - 0.5) @ sRT[:3, :3].T + sRT[:3, 3]
            ray = np.linalg.norm(pts / z[:, None], axis=1)
            err = np.linalg.norm(mapped - pts, axis=1)
            # coord quantisation + half a millimetre of depth quantisation along the ray
            assert (err <= s * COORD_Q + 0.0005 * ray + 1e-6).all(), err.max()
            # NOCS coordinates lie in the box given by the scales
            assert (np.abs(nocs - 0.5) <= np.asarray(scales) / 2 + 0.5 / 255 + 1e-9).all()
            n_checked += len(z)
        # pixels outside the objects are 0 in the coord png
        objects = np.isin(img["mask"], gt["inst_ids"])
        assert (img["coord"][~objects] == 0).all()
    assert n_checked > 500


@pytest.mark.parametrize("split", ["train", "test"])
def test_reader_round_trip(clean_root, split):
    root, _ = clean_root
    ds = NocsDataset(root, f"real/{split}")
    assert len(ds) == FRAMES and ds.scenes() == ["scene_1"]
    seq = ds.sequence("scene_1")
    for f, frame in enumerate(seq):
        assert frame.frame_id == f
        np.testing.assert_allclose(frame.K, nocs_camera(*SIZE).K)
        for k, inst_id in enumerate(frame.gt.inst_ids):
            p = instance_points(frame, int(inst_id))
            sRT = frame.gt.RTs[k]
            s = np.linalg.norm(sRT[:3, 0])
            mapped = p["nocs"].astype(np.float64) @ sRT[:3, :3].T + sRT[:3, 3]
            err = np.linalg.norm(mapped - p["points"], axis=1)
            assert err.max() <= s * COORD_Q + 0.0006 + 1e-5
    # re-rendering a frame gives the files (the writer loses nothing)
    cfg = NocsSynthConfig.clean(max_distractors=2)
    data = render_nocs_frame(make_scene(SEED, split, 0, cfg), 1, nocs_camera(*SIZE),
                             frame_rng(SEED, split, 0, 1), cfg)
    frame = seq[1]
    np.testing.assert_array_equal(frame.color, data.color)
    np.testing.assert_array_equal(frame.mask, data.mask)
    np.testing.assert_array_equal(np.round(frame.depth_m * 1000).astype(np.uint16), data.depth)


def test_occlusion_and_visib_fract():
    """visib_fract = visible / unoccluded pixels: an object behind another one loses pixels."""
    cfg = NocsSynthConfig.clean()
    scene = make_scene(SEED, "test", 0, cfg)
    cam = nocs_camera(*SIZE)
    full = {}
    for o in scene.objects:  # each object alone
        alone = NocsScene(scene.split, scene.index, [o], scene.table, scene.lighting, scene.path)
        d = render_nocs_frame(alone, 0, cam, frame_rng(0, "test", 0, 0), cfg)
        full[o.inst_id] = int((d.mask == o.inst_id).sum())
    d = render_nocs_frame(scene, 0, cam, frame_rng(0, "test", 0, 0), cfg)
    for inst_id, vf in zip(d.gt["inst_ids"], d.gt["visib_fract"], strict=True):
        assert vf == pytest.approx((d.mask == inst_id).sum() / full[inst_id])


def test_shape_families():
    rng = np.random.default_rng(0)
    # metric size ranges of the brief (the mug: body height; camera: body width)
    ranges = {1: (1, 0.15, 0.30), 2: (0, 0.12, 0.20), 3: (0, 0.08, 0.14), 4: (1, 0.10, 0.16),
              5: (0, 0.25, 0.40), 6: (2, 0.07, 0.10)}
    for c in NOCS_CLASS_IDS:
        a, b = category_model(c, "train", 0), category_model(c, "train", 1)
        t = category_model(c, "test", 0)
        assert a.class_id == c and a.class_name == NOCS_CLASSES[c]
        assert a.name == f"{NOCS_CLASSES[c]}_train_00" and t.name == f"{NOCS_CLASSES[c]}_test_00"
        assert category_model(c, "train", 0) is a  # cached
        for m in (a, b, t):
            assert np.linalg.norm(m.scales) == pytest.approx(1.0, abs=1e-12)
            np.testing.assert_allclose((m.vertices.max(0) + m.vertices.min(0)) / 2, 0, atol=1e-12)
            assert m.mesh.is_watertight and m.mesh.is_volume  # closed, outward (culling-safe)
            assert m.face_colors.shape == (len(m.faces), 3)
            assert m.handle_faces.any() == (c == 6)
        assert not np.allclose(a.scales, b.scales, atol=1e-3) or abs(a.scale - b.scale) > 1e-3
        assert not np.allclose(a.scales, t.scales, atol=1e-3) or abs(a.scale - t.scale) > 1e-3
        assert not np.array_equal(a.vertex_colors[:1], b.vertex_colors[:1])
        axis, lo, hi = ranges[c]
        for _ in range(5):
            m = sample_category_model(c, rng)
            ext = m.scales * m.scale
            if c == 6:  # the body's radius along z, its height along y
                assert 0.075 <= ext[1] <= 0.11 and 0.06 <= ext[2] <= 0.1
                assert ext[0] > ext[2]  # the handle sticks out towards +x
            else:
                assert lo - 1e-9 <= ext[axis] <= hi + 1e-9, (c, ext)
            if m.symmetric:  # the symmetry axis is the y axis: x and z extents equal
                assert ext[0] == pytest.approx(ext[2], rel=1e-9)
    mug = category_model(6, "train", 0)
    handle_v = mug.vertices[np.unique(mug.faces[mug.handle_faces])]
    assert handle_v[:, 0].min() > 0  # towards +x
    with pytest.raises(ValueError, match="class_id"):
        sample_category_model(7, rng)
    with pytest.raises(ValueError, match="split"):
        category_model(1, "val", 0)


def _single_mug_scene(yaw_deg: float) -> tuple:
    mug = category_model(6, "test", 1)
    geom = rd.Geometry(mug.metric_vertices, mug.faces, mug.face_colors)
    a = np.deg2rad(yaw_deg)
    R_w = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    obj = SceneObject(1, 6, mug.name, geom, R_w, np.array([0.0, -geom.vertices[:, 1].min(), 0.0]),
                      mug)
    # camera on the +z side, 15 degrees above the table, looking at the mug; no motion
    path = CameraPath(centre=np.array([0.0, 0.05, 0.0]), azimuth0=0.0, azimuth_step=0.0,
                      elevation0=np.deg2rad(15.0), distance0=0.45, amplitudes=np.zeros(6),
                      periods=np.ones(6), phases=np.zeros(6))
    return NocsScene("test", 0, [obj], np.full((12, 12, 3), 0.5, np.float32), rd.Lighting(), path)


def test_handle_visibility_flips():
    cam = nocs_camera(*SIZE)
    cfg = NocsSynthConfig.clean()
    out = {}
    for yaw in (-90.0, 0.0, 90.0):  # handle (+x) turned towards the camera (+z), sideways, away
        d = render_nocs_frame(_single_mug_scene(yaw), 0, cam, frame_rng(0, "test", 0, 0), cfg)
        assert d.gt["inst_ids"] == [1]
        out[yaw] = d.gt["handle_visible"][0]
    assert out == {-90.0: True, 0.0: True, 90.0: False}
    strict = NocsSynthConfig.clean(handle_min_fraction=1.0)  # the threshold is a fraction
    d = render_nocs_frame(_single_mug_scene(0.0), 0, cam, frame_rng(0, "test", 0, 0), strict)
    assert d.gt["handle_visible"] == [False]


def _relative_motion(RT_a, RT_b):
    """Rotation angle (degrees) and camera displacement (m) between two frames, from one static
    object's sRT in both."""
    Ra, Rb = (np.asarray(T)[:3, :3] / np.linalg.norm(np.asarray(T)[:3, 0]) for T in (RT_a, RT_b))
    ca = -Ra.T @ np.asarray(RT_a)[:3, 3]
    cb = -Rb.T @ np.asarray(RT_b)[:3, 3]
    cos = np.clip((np.trace(Rb @ Ra.T) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(cos)), np.linalg.norm(cb - ca)


def test_camera_motion_is_smooth(clean_root):
    root, _ = clean_root
    gts = [_read(p)[2] for p in _frames(root, "train")]
    for a, b in zip(gts[:-1], gts[1:], strict=True):
        common = set(a["inst_ids"]) & set(b["inst_ids"])
        assert common
        for inst in common:
            ang, dist = _relative_motion(a["RTs"][a["inst_ids"].index(inst)],
                                         b["RTs"][b["inst_ids"].index(inst)])
            assert 0.05 < ang < 3.0 and 0.001 < dist < 0.025
    # over long videos of many scenes too (poses only, nothing rendered)
    cfg = NocsSynthConfig()
    for index in range(5):
        path = make_scene(1, "train", index, cfg).path
        poses = [path.pose(f) for f in range(200)]
        for (Ra, ca), (Rb, cb) in zip(poses[:-1], poses[1:], strict=True):
            ang = np.degrees(np.arccos(np.clip((np.trace(Rb @ Ra.T) - 1) / 2, -1, 1)))
            assert ang < 3.0 and np.linalg.norm(cb - ca) < 0.025
            assert cb[1] > 0.1  # above the table


def test_scene_layout():
    cfg = NocsSynthConfig()
    for index in range(6):
        scene = make_scene(2, "train", index, cfg)
        classes = [o.class_id for o in scene.objects if o.class_id > 0]
        assert 3 <= len(classes) <= 6 and len(set(classes)) == len(classes)
        assert len(scene.objects) - len(classes) <= cfg.max_distractors
        assert [o.inst_id for o in scene.objects] == list(range(1, len(scene.objects) + 1))
        foot = []
        for o in scene.objects:
            v = o.geometry.vertices @ o.R_w.T + o.t_w
            assert v[:, 1].min() == pytest.approx(0.0, abs=1e-9)  # standing on the table
            foot.append((o.t_w[[0, 2]], np.linalg.norm(v[:, [0, 2]] - o.t_w[[0, 2]], axis=1).max()))
        for i in range(len(foot)):
            for j in range(i):
                assert np.linalg.norm(foot[i][0] - foot[j][0]) >= foot[i][1] + foot[j][1]
    assert make_scene(2, "test", 0, cfg).objects[0].name.split("_")[1] == "test"


def test_deterministic(tmp_path):
    kw = dict(n_train_scenes=1, n_test_scenes=1, frames_per_scene=2, image_size=(96, 72),
              progress=False)
    generate_nocs_dataset(tmp_path / "a", seed=3, **kw)
    generate_nocs_dataset(tmp_path / "b", seed=3, **kw)
    generate_nocs_dataset(tmp_path / "c", seed=4, **kw)
    a, b, c = file_tree(tmp_path / "a"), file_tree(tmp_path / "b"), file_tree(tmp_path / "c")
    info_a, info_b = json.loads(a.pop("synth_info.json")), json.loads(b.pop("synth_info.json"))
    assert a == b
    assert info_a["config"] == info_b["config"] and info_a["models"] == info_b["models"]
    c.pop("synth_info.json")
    assert a.keys() == c.keys()
    assert a["real/train/scene_1/0000_depth.png"] != c["real/train/scene_1/0000_depth.png"]
    assert a["obj_models/real_train/mug_train_00.obj"] != c["obj_models/real_train/mug_train_00.obj"]


@pytest.mark.slow
def test_workers_do_not_change_results(tmp_path):
    kw = dict(n_train_scenes=2, n_test_scenes=1, frames_per_scene=12, image_size=(96, 72),
              progress=False, seed=1)
    generate_nocs_dataset(tmp_path / "a", workers=1, **kw)
    generate_nocs_dataset(tmp_path / "b", workers=2, **kw)
    a, b = file_tree(tmp_path / "a"), file_tree(tmp_path / "b")
    a.pop("synth_info.json"), b.pop("synth_info.json")
    assert a == b


def test_single_threaded_blas_env_is_restored(monkeypatch):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    with single_threaded_blas():
        assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
        assert os.environ["OMP_NUM_THREADS"] == "3"  # the user's choice is kept
    assert "OPENBLAS_NUM_THREADS" not in os.environ and os.environ["OMP_NUM_THREADS"] == "3"


def test_bad_arguments(tmp_path):
    ok = dict(n_train_scenes=1, n_test_scenes=0, frames_per_scene=1, progress=False)
    for bad, match in ((dict(n_train_scenes=-1), "n_train_scenes"),
                       (dict(n_test_scenes=1.5), "n_test_scenes"),
                       (dict(frames_per_scene=0), "frames_per_scene"),
                       (dict(workers=0), "workers"),
                       (dict(seed=-1), "seed"),
                       (dict(config={"n_objects": (3, 6)}), "config"),
                       (dict(config=NocsSynthConfig(n_objects=(0, 3))), "n_objects"),
                       (dict(config=NocsSynthConfig(n_objects=(4, 3))), "n_objects"),
                       (dict(config=NocsSynthConfig(elevation_deg=(-5.0, 30.0))), "elevation"),
                       (dict(config=NocsSynthConfig(train_models=0)), "train_models"),
                       (dict(image_size=(0, 48)), "image_size"),
                       (dict(backend="optix"), "backend")):
        with pytest.raises(ValueError, match=match):
            generate_nocs_dataset(tmp_path / "x", **{**ok, **bad})
    assert not os.path.exists(tmp_path / "x")  # checked before anything is written


def test_cli_nocs(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_synth_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["synth", str(tmp_path / "ds"), "--layout", "nocs",
                              "--train-scenes", "1", "--test-scenes", "0", "--frames", "2",
                              "--width", "64", "--height", "48", "--quiet", "--seed", "2"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and json.loads(out.splitlines()[0])["frames"] == {"train": 2, "test": 0}
    assert len(NocsDataset(tmp_path / "ds", "real/train")) == 2
    assert not os.path.exists(tmp_path / "ds" / "real" / "test" / "scene_1")
    args = parser.parse_args(["synth", str(tmp_path / "e"), "--layout", "nocs", "--n-train", "3"])
    with pytest.raises(UsageError, match="--n-train"):
        args.func(args)
    args = parser.parse_args(["synth", str(tmp_path / "e"), "--frames", "3"])  # bop is the default
    with pytest.raises(UsageError, match="--frames"):
        args.func(args)
