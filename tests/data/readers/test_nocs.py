"""NOCS reader on hand-written fixtures of both layouts (ours with ``_gt.json``, and a published
CAMERA-style frame with a 3-channel depth), the pickle opt-in, Umeyama, and errors."""

import json
import os
import pickle

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.nocs import (
    CAMERA_INTRINSICS,
    NOCS_CLASS_IDS,
    NOCS_CLASSES,
    NocsDataset,
    decode_coord,
    encode_coord,
    instance_points,
    is_nocs_symmetric,
    load_published_gts,
    read_frame,
    umeyama_similarity,
)
from ssconv_jax.data.sample import EmptySampleError

W, H = 64, 48
K = np.array([[60.0, 0.0, 31.5], [0.0, 61.0, 23.5], [0.0, 0.0, 1.0]])
SCENES = ("scene_2", "scene_10")  # numeric order: scene_2 before scene_10
# rectangles (row0, row1, col0, col1) per inst id; 3 is a distractor (class 0)
RECTS = {1: (5, 15, 5, 20), 2: (20, 40, 30, 60), 3: (40, 48, 0, 10)}
META = [(1, 1, "bottle_a"), (2, 6, "mug_b"), (3, 0, "table_c")]


def rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    x = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * x + (1 - np.cos(a)) * x @ x


def png(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(arr).save(path)


def plane_depth_mm(frame):
    return 800 + 10 * frame


def back_project(rows, cols, z):
    return np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], 1)


def write_frame(prefix, scene_no, frame):
    """One frame of our layout; returns what was written (for the checks)."""
    color = np.zeros((H, W, 3), np.uint8)
    color[..., 0] = np.arange(W, dtype=np.uint8)[None]
    color[..., 1] = np.arange(H, dtype=np.uint8)[:, None]
    color[..., 2] = 10 * scene_no + frame
    depth = np.full((H, W), plane_depth_mm(frame), np.uint16)
    depth[5:8, 5:10] = 0  # missing depth inside instance 1
    mask = np.full((H, W), 255, np.uint8)
    for inst, (r0, r1, c0, c1) in RECTS.items():
        mask[r0:r1, c0:c1] = inst
    # NOCS of the mug consistent with the depth under a known sRT: nocs = R^T (p - t) / s + 0.5
    r0, r1, c0, c1 = RECTS[2]
    rows, cols = (g.ravel() for g in np.mgrid[r0:r1, c0:c1])
    p = back_project(rows, cols, np.full(len(rows), plane_depth_mm(frame) / 1000.0))
    R = rot([1.0, 2.0, 0.5], 30.0 + 5 * frame)
    t = p.mean(0) + np.array([0.0, 0.0, 0.01])
    s = 2.5 * np.linalg.norm(p - t, axis=1).max()
    nocs = np.zeros((H, W, 3))
    nocs[rows, cols] = (p - t) @ R / s + 0.5
    coord = encode_coord(nocs)
    coord[mask == 255] = 0
    sRT = np.eye(4)
    sRT[:3, :3], sRT[:3, 3] = s * R, t
    png(prefix + "_color.png", color)
    png(prefix + "_depth.png", depth)
    png(prefix + "_mask.png", mask)
    png(prefix + "_coord.png", coord)
    with open(prefix + "_meta.txt", "w") as fh:
        fh.write("".join(f"{i} {c} {m}\n" for i, c, m in META))
    RT1 = np.eye(4)
    RT1[:3, :3], RT1[:3, 3] = 0.2 * rot([0, 1, 0], 10.0), [-0.1, -0.05, 0.8]
    gt = {"inst_ids": [1, 2], "class_ids": [1, 6], "model_names": ["bottle_a", "mug_b"],
          "RTs": [RT1.tolist(), sRT.tolist()], "scales": [[0.3, 0.9, 0.3], [0.6, 0.5, 0.6]],
          "handle_visible": [True, frame == 0], "visib_fract": [1.0, 0.75],
          "intrinsics": K.tolist(), "depth_unit_m": 0.001}
    with open(prefix + "_gt.json", "w") as fh:
        json.dump(gt, fh)
    return {"color": color, "depth": depth, "mask": mask, "coord": coord, "gt": gt}


