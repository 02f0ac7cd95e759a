"""Inputs of the predict command (clouds from files and RGB-D, pose JSON) and the BOP reader on a
dataset written by an independent tool chain (tests/foreign_bop.py)."""

import json
import os

import numpy as np
import pytest
import trimesh
from foreign_bop import (
    EXTENTS_MM,
    FACE_COLOURS,
    OBJ_BOX,
    OBJ_CUBE,
    distance_to_box_surface_mm,
    write_cube_bop_dataset,
)
from PIL import Image

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.io.inputs import (
    cloud_from_rgbd,
    load_cloud,
    read_pose_json,
    write_pose_json,
)
from ssconv_jax.data.readers.bop import BopDataset

RNG = np.random.default_rng(3)
PTS = RNG.uniform(-0.2, 0.2, size=(50, 3)).astype(np.float32) + np.float32([0, 0, 0.6])
RGB8 = RNG.integers(0, 256, size=(50, 3)).astype(np.uint8)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    return write_cube_bop_dataset(tmp_path_factory.mktemp("foreign") / "cubes", n_images=3)


@pytest.fixture(scope="module")
def foreign_mm10(tmp_path_factory):
    return write_cube_bop_dataset(tmp_path_factory.mktemp("foreign01") / "cubes", n_images=3,
                                  depth_scale=0.1)


# ---------------------------------------------------------------------------------------------
# the foreign BOP dataset through BopDataset


def test_bop_reader_on_foreign_dataset(foreign):
    ds = BopDataset(foreign.root, "test")
    assert len(ds) == len(foreign.gt) == 6
    for s, g in zip(ds, foreign.gt, strict=True):
        assert (s.scene_id, s.im_id, s.gt_id, s.obj_id) == (1, g["im_id"], g["gt_id"], g["obj_id"])
        np.testing.assert_allclose(s.R, g["R"], atol=1e-7)
        np.testing.assert_allclose(s.t, g["t_m"], atol=1e-7)
        np.testing.assert_allclose(s.K, foreign.K, rtol=1e-6)
        obj = foreign.objects[s.obj_id]
        assert s.symmetric == obj["symmetric"] == (s.obj_id == OBJ_CUBE)
        assert s.diameter == pytest.approx(obj["diameter_mm"] / 1000.0)
        np.testing.assert_allclose(s.model_points, obj["vertices_mm"] / 1000.0, atol=1e-7)
        d = distance_to_box_surface_mm(s.points, g["R"], g["t_m"] * 1000, EXTENTS_MM[s.obj_id])
        assert d.max() < 1.0  # depth rounded to 1 mm
        colours = {tuple(c) for c in FACE_COLOURS[s.obj_id]}
        assert {tuple(c) for c in np.round(s.rgb * 255).astype(int)} <= colours
    # the occluded cube of image 1: mask_visib is smaller than mask, min_visib_fract drops it
    full = BopDataset(foreign.root, "test", mask="full")
    assert len(full[2].points) > 1.5 * len(ds[2].points)
    assert len(BopDataset(foreign.root, "test", min_visib_fract=0.6)) == 5


def test_depth_scale_variant_gives_the_same_clouds(foreign, foreign_mm10):
    a, b = BopDataset(foreign.root, "test"), BopDataset(foreign_mm10.root, "test")
    assert len(a) == len(b)
    differs = []
    for sa, sb in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa.pixels, sb.pixels)
        dz = np.abs(sa.points[:, 2] - sb.points[:, 2])
        assert dz.max() <= 0.55e-3  # 0.5 mm (scale 1) + 0.05 mm (scale 0.1) rounding
        ratio_a, ratio_b = sa.points[:, :2] / sa.points[:, 2:], sb.points[:, :2] / sb.points[:, 2:]
        np.testing.assert_allclose(ratio_a, ratio_b, atol=1e-6)
        differs.append(dz.mean())
    assert max(differs) > 1e-4  # the finer depth really differs (one box face is at 400 mm)


# ---------------------------------------------------------------------------------------------
# point cloud files


