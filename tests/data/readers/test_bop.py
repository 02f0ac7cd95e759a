"""BOP reader on a fixture that follows the real spec (string keys, row-major, mm, depth_scale),
and its errors on malformed input."""

import json
import os

import numpy as np
import pytest
from conftest import (
    DEPTH_SCALE_FIX,
    FIX_OBJS,
    FIX_RECTS,
    K_FIX,
    PLANE_DEPTH_MM,
    fixture_pose,
    write_png,
)
from PIL import Image

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.bop import BopDataset, has_symmetry
from ssconv_jax.data.sample import EmptySampleError

SCENE = "test/000048"


def test_reads_all_annotations(bop_fixture):
    # the fixture's folder is named "lmo", for which bop_toolkit keeps its own symmetric list
    # (test_bop_rules.py): here the symmetries of models_info.json are the ones under test
    ds = BopDataset(bop_fixture, "test", symmetric_ids="models_info")
    assert len(ds) == 4
    seen = []
    for s in ds:
        seen.append((s.scene_id, s.im_id, s.gt_id, s.obj_id))
        r0, r1, c0, c1 = FIX_RECTS[s.im_id][s.gt_id]
        rows, cols = np.mgrid[r0:r1, c0:c1]
        keep = rows.ravel() != 0  # row 0 has no depth
        rows, cols = rows.ravel()[keep], cols.ravel()[keep]
        z = PLANE_DEPTH_MM / 1000.0
        expected = np.stack([(cols - 40.0) * z / 150.0, (rows - 30.0) * z / 152.0,
                             np.full(len(rows), z)], 1)
        np.testing.assert_allclose(s.points, expected, rtol=1e-6)
        assert s.points.dtype == np.float32 and s.rgb.dtype == np.float32
        np.testing.assert_allclose(s.rgb[:, 0], cols / 255.0, rtol=1e-6)
        np.testing.assert_allclose(s.rgb[:, 2], 17 * s.im_id / 255.0, rtol=1e-6)
        R, t = fixture_pose(s.im_id, s.gt_id)
        np.testing.assert_allclose(s.R, R, atol=1e-7)
        np.testing.assert_allclose(s.t, t / 1000.0, atol=1e-7)  # mm -> m
        np.testing.assert_allclose(s.K, K_FIX)
        assert s.obj_id == FIX_OBJS[s.im_id][s.gt_id]
        assert s.symmetric == (s.obj_id == 2)  # symmetries_discrete
        expected_d = np.linalg.norm([40, 60, 80] if s.obj_id == 1 else [100, 50, 20]) / 1000
        assert s.diameter == pytest.approx(expected_d)
        ext = s.model_points.max(0) - s.model_points.min(0)
        np.testing.assert_allclose(ext, np.array([40, 60, 80] if s.obj_id == 1
                                                 else [100, 50, 20]) / 1000.0, rtol=1e-6)
    assert seen == [(48, 0, 0, 1), (48, 0, 1, 2), (48, 1, 0, 2), (48, 1, 1, 1)]


def test_depth_scale_is_applied(bop_fixture):
    s = BopDataset(bop_fixture, "test")[0]
    assert DEPTH_SCALE_FIX != 1.0
    np.testing.assert_allclose(s.points[:, 2], PLANE_DEPTH_MM / 1000.0, rtol=1e-6)


def test_filters_and_full_mask(bop_fixture):
    assert [s.obj_id for s in BopDataset(bop_fixture, "test", obj_ids=[2])] == [2, 2]
    full = BopDataset(bop_fixture, "test", mask="full")[0]
    vis = BopDataset(bop_fixture, "test")[0]
    assert len(full.points) > len(vis.points)
    # visib_fract of the fixture: small rectangles have a higher fraction of extra full rows
    fr = BopDataset(bop_fixture, "test", min_visib_fract=0.85)
    assert 0 < len(fr) < 4
    frame = BopDataset(bop_fixture, "test").read_frame(48, 1)
    assert len(frame["masks"]) == len(frame["masks_visib"]) == 2
    assert frame["depth"].dtype == np.uint16