@pytest.fixture
def nocs_root(tmp_path):
    written = {}
    for scene in SCENES:
        for frame in (0, 1):
            prefix = str(tmp_path / "real" / "test" / scene / f"{frame:04d}")
            written[prefix] = write_frame(prefix, int(scene.split("_")[1]), frame)
    return tmp_path, written


def test_dataset_index_scenes_and_sequences(nocs_root):
    root, _ = nocs_root
    ds = NocsDataset(root, "real/test")
    assert len(ds) == 4
    assert ds.scenes() == ["scene_2", "scene_10"]
    seq = ds.sequence("scene_10")
    assert len(seq) == 2
    assert [f.frame_id for f in seq] == [0, 1]
    assert all(f.scene == "scene_10" for f in seq)
    assert [os.path.basename(p) for p in seq.prefixes] == ["0000", "0001"]
    assert [(f.scene, f.frame_id) for f in ds] == [("scene_2", 0), ("scene_2", 1),
                                                   ("scene_10", 0), ("scene_10", 1)]
    assert len(NocsDataset(root, "real/test", scenes=["scene_10"])) == 2
    with pytest.raises(KeyError, match="scene_3"):
        ds.sequence("scene_3")
    assert NOCS_CLASSES[6] == "mug"


def test_read_frame_round_trip(nocs_root):
    root, written = nocs_root
    prefix = str(root / "real" / "test" / "scene_2" / "0001")
    w = written[prefix]
    f = read_frame(prefix)
    np.testing.assert_array_equal(f.color, w["color"])
    assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (H, W)
    np.testing.assert_allclose(f.depth_m, w["depth"] / 1000.0, rtol=1e-6)
    assert f.depth_m[6, 6] == 0.0
    np.testing.assert_array_equal(f.mask, w["mask"])
    assert f.coord.dtype == np.float32 and f.coord.shape == (H, W, 3)
    c = w["coord"].astype(np.float64) / 255.0
    np.testing.assert_allclose(f.coord[..., :2], c[..., :2], atol=1e-7)
    np.testing.assert_allclose(f.coord[..., 2], 1.0 - c[..., 2], atol=1e-7)  # z flipped back
    assert [(i.inst_id, i.class_id, i.model_name, i.synset) for i in f.instances] == \
        [(i, c, m, None) for i, c, m in META]
    np.testing.assert_allclose(f.K, K)  # from _gt.json, not the published real intrinsics
    g = f.gt
    assert g.inst_ids.tolist() == [1, 2] and g.class_ids.tolist() == [1, 6]
    assert g.model_names == ("bottle_a", "mug_b")
    np.testing.assert_allclose(g.RTs, np.array(w["gt"]["RTs"]))
    np.testing.assert_allclose(g.scales, w["gt"]["scales"])
    assert g.handle_visible.tolist() == [True, False]
    assert g.visib_fract.tolist() == [1.0, 0.75] and g.depth_unit_m == 0.001