def write_ply(path, pts, rgb=None, fmt="ascii", faces=None, colour_type="uchar", before=False):
    """A small PLY writer of this test: vertex x y z float [+ colour], optional faces, and with
    ``before`` a face element *before* the vertices."""
    props = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if rgb is not None:
        t = "u1" if colour_type == "uchar" else "f4"
        props += [("red", t), ("green", t), ("blue", t)]
    ptype = {"f4": "float", "u1": "uchar"}
    faces = np.zeros((0, 3), int) if faces is None else np.asarray(faces)
    face_el = [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    vert_el = [f"element vertex {len(pts)}"] + [f"property {ptype[t]} {p}" for p, t in props]
    header = ["ply", f"format {fmt} 1.0", "comment test writer"]
    header += (face_el + vert_el) if before else (vert_el + face_el)
    header.append("end_header")
    cols = [pts[:, 0], pts[:, 1], pts[:, 2]] + ([] if rgb is None else [rgb[:, i] for i in range(3)])
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode())
        if fmt == "ascii":
            vlines = [" ".join(repr(float(c[i])) if t == "f4" else str(int(c[i]))
                               for c, (_, t) in zip(cols, props, strict=True))
                      for i in range(len(pts))]
            flines = [f"3 {a} {b} {c}" for a, b, c in faces]
            lines = (flines + vlines) if before else (vlines + flines)
            fh.write(("\n".join(lines) + "\n").encode())
        else:
            e = "<" if fmt == "binary_little_endian" else ">"
            arr = np.empty(len(pts), np.dtype([(p, e + t) for p, t in props]))
            for c, (p, _) in zip(cols, props, strict=True):
                arr[p] = c
            fbytes = b"".join(np.array([3], "u1").tobytes() + np.asarray(f, e + "i4").tobytes()
                              for f in faces)
            fh.write(fbytes + arr.tobytes() if before else arr.tobytes() + fbytes)


def check(path, rgb01=None, units="m", scale=1.0):
    pts, rgb = load_cloud(path, units=units)
    assert pts.dtype == np.float32 and pts.shape == PTS.shape
    np.testing.assert_allclose(pts, PTS * scale, rtol=1e-6, atol=1e-9)
    if rgb01 is None:
        assert rgb is None
    else:
        assert rgb.dtype == np.float32
        np.testing.assert_allclose(rgb, rgb01, atol=1e-6)


def test_npy_npz_text_round_trips(tmp_path):
    np.save(tmp_path / "a.npy", PTS)
    check(tmp_path / "a.npy")
    np.save(tmp_path / "b.npy", np.concatenate([PTS, RGB8 / 255.0], 1))
    check(tmp_path / "b.npy", RGB8 / 255.0)
    np.save(tmp_path / "c.npy", np.concatenate([PTS, RGB8.astype(np.float32)], 1))  # 0..255
    check(tmp_path / "c.npy", RGB8 / 255.0)
    np.savez(tmp_path / "d.npz", points=PTS)
    check(tmp_path / "d.npz")
    np.savez(tmp_path / "e.npz", points=PTS, rgb=RGB8)
    check(tmp_path / "e.npz", RGB8 / 255.0)
    np.savetxt(tmp_path / "f.xyz", PTS, fmt="%.9g", header="x y z")
    check(tmp_path / "f.xyz")
    np.savetxt(tmp_path / "g.txt", np.concatenate([PTS, RGB8], 1), fmt="%.9g", delimiter=",")
    check(tmp_path / "g.txt", RGB8 / 255.0)
    np.save(tmp_path / "mm.npy", PTS * 1000.0)
    check(tmp_path / "mm.npy", units="mm")


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_round_trips(tmp_path, fmt):
    faces = [(0, 1, 2), (2, 3, 4)]
    write_ply(tmp_path / "a.ply", PTS, fmt=fmt)
    check(tmp_path / "a.ply")
    write_ply(tmp_path / "b.ply", PTS, RGB8, fmt=fmt, faces=faces)
    check(tmp_path / "b.ply", RGB8 / 255.0)
    write_ply(tmp_path / "c.ply", PTS, RGB8 / 255.0, fmt=fmt, faces=faces, colour_type="float",
              before=True)
    check(tmp_path / "c.ply", RGB8 / 255.0)
    write_ply(tmp_path / "mm.ply", PTS * 1000.0, fmt=fmt)
    check(tmp_path / "mm.ply", units="mm")