def _edit_json(path, fn):
    data = json.load(open(path))
    fn(data)
    json.dump(data, open(path, "w"))


def _expect(match_path, fn, *, cls=DatasetFormatError, text=None):
    with pytest.raises(cls) as info:
        fn()
    assert isinstance(info.value, ValueError)
    assert os.fspath(match_path) in str(info.value)
    if text:
        assert text in str(info.value)


def test_missing_files(bop_fixture):
    gt = os.path.join(bop_fixture, SCENE, "scene_gt.json")
    os.remove(gt)
    _expect(gt, lambda: BopDataset(bop_fixture, "test"), text="not found")


def test_missing_models_info(bop_fixture):
    p = os.path.join(bop_fixture, "models", "models_info.json")
    os.remove(p)
    _expect(p, lambda: BopDataset(bop_fixture, "test"))


def test_missing_split(bop_fixture):
    _expect(os.path.join(bop_fixture, "val"), lambda: BopDataset(bop_fixture, "val"))


@pytest.mark.parametrize("edit, text", [
    (lambda d: d["0"][0].pop("cam_R_m2c"), "cam_R_m2c"),
    (lambda d: d["0"][0].update(cam_R_m2c=[1, 0, 0, 0, 1, 0, 0, 0]), "expected 9 numbers"),
    (lambda d: d["0"][0].update(cam_t_m2c=[1, 2]), "cam_t_m2c"),
    (lambda d: d["0"][0].update(cam_R_m2c=[2, 0, 0, 0, 1, 0, 0, 0, 1]), "not a rotation"),
    (lambda d: d["0"][0].update(obj_id=77), "unknown obj_id 77"),
    (lambda d: d.update(abc=[]), "not an integer"),
    (lambda d: d.update({"0": {"obj_id": 1}}), "list of annotations"),
])
def test_malformed_scene_gt(bop_fixture, edit, text):
    p = os.path.join(bop_fixture, SCENE, "scene_gt.json")
    _edit_json(p, edit)
    _expect(p, lambda: BopDataset(bop_fixture, "test"), text=text)


def test_malformed_json_and_camera(bop_fixture):
    p = os.path.join(bop_fixture, SCENE, "scene_camera.json")
    _edit_json(p, lambda d: d["1"].pop("cam_K"))
    _expect(p, lambda: BopDataset(bop_fixture, "test"), text="cam_K")
    with open(p, "w") as fh:
        fh.write("{not json")
    _expect(p, lambda: BopDataset(bop_fixture, "test"), text="invalid JSON")


def test_models_info_without_diameter(bop_fixture):
    p = os.path.join(bop_fixture, "models", "models_info.json")
    _edit_json(p, lambda d: d["2"].pop("diameter"))
    _expect(p, lambda: BopDataset(bop_fixture, "test"), text="diameter")


def test_unknown_requested_object(bop_fixture):
    p = os.path.join(bop_fixture, "models", "models_info.json")
    _expect(p, lambda: BopDataset(bop_fixture, "test", obj_ids=[5]), text="unknown object")


def test_empty_mask(bop_fixture):
    p = os.path.join(bop_fixture, SCENE, "mask_visib", "000001_000000.png")
    write_png(p, np.zeros((60, 80), np.uint8))
    ds = BopDataset(bop_fixture, "test")
    _expect(p, lambda: ds[2], cls=EmptySampleError, text="no pixel with valid depth")
    _expect(p, lambda: list(ds), cls=EmptySampleError)
    assert len(list(BopDataset(bop_fixture, "test", on_empty="skip"))) == 3


def test_missing_and_corrupt_images(bop_fixture):
    p = os.path.join(bop_fixture, SCENE, "mask_visib", "000000_000001.png")
    os.remove(p)
    ds = BopDataset(bop_fixture, "test")
    _expect(p, lambda: ds[1], text="not found")
    d = os.path.join(bop_fixture, SCENE, "depth", "000000.png")
    with open(d, "wb") as fh:
        fh.write(b"not a png")
    _expect(d, lambda: ds[0], text="cannot read depth")
    write_png(d, np.zeros((60, 80, 3), np.uint8))
    _expect(d, lambda: ds[0], text="single-channel")