def test_instance_points(nocs_root):
    root, _ = nocs_root
    f = read_frame(str(root / "real" / "test" / "scene_10" / "0000"))
    r0, r1, c0, c1 = RECTS[1]
    rows, cols = np.mgrid[r0:r1, c0:c1]
    keep = ~((rows >= 5) & (rows < 8) & (cols >= 5) & (cols < 10))  # missing depth
    rows, cols = rows[keep], cols[keep]
    n_valid = (r1 - r0) * (c1 - c0) - 15
    d = instance_points(f, 1)
    assert d["n_pixels"] == n_valid == len(rows)
    expected = back_project(rows, cols, np.full(len(rows), 0.8))
    np.testing.assert_allclose(d["points"], expected, rtol=1e-6)
    assert d["points"].dtype == np.float32 and d["colors"].dtype == np.float32
    np.testing.assert_allclose(d["colors"][:, 0], cols / 255.0, rtol=1e-6)
    np.testing.assert_allclose(d["colors"][:, 2], 100 / 255.0, rtol=1e-6)
    np.testing.assert_array_equal(d["pixels"], np.stack([rows, cols], 1))
    np.testing.assert_allclose(d["nocs"], f.coord[rows, cols] - 0.5)
    # fewer pixels than asked: every pixel once, then draws with replacement
    big = instance_points(f, 1, n_points=400, rng=np.random.default_rng(0))
    assert big["points"].shape == (400, 3) and big["n_pixels"] == n_valid
    assert len(np.unique(big["pixels"][:n_valid], axis=0)) == n_valid
    assert len(np.unique(big["pixels"], axis=0)) == n_valid
    small = instance_points(f, 1, n_points=50, rng=np.random.default_rng(1))
    assert len(np.unique(small["pixels"], axis=0)) == 50
    with pytest.raises(ValueError, match="rng"):
        instance_points(f, 1, n_points=50)
    with pytest.raises(ValueError, match="inst_id: 7"):
        instance_points(f, 7)


def test_instance_without_valid_depth_raises(nocs_root):
    root, written = nocs_root
    prefix = str(root / "real" / "test" / "scene_2" / "0000")
    depth = written[prefix]["depth"].copy()
    r0, r1, c0, c1 = RECTS[2]
    depth[r0:r1, c0:c1] = 0
    png(prefix + "_depth.png", depth)
    f = read_frame(prefix)
    with pytest.raises(EmptySampleError, match="instance 2 has no pixel with valid depth"):
        instance_points(f, 2)
    assert instance_points(f, 1)["n_pixels"] > 0