def test_ply_from_trimesh_and_the_fixture_model(tmp_path, foreign):
    cloud = trimesh.PointCloud(PTS, colors=np.concatenate([RGB8, np.full((50, 1), 255, np.uint8)], 1))
    cloud.export(tmp_path / "tm.ply")
    check(tmp_path / "tm.ply", RGB8 / 255.0)
    mesh = trimesh.creation.box(extents=(1, 2, 3))
    mesh.export(tmp_path / "box.ply")
    pts, rgb = load_cloud(tmp_path / "box.ply")
    np.testing.assert_allclose(np.abs(pts), np.broadcast_to([0.5, 1, 1.5], pts.shape))
    pts, rgb = load_cloud(os.path.join(foreign.root, "models", f"obj_{OBJ_BOX:06d}.ply"), units="mm")
    np.testing.assert_allclose(pts, foreign.objects[OBJ_BOX]["vertices_mm"] / 1000.0, atol=1e-7)
    np.testing.assert_allclose(rgb, 128 / 255.0)


def test_cloud_file_errors(tmp_path):
    with pytest.raises(DatasetFormatError, match="nope.npy: point cloud file not found"):
        load_cloud(tmp_path / "nope.npy")
    with pytest.raises(ValueError, match="units"):
        load_cloud(tmp_path / "nope.npy", units="cm")
    np.save(tmp_path / "four.npy", np.zeros((5, 4)))
    with pytest.raises(DatasetFormatError, match=r"four.npy: .*\(5, 4\)"):
        load_cloud(tmp_path / "four.npy")
    bad = PTS.copy()
    bad[3, 1] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(DatasetFormatError, match="nan.npy: 1 point"):
        load_cloud(tmp_path / "nan.npy")
    assert len(load_cloud(tmp_path / "nan.npy", drop_nonfinite=True)[0]) == 49
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    with pytest.raises(DatasetFormatError, match="empty.npy: empty point cloud"):
        load_cloud(tmp_path / "empty.npy")
    (tmp_path / "empty.xyz").write_text("# nothing\n")
    with pytest.raises(DatasetFormatError, match="empty point cloud"):
        load_cloud(tmp_path / "empty.xyz")
    (tmp_path / "ragged.txt").write_text("1 2 3\n4 5\n")
    with pytest.raises(DatasetFormatError, match="ragged.txt: line 2"):
        load_cloud(tmp_path / "ragged.txt")
    (tmp_path / "words.xyz").write_text("1 2 x\n")
    with pytest.raises(DatasetFormatError, match="non-numeric"):
        load_cloud(tmp_path / "words.xyz")
    np.savez(tmp_path / "keys.npz", xyz=PTS)
    with pytest.raises(DatasetFormatError, match="no array 'points'"):
        load_cloud(tmp_path / "keys.npz")
    np.save(tmp_path / "col.npy", np.concatenate([PTS, np.full((50, 3), 300.0)], 1))
    with pytest.raises(DatasetFormatError, match="colours outside"):
        load_cloud(tmp_path / "col.npy")
    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    with pytest.raises(DatasetFormatError, match="unknown point cloud suffix"):
        load_cloud(tmp_path / "a.obj")
    write_ply(tmp_path / "t.ply", PTS, fmt="binary_little_endian")
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-20])
    with pytest.raises(DatasetFormatError, match="t.ply: PLY truncated"):
        load_cloud(tmp_path / "t.ply")
    (tmp_path / "h.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                     b"end_header\n0\n")
    with pytest.raises(DatasetFormatError, match="lack x, y, z"):
        load_cloud(tmp_path / "h.ply")
    (tmp_path / "n.ply").write_bytes(b"not a ply")
    with pytest.raises(DatasetFormatError, match="not a PLY"):
        load_cloud(tmp_path / "n.ply")


# ---------------------------------------------------------------------------------------------
# RGB-D frames


def frame_paths(foreign, im_id, gt_id, folder="mask_visib"):
    sdir = os.path.join(foreign.root, "test", f"{foreign.scene_id:06d}")
    return (os.path.join(sdir, "rgb", f"{im_id:06d}.png"),
            os.path.join(sdir, "depth", f"{im_id:06d}.png"),
            os.path.join(sdir, folder, f"{im_id:06d}_{gt_id:06d}.png"))


def test_cloud_from_rgbd_lies_on_the_posed_boxes(foreign, foreign_mm10, tmp_path):
    camera_json = os.path.join(foreign.root, "camera.json")
    for g in foreign.gt:
        rgb_p, depth_p, mask_p = frame_paths(foreign, g["im_id"], g["gt_id"])
        pts, rgb = cloud_from_rgbd(rgb_p, depth_p, mask_p, camera_json)
        assert pts.dtype == np.float32 and rgb.shape == pts.shape and len(pts) > 100
        d = distance_to_box_surface_mm(pts, g["R"], g["t_m"] * 1000, EXTENTS_MM[g["obj_id"]])
        assert d.max() < 2.0
        # the same with K as an array; the 0.1 mm variant takes depth_scale from its camera.json
        same, _ = cloud_from_rgbd(rgb_p, depth_p, mask_p, foreign.K, depth_scale=1.0)
        np.testing.assert_array_equal(same, pts)
        fine, _ = cloud_from_rgbd(*frame_paths(foreign_mm10, g["im_id"], g["gt_id"]),
                                  os.path.join(foreign_mm10.root, "camera.json"))
        assert np.abs(fine - pts).max() < 0.6e-3
    # an instance mask (pixel = gt_id + 1) selects the same pixels as the binary masks
    rgb_p, depth_p, _ = frame_paths(foreign, 1, 0)
    inst = np.zeros((foreign.size[1], foreign.size[0]), np.uint8)
    for gt_id in (0, 1):
        inst[np.array(Image.open(frame_paths(foreign, 1, gt_id)[2])) > 127] = gt_id + 1
    Image.fromarray(inst).save(tmp_path / "inst.png")
    for gt_id in (0, 1):
        a, _ = cloud_from_rgbd(rgb_p, depth_p, tmp_path / "inst.png", foreign.K, mask_value=gt_id + 1)
        b, _ = cloud_from_rgbd(rgb_p, depth_p, frame_paths(foreign, 1, gt_id)[2], foreign.K)
        np.testing.assert_array_equal(a, b)
    with pytest.raises(DatasetFormatError, match="inst.png: empty point cloud: the mask value 7"):
        cloud_from_rgbd(rgb_p, depth_p, tmp_path / "inst.png", foreign.K, mask_value=7)
    pts, rgb = cloud_from_rgbd(None, depth_p, None, foreign.K)
    assert rgb is None and len(pts) == int((np.array(Image.open(depth_p)) > 0).sum())


def test_cloud_from_rgbd_errors(foreign, tmp_path):
    rgb_p, depth_p, mask_p = frame_paths(foreign, 0, 0)
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(tmp_path / "small.png")
    # the wrong-size image is named, whichever of the three it is
    with pytest.raises(DatasetFormatError, match="small.png: mask image size"):
        cloud_from_rgbd(rgb_p, depth_p, tmp_path / "small.png", foreign.K)
    with pytest.raises(DatasetFormatError, match="small.png: rgb image size"):
        cloud_from_rgbd(tmp_path / "small.png", depth_p, mask_p, foreign.K)
    Image.fromarray(np.zeros((10, 10), np.uint16)).save(tmp_path / "small_depth.png")
    with pytest.raises(DatasetFormatError, match="small_depth.png: depth image size"):
        cloud_from_rgbd(rgb_p, tmp_path / "small_depth.png", mask_p, foreign.K)
    with pytest.raises(DatasetFormatError, match="mask image size .* depth image .*small_depth.png"):
        cloud_from_rgbd(None, tmp_path / "small_depth.png", mask_p, foreign.K)  # two: both named
    Image.fromarray(np.zeros(foreign.size[::-1], np.uint8)).save(tmp_path / "depth8.png")
    with pytest.raises(DatasetFormatError, match="depth8.png: 8-bit depth image"):
        cloud_from_rgbd(rgb_p, tmp_path / "depth8.png", mask_p, foreign.K)
    with pytest.raises(DatasetFormatError, match="missing.png: mask image not found"):
        cloud_from_rgbd(rgb_p, depth_p, tmp_path / "missing.png", foreign.K)
    with pytest.raises(ValueError, match="K: expected"):
        cloud_from_rgbd(rgb_p, depth_p, mask_p, np.eye(2))
    with pytest.raises(ValueError, match="depth_scale"):
        cloud_from_rgbd(rgb_p, depth_p, mask_p, foreign.K, depth_scale=0)
    (tmp_path / "cam.json").write_text(json.dumps({"fx": 1.0}))
    with pytest.raises(DatasetFormatError, match="cam.json: camera JSON needs"):
        cloud_from_rgbd(rgb_p, depth_p, mask_p, tmp_path / "cam.json")


@pytest.mark.parametrize("key, value, text", [
    ("fx", 0.0, "fx must be a finite number > 0, got 0.0"), ("fy", -5.0, "fy must be"),
    ("cx", float("nan"), "cx must be a finite number"), ("fx", "abc", "fx must be a number"),
    ("depth_scale", 0, "depth_scale must be a finite number > 0"),
])
def test_camera_json_entries_are_checked(foreign, tmp_path, key, value, text):
    rgb_p, depth_p, mask_p = frame_paths(foreign, 0, 0)
    K = foreign.K
    cam = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "depth_scale": 1.0, key: value}
    (tmp_path / "camera.json").write_text(json.dumps(cam))
    with pytest.raises(DatasetFormatError, match=f"camera.json: camera: {text}"):
        cloud_from_rgbd(rgb_p, depth_p, mask_p, tmp_path / "camera.json")
    (tmp_path / "cam_k.json").write_text(json.dumps({"cam_K": [0, 0, 1, 0, 1, 1, 0, 0, 1]}))
    with pytest.raises(DatasetFormatError, match="cam_k.json: cam_K: fx must be"):
        cloud_from_rgbd(rgb_p, depth_p, mask_p, tmp_path / "cam_k.json")