@pytest.mark.parametrize("folder, name, array", [
    ("mask_visib", "000000_000000.png", np.full((30, 40), 255, np.uint8)),
    ("depth", "000000.png", np.full((30, 40), 7000, np.uint16)),
    ("rgb", "000000.png", np.zeros((30, 40, 3), np.uint8)),
])
def test_image_size_mismatch_names_the_wrong_image(bop_fixture, folder, name, array):
    p = os.path.join(bop_fixture, SCENE, folder, name)
    write_png(p, array)
    _expect(p, lambda: BopDataset(bop_fixture, "test")[0], text="(30, 40) differs from the frame")


@pytest.mark.parametrize("K, text", [
    ([0.0, 0, 40, 0, 152, 30, 0, 0, 1], "image 1: cam_K: fx must be a finite number > 0, got 0.0"),
    ([150.0, 0, 40, 0, -1, 30, 0, 0, 1], "fy must be"),
])
def test_camera_intrinsics_are_checked(bop_fixture, K, text):
    p = os.path.join(bop_fixture, SCENE, "scene_camera.json")
    _edit_json(p, lambda d: d["1"].update(cam_K=K))
    _expect(p, lambda: BopDataset(bop_fixture, "test"), text=text)
    _edit_json(p, lambda d: d["1"].update(cam_K=K_FIX.ravel().tolist(), depth_scale="abc"))
    _expect(p, lambda: BopDataset(bop_fixture, "test"), text="image 1: depth_scale must be a number")


def test_8bit_depth_and_16bit_colour_are_refused(bop_fixture):
    d = os.path.join(bop_fixture, SCENE, "depth", "000000.png")
    write_png(d, np.full((60, 80), 70, np.uint8))  # an 8-bit depth image is no millimetres
    _expect(d, lambda: BopDataset(bop_fixture, "test")[0], text="8-bit depth image")
    c = os.path.join(bop_fixture, SCENE, "rgb", "000001.png")
    write_png(c, np.full((60, 80), 300, np.uint16))  # would wrap around to 44
    _expect(c, lambda: BopDataset(bop_fixture, "test")[2], text="8-bit colour image")


def test_a_flipped_png_byte_is_an_error(bop_fixture):
    """PIL does not check the image data's checksums: a flipped byte must not decode silently."""
    d = os.path.join(bop_fixture, SCENE, "depth", "000000.png")
    data = bytearray(open(d, "rb").read())
    data[len(data) // 2] ^= 0x01
    open(d, "wb").write(bytes(data))
    _expect(d, lambda: BopDataset(bop_fixture, "test")[0], text="corrupt PNG")


def test_one_bit_masks_read_as_masks(bop_fixture):
    p = os.path.join(bop_fixture, SCENE, "mask_visib", "000000_000000.png")
    before = BopDataset(bop_fixture, "test")[0]
    Image.fromarray(np.array(Image.open(p)) > 127).save(p)
    assert Image.open(p).mode == "1"
    np.testing.assert_array_equal(BopDataset(bop_fixture, "test")[0].points, before.points)


def test_bad_arguments(bop_fixture):
    with pytest.raises(ValueError, match="mask"):
        BopDataset(bop_fixture, "test", mask="amodal")
    with pytest.raises(ValueError, match="on_empty"):
        BopDataset(bop_fixture, "test", on_empty="ignore")


def test_has_symmetry_reads_models_info_entries():
    assert not has_symmetry({"diameter": 1.0})
    assert not has_symmetry({"diameter": 1.0, "symmetries_discrete": [], "symmetries_continuous": []})
    assert has_symmetry({"symmetries_discrete": [list(np.eye(4).ravel())]})
    assert has_symmetry({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