def test_umeyama_known_transform():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    R, s, t = rot([0.3, -1.0, 2.0], 123.0), 0.37, np.array([0.1, -0.2, 0.9])
    sRT = umeyama_similarity(src, s * src @ R.T + t)
    np.testing.assert_allclose(sRT[:3, :3], s * R, atol=1e-12)
    np.testing.assert_allclose(sRT[:3, 3], t, atol=1e-12)
    np.testing.assert_allclose(sRT[3], [0, 0, 0, 1])
    # a reflection in the data is not returned as a rotation
    refl = umeyama_similarity(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(refl[:3, :3]) > 0
    with pytest.raises(ValueError, match="degenerate"):
        umeyama_similarity(np.outer(np.arange(5.0), [1, 2, 3]), np.zeros((5, 3)))


def test_umeyama_recovers_pose_from_coord_and_depth(nocs_root):
    """End to end: decoded coord (z flip) + back-projected depth give back the written sRT."""
    root, written = nocs_root
    prefix = str(root / "real" / "test" / "scene_2" / "0001")
    f = read_frame(prefix)
    d = instance_points(f, 2)
    sRT = umeyama_similarity(d["nocs"], d["points"])
    gt = f.gt.RTs[1]
    s_gt, s = np.linalg.norm(gt[:3, 0]), np.linalg.norm(sRT[:3, 0])
    # coord quantisation (1/255 of the diagonal) bounds the accuracy
    assert abs(s - s_gt) / s_gt < 0.01
    np.testing.assert_allclose(sRT[:3, 3], gt[:3, 3], atol=2e-3)
    cos = (np.trace(sRT[:3, :3].T @ gt[:3, :3]) / (s * s_gt) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1.0


def test_published_camera_frame_three_channel_depth(tmp_path):
    prefix = str(tmp_path / "camera" / "val" / "00000" / "0000")
    depth_mm = np.full((H, W), 1234, np.uint16)
    depth_mm[:, :3] = 0
    depth_mm[10, 10] = 65535
    enc = np.zeros((H, W, 3), np.uint8)
    enc[..., 0] = depth_mm & 255  # R = low byte
    enc[..., 1] = depth_mm >> 8  # G = high byte
    enc[..., 2] = 77  # B ignored
    png(prefix + "_depth.png", enc)
    png(prefix + "_color.png", np.full((H, W, 3), 9, np.uint8))
    mask = np.full((H, W), 255, np.uint8)
    mask[20:30, 20:30] = 4
    png(prefix + "_mask.png", np.repeat(mask[..., None], 3, axis=2))  # 3-channel mask
    with open(prefix + "_meta.txt", "w") as fh:
        fh.write("4 3 02942699 1ab3abb5c090d9b68e940c4e64a94e1e\n\n")
    ds = NocsDataset(tmp_path, "camera/val")
    assert len(ds) == 1 and ds.scenes() == ["00000"]
    f = ds[0]
    np.testing.assert_array_equal(f.depth_m, depth_mm.astype(np.float32) * np.float32(0.001))
    assert f.coord is None and f.gt is None
    np.testing.assert_allclose(f.K, CAMERA_INTRINSICS)
    np.testing.assert_array_equal(f.mask, mask)
    inst = f.instance(4)
    assert (inst.class_id, inst.synset, inst.model_name) == \
        (3, "02942699", "1ab3abb5c090d9b68e940c4e64a94e1e")
    d = instance_points(f, 4)
    assert d["nocs"] is None and d["n_pixels"] == 100
    np.testing.assert_allclose(d["points"][:, 2], 1.234, rtol=1e-6)


def test_coord_codec():
    rng = np.random.default_rng(0)
    nocs = rng.uniform(size=(4, 5, 3))
    back = decode_coord(encode_coord(nocs))
    np.testing.assert_allclose(back, nocs, atol=0.5 / 255 + 1e-7)
    raw = np.array([[[255, 0, 255]]], np.uint8)
    np.testing.assert_allclose(decode_coord(raw), [[[1.0, 0.0, 0.0]]])


def test_published_gts_need_explicit_opt_in(tmp_path):
    folder = tmp_path / "gts" / "real_test"
    folder.mkdir(parents=True)
    entries = [{"gt_class_ids": np.array([1, 6]), "image_path": f"data/real/test/scene_1/{i:04d}"}
               for i in (1, 0)]
    for i, e in enumerate(entries):
        with open(folder / f"results_real_test_scene_1_{1 - i:04d}.pkl", "wb") as fh:
            pickle.dump(e, fh)
    for bad in (False, "yes", 1):
        with pytest.raises(ValueError, match="arbitrary code"):
            load_published_gts(tmp_path, "real_test", allow_pickle=bad)
    out = load_published_gts(tmp_path, "real_test", allow_pickle=True)
    assert [d["image_path"][-4:] for d in out] == ["0000", "0001"]  # sorted by file name
    np.testing.assert_array_equal(out[0]["gt_class_ids"], [1, 6])
    with pytest.raises(DatasetFormatError, match="no results_"):
        load_published_gts(tmp_path, "val", allow_pickle=True)
    with pytest.raises(ValueError, match="split"):
        load_published_gts(tmp_path, "test", allow_pickle=True)


def test_errors(nocs_root, tmp_path):
    root, written = nocs_root
    with pytest.raises(ValueError, match="subset"):
        NocsDataset(root, "real/val")
    with pytest.raises(DatasetFormatError, match="subset folder not found"):
        NocsDataset(root, "camera/train")
    with pytest.raises(DatasetFormatError, match="scene_7"):
        NocsDataset(root, "real/test", scenes=["scene_7"])
    prefix = str(root / "real" / "test" / "scene_2" / "0000")
    os.remove(prefix + "_depth.png")
    with pytest.raises(DatasetFormatError, match="0000_depth.png: depth image not found"):
        read_frame(prefix)
    prefix = str(root / "real" / "test" / "scene_2" / "0001")
    mask = written[prefix]["mask"].copy()
    mask[0, 0] = 9
    png(prefix + "_mask.png", mask)
    with pytest.raises(DatasetFormatError, match=r"instance ids \[9\] are not in"):
        read_frame(prefix)
    prefix = str(root / "real" / "test" / "scene_10" / "0000")
    os.remove(prefix + "_meta.txt")
    with pytest.raises(DatasetFormatError, match="meta file not found"):
        read_frame(prefix)
    prefix = str(root / "real" / "test" / "scene_10" / "0001")
    gt = dict(written[prefix]["gt"], class_ids=[1, 2])
    with open(prefix + "_gt.json", "w") as fh:
        json.dump(gt, fh)
    with pytest.raises(DatasetFormatError, match="instance 2: class/model"):
        read_frame(prefix)
    with open(prefix + "_gt.json", "w") as fh:
        json.dump(dict(gt, scales=[[1, 1, 1]]), fh)
    with pytest.raises(DatasetFormatError, match="scales: expected a list of 2"):
        read_frame(prefix)
    with open(prefix + "_meta.txt", "w") as fh:
        fh.write("1 bottle bottle_a\n")
    with pytest.raises(DatasetFormatError, match="line 1: inst_id and class_id must be integers"):
        read_frame(prefix)
    # no intrinsics anywhere: a frame outside real/ or camera/ without _gt.json
    other = tmp_path / "elsewhere" / "a" / "b"
    other.mkdir(parents=True)
    src = str(root / "real" / "test" / "scene_2" / "0001")
    dst = str(other / "0001")
    for suffix in ("_color.png", "_depth.png", "_coord.png", "_meta.txt"):
        with open(src + suffix, "rb") as a, open(dst + suffix, "wb") as b:
            b.write(a.read())
    png(dst + "_mask.png", written[src]["mask"])
    with pytest.raises(ValueError, match="intrinsics"):
        read_frame(dst)
    np.testing.assert_allclose(read_frame(dst, source="camera").K, CAMERA_INTRINSICS)
    np.testing.assert_allclose(read_frame(dst, intrinsics=K).K, K)


def test_wrong_images_are_named(nocs_root):
    root, written = nocs_root
    prefix = str(root / "real" / "test" / "scene_2" / "0000")
    png(prefix + "_color.png", written[prefix]["color"][:-3])  # the colour image is the odd one
    with pytest.raises(DatasetFormatError, match=r"0000_color.png: color image size"):
        read_frame(prefix)
    prefix = str(root / "real" / "test" / "scene_2" / "0001")
    png(prefix + "_depth.png", (written[prefix]["depth"] // 256).astype(np.uint8))
    with pytest.raises(DatasetFormatError, match=r"0001_depth.png: 8-bit single-channel depth"):
        read_frame(prefix)
    prefix = str(root / "real" / "test" / "scene_10" / "0000")
    with open(prefix + "_gt.json", "w") as fh:
        json.dump(dict(written[prefix]["gt"], intrinsics=[[0, 0, 40], [0, 500, 30], [0, 0, 1]]), fh)
    with pytest.raises(DatasetFormatError, match=r"0000_gt.json: intrinsics: fx must be"):
        read_frame(prefix)


def test_class_table_and_symmetry_rule():
    assert NOCS_CLASS_IDS == tuple(range(1, len(NOCS_CLASSES)))  # every class but background
    symmetric = {NOCS_CLASSES[c] for c in NOCS_CLASS_IDS if is_nocs_symmetric(c)}
    assert symmetric == {"bottle", "bowl", "can"}
    mug = NOCS_CLASSES.index("mug")
    assert not is_nocs_symmetric(mug) and not is_nocs_symmetric(mug, handle_visible=True)
    assert is_nocs_symmetric(mug, handle_visible=False)  # a mug without visible handle
    # the handle flag concerns the mug only
    for c in NOCS_CLASS_IDS:
        if c != mug:
            assert is_nocs_symmetric(c, handle_visible=False) == is_nocs_symmetric(c)
    assert is_nocs_symmetric(np.int64(1))  # numpy ids from arrays
