"""DenseFusion ``Linemod_preprocessed`` reader (folder 02 annotates several objects)."""

import os

import numpy as np
import pytest
import yaml
from conftest import DF_K, df_pose

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.linemod import LinemodDataset, read_frame_list


def test_reads_folder_02_picks_obj_2(df_fixture):
    ds = LinemodDataset(df_fixture, "test", obj_ids=[1, 2])
    assert [(o, f) for o, f, _ in ds.index] == [(1, 0), (1, 2), (2, 0), (2, 2)]
    K = np.array(DF_K).reshape(3, 3)
    for s in ds:
        R, t = df_pose(s.obj_id, s.im_id)
        np.testing.assert_allclose(s.R, R, atol=1e-7)
        np.testing.assert_allclose(s.t, t / 1000.0, atol=1e-7)
        assert s.gt_id == (1 if s.obj_id == 2 else 0)  # [5, 2, 9] in folder 02
        assert s.scene_id == s.obj_id
        rows, cols = np.mgrid[10:20 + s.im_id, 10:30]
        z = (800 + s.im_id) / 1000.0
        expected = np.stack([(cols.ravel() - K[0, 2]) * z / K[0, 0],
                             (rows.ravel() - K[1, 2]) * z / K[1, 1],
                             np.full(rows.size, z)], 1)
        np.testing.assert_allclose(s.points, expected, rtol=1e-6)
        np.testing.assert_allclose(s.rgb, (40 * s.obj_id + s.im_id) / 255.0, rtol=1e-6)
        assert not s.symmetric
        assert s.model_points.shape == (8, 3)


def test_train_split_and_symmetry(df_fixture):
    ds = LinemodDataset(df_fixture, "train", obj_ids=[2], symmetric_ids=[2])
    assert len(ds) == 1
    s = ds[0]
    assert s.im_id == 1 and s.symmetric
    assert s.diameter == pytest.approx(np.linalg.norm([120, 60, 90]) / 1000)


def test_segnet_masks(df_fixture):
    gt = LinemodDataset(df_fixture, "test", obj_ids=[2])[0]
    seg = LinemodDataset(df_fixture, "test", obj_ids=[2], mask_source="segnet")[0]
    assert len(seg.points) == 6 * 8 < len(gt.points)
    np.testing.assert_array_equal(seg.pixels[0], [12, 12])


def _expect(path, fn, text):
    with pytest.raises(DatasetFormatError) as info:
        fn()
    assert isinstance(info.value, ValueError)
    assert os.fspath(path) in str(info.value) and text in str(info.value)


def test_no_entry_for_folder_object(df_fixture):
    p = os.path.join(df_fixture, "data", "02", "gt.yml")
    gt = yaml.safe_load(open(p))
    gt[2] = [e for e in gt[2] if e["obj_id"] != 2]
    yaml.safe_dump(gt, open(p, "w"))
    _expect(p, lambda: LinemodDataset(df_fixture, "test", obj_ids=[2]), "no annotation with obj_id 2")


def test_missing_frame_and_keys(df_fixture):
    p = os.path.join(df_fixture, "data", "01", "gt.yml")
    gt = yaml.safe_load(open(p))
    del gt[2]
    yaml.safe_dump(gt, open(p, "w"))
    _expect(p, lambda: LinemodDataset(df_fixture, "test", obj_ids=[1]), "no annotation for frame 2")
    gt[2] = [{"obj_id": 1, "cam_t_m2c": [0, 0, 1]}]
    yaml.safe_dump(gt, open(p, "w"))
    _expect(p, lambda: LinemodDataset(df_fixture, "test", obj_ids=[1]), "cam_R_m2c")
    gt[2] = [{"obj_id": 1, "cam_t_m2c": [0, 0, 1], "cam_R_m2c": [1, 0, 0]}]
    yaml.safe_dump(gt, open(p, "w"))
    _expect(p, lambda: LinemodDataset(df_fixture, "test", obj_ids=[1]), "expected 9 numbers")


def test_missing_files(df_fixture):
    info = os.path.join(df_fixture, "data", "01", "info.yml")
    os.remove(info)
    _expect(info, lambda: LinemodDataset(df_fixture, "test", obj_ids=[1]), "not found")
    lst = os.path.join(df_fixture, "data", "02", "test.txt")
    os.remove(lst)
    _expect(lst, lambda: LinemodDataset(df_fixture, "test", obj_ids=[2]), "not found")
    folder = os.path.join(df_fixture, "data", "05")
    _expect(folder, lambda: LinemodDataset(df_fixture, "test", obj_ids=[5]), "not found")


def test_unknown_object_and_bad_list(df_fixture, tmp_path):
    info = os.path.join(df_fixture, "models", "models_info.yml")
    _expect(info, lambda: LinemodDataset(df_fixture, "test", obj_ids=[7]), "unknown object id 7")
    bad = tmp_path / "list.txt"
    bad.write_text("0001\nabc\n")
    _expect(bad, lambda: read_frame_list(str(bad)), "line 2")


def test_empty_mask_and_missing_image(df_fixture):
    from conftest import write_png

    from ssconv_jax.data.sample import EmptySampleError

    m = os.path.join(df_fixture, "data", "01", "mask", "0000.png")
    write_png(m, np.zeros((48, 64, 3), np.uint8))
    ds = LinemodDataset(df_fixture, "test", obj_ids=[1])
    with pytest.raises(EmptySampleError, match="0000.png"):
        ds[0]
    assert len(list(LinemodDataset(df_fixture, "test", obj_ids=[1], on_empty="skip"))) == 1
    rgb = os.path.join(df_fixture, "data", "01", "rgb", "0002.png")
    os.remove(rgb)
    _expect(rgb, lambda: ds[1], "not found")

