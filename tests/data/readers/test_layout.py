"""Layout detection and DenseFusion's Linemod_preprocessed read on a tree written by
tests/foreign_densefusion.py (no ssconv_jax code): poses, units, folder 02, the protocol's
symmetric objects, segnet masks and their lost detections (scored by the evaluation loop that
``ssconv-jax evaluate`` uses, with an oracle predictor: no network)."""

import os

import numpy as np
import pytest

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.layout import detect_layout, open_object_dataset, resolve_layout
from ssconv_jax.data.readers.linemod import LinemodDataset
from ssconv_jax.metrics.instance_eval import evaluate_predictor
from tests.foreign_bop import distance_to_box_surface_mm, write_cube_bop_dataset
from tests.foreign_densefusion import MULTI_FOLDER, write_densefusion_dataset


@pytest.fixture(scope="module")
def df(tmp_path_factory):
    return write_densefusion_dataset(tmp_path_factory.mktemp("df") / "Linemod_preprocessed")


@pytest.fixture(scope="module")
def bop(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop") / "mine"
    write_cube_bop_dataset(root, n_images=1, size=(64, 48))
    return root


def test_detect_layout(df, bop, tmp_path):
    assert detect_layout(df.root) == "densefusion"
    assert detect_layout(bop) == "bop"
    assert resolve_layout(bop, "densefusion") == "densefusion"  # given: not second-guessed
    with pytest.raises(ValueError, match="layout"):
        resolve_layout(bop, "linemod")
    with pytest.raises(DatasetFormatError) as info:
        detect_layout(tmp_path)
    assert str(tmp_path) in str(info.value) and "models_info.json" in str(info.value)
    assert "models_info.yml" in str(info.value)
    with pytest.raises(DatasetFormatError, match="not found"):
        detect_layout(tmp_path / "absent")
    both = tmp_path / "both"
    (both / "data").mkdir(parents=True)
    (both / "models").mkdir()
    (both / "models" / "models_info.json").write_text("{}")
    (both / "models" / "models_info.yml").write_text("{}")
    with pytest.raises(DatasetFormatError, match="--layout"):
        detect_layout(both)


def test_densefusion_tree_reads_back(df):
    for split, frames in (("train", df.train), ("test", df.test)):
        ds, layout = open_object_dataset(df.root, split)
        assert layout == "densefusion" and isinstance(ds, LinemodDataset)
        # the protocol objects present (the fixture writes 01, 02 and 10)
        assert ds.obj_ids == (1, 2, 10)
        assert [(o, f) for o, f, _ in ds.index] == [(o, f) for o in (1, 2, 10) for f in frames[o]]
        assert ds.counts == {"annotations": len(ds), "read": len(ds)}
        for s in ds:
            R, t_mm = df.pose(s.obj_id, s.im_id)
            np.testing.assert_allclose(s.R, R, atol=1e-6)  # row-major cam_R_m2c
            np.testing.assert_allclose(s.t, t_mm / 1000.0, atol=1e-6)  # cam_t_m2c in mm
            # folder 02 lists object 10 first: its own object is entry 1
            assert s.gt_id == (1 if s.obj_id == MULTI_FOLDER else 0)
            # depth in mm, K of info.yml: the cloud lies on the posed box (rounding: < 1 mm)
            d = distance_to_box_surface_mm(s.points, R, t_mm, df.objects[s.obj_id]["extents_mm"])
            assert d.max() < 1.0
            assert s.symmetric == (s.obj_id == 10)  # eggbox: DenseFusion's ADD-S protocol
            assert s.diameter == pytest.approx(df.objects[s.obj_id]["diameter_mm"] / 1000.0)
            np.testing.assert_allclose(np.abs(s.model_points).max(0) * 1000,
                                       df.objects[s.obj_id]["extents_mm"] / 2, atol=1e-3)


def oracle(batch):
    """A perfect predictor: the batch's ground truth (which a real predictor must not read)."""
    return batch["R"], batch["t"]


def test_segnet_masks_and_lost_detections(df):
    gt, _ = open_object_dataset(df.root, "test", objects=[1])
    seg, _ = open_object_dataset(df.root, "test", objects=[1], mask_source="segnet")
    assert len(gt) == len(seg) == 2
    a, b = gt[0], seg[0]
    assert len(a.points) > 0 and not np.array_equal(a.pixels, b.pixels)  # another mask
    (lost_folder, lost_frame), = df.lost
    i = [f for o, f, _ in seg.index].index(lost_frame)
    with pytest.raises(DatasetFormatError, match=f"{lost_frame:04d}_label.png"):
        seg[i]
    ds, _ = open_object_dataset(df.root, "test", mask_source="segnet")
    n = len(ds)
    # DenseFusion's eval leaves a lost detection out of the count ("exclude"); BOP counts it wrong
    res = evaluate_predictor(oracle, ds, batch_size=4, n_points=32, progress=False,
                             on_empty="exclude")
    assert res.summary()["n_lost"] == 1 and len(res.rows) == n
    assert res.mean_accuracy == 1.0
    assert res.per_object["per_object"][lost_folder]["lost"] == 1
    res = evaluate_predictor(oracle, ds, batch_size=4, n_points=32, progress=False,
                             on_empty="fail")
    assert res.summary()["n_lost"] == 1
    assert res.per_object["per_object"][lost_folder]["accuracy"] == pytest.approx(0.5)


def test_layout_options_are_checked(df, bop):
    with pytest.raises(ValueError, match="mask_source"):
        open_object_dataset(bop, "test", mask_source="segnet")
    with pytest.raises(ValueError, match="split"):
        open_object_dataset(df.root, "train_pbr")
    with pytest.raises(DatasetFormatError, match="models_info.json"):  # a given layout is read as such
        open_object_dataset(df.root, "test", layout="bop")
    with pytest.raises(DatasetFormatError, match="models_info.yml"):
        open_object_dataset(bop, "test", layout="densefusion")


def test_no_protocol_folder(df, tmp_path):
    root = tmp_path / "Linemod_preprocessed"
    (root / "data" / "03").mkdir(parents=True)  # bowl: not in the 13-object protocol
    (root / "models").mkdir()
    with open(os.path.join(df.root, "models", "models_info.yml")) as fh:
        (root / "models" / "models_info.yml").write_text(fh.read())
    with pytest.raises(DatasetFormatError, match="no object folder"):
        LinemodDataset(root, "test")