def test_camera_size_names_the_wrong_image(foreign, tmp_path):
    """A camera.json with width and height decides which image is wrong, even with two."""
    rgb_p, depth_p, mask_p = frame_paths(foreign, 0, 0)
    K = foreign.K
    w, h = foreign.size
    cam = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": w, "height": h}
    (tmp_path / "camera.json").write_text(json.dumps(cam))
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(tmp_path / "small.png")
    with pytest.raises(DatasetFormatError, match="small.png: mask image size .* camera's"):
        cloud_from_rgbd(None, depth_p, tmp_path / "small.png", tmp_path / "camera.json")
    pts, _ = cloud_from_rgbd(rgb_p, depth_p, mask_p, tmp_path / "camera.json")
    assert len(pts) > 0


# ---------------------------------------------------------------------------------------------
# pose JSON


def test_pose_json_round_trip(tmp_path, foreign):
    g = foreign.gt[3]
    extra = {"obj_id": np.int32(g["obj_id"]), "time": np.float64(0.25), "model": {"name": "box"},
             "scores": np.array([0.5, 0.25])}
    write_pose_json(tmp_path / "p.json", g["R"], g["t_m"], extra)
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["cam_R_m2c"] == g["R"].ravel().tolist() and np.shape(doc["R"]) == (3, 3)
    np.testing.assert_allclose(doc["t_mm"], g["t_m"] * 1000)
    np.testing.assert_allclose(doc["cam_t_m2c"], g["t_m"] * 1000)
    back = read_pose_json(tmp_path / "p.json")
    np.testing.assert_array_equal(back["R"], g["R"])
    np.testing.assert_allclose(back["t"], g["t_m"], rtol=1e-15)
    assert back["obj_id"] == g["obj_id"] and back["time"] == 0.25
    assert back["model"] == {"name": "box"} and back["scores"] == [0.5, 0.25]
    # a BOP-style file with only cam_R_m2c / cam_t_m2c (mm)
    (tmp_path / "bop.json").write_text(json.dumps({"cam_R_m2c": doc["cam_R_m2c"],
                                                   "cam_t_m2c": doc["cam_t_m2c"]}))
    np.testing.assert_allclose(read_pose_json(tmp_path / "bop.json")["t"], g["t_m"])
    doc["t_mm"][0] += 5.0
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetFormatError, match="bad.json: t_m, t_mm and cam_t_m2c disagree"):
        read_pose_json(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="extra: keys"):
        write_pose_json(tmp_path / "x.json", g["R"], g["t_m"], {"t_mm": 1})
    with pytest.raises(ValueError, match="t: expected"):
        write_pose_json(tmp_path / "x.json", g["R"], [0, 0])
    with pytest.raises(DatasetFormatError, match="needs R"):
        (tmp_path / "none.json").write_text("{}")
        read_pose_json(tmp_path / "none.json")
