"""bop_toolkit's rules in the BOP reader: image extensions per split type and dataset (pbr jpg,
ITODD gray/depth tif, fall-backs), test_targets_bop19.json, min_visib_fract and the symmetric
object lists. Each fixture is the real-spec BOP fixture of conftest.py, rearranged."""

import json
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.bop import BOP_SYMMETRIC_IDS, BopDataset, image_candidates
from tests.data.conftest import FIX_OBJS, write_bop_fixture

SCENE = "000048"


def convert_images(root, split, ext, folder="rgb", new_folder=None, depth_ext=None):
    """Re-save the colour (and optionally depth) PNGs of a split as ``ext`` files, removing the
    PNGs, as a real release of that split type ships them."""
    sdir = os.path.join(root, split, SCENE)
    src = os.path.join(sdir, folder)
    dst = os.path.join(sdir, new_folder or folder)
    os.makedirs(dst, exist_ok=True)
    for name in sorted(os.listdir(src)):
        im = Image.open(os.path.join(src, name))
        if new_folder == "gray":
            im = im.convert("L")
        im.save(os.path.join(dst, name.replace(".png", ext)))
        os.remove(os.path.join(src, name))
    if new_folder and new_folder != folder:
        os.rmdir(src)
    if depth_ext:
        ddir = os.path.join(sdir, "depth")
        for name in sorted(os.listdir(ddir)):
            Image.open(os.path.join(ddir, name)).save(os.path.join(ddir, name.replace(".png", depth_ext)))
            os.remove(os.path.join(ddir, name))


def test_pbr_split_reads_jpg(tmp_path):
    original = BopDataset(write_bop_fixture(tmp_path / "png" / "lmo"), "test")[0]
    root = write_bop_fixture(tmp_path / "lmo")
    shutil.move(os.path.join(root, "test"), os.path.join(root, "train_pbr"))
    convert_images(root, "train_pbr", ".jpg")
    ds = BopDataset(root, "train_pbr")
    assert ds.image_paths(48, 0)["rgb"].endswith(os.path.join("rgb", "000000.jpg"))
    s = ds[0]
    assert len(ds) == 4 and s.rgb.shape == original.rgb.shape
    assert np.abs(s.rgb - original.rgb).max() < 0.1  # the same colours, up to JPEG loss
    # the rule, not the fall-back: with a png beside it, a pbr split still reads the jpg
    Image.new("RGB", (80, 60)).save(os.path.join(root, "train_pbr", SCENE, "rgb", "000000.png"))
    assert ds.image_paths(48, 0)["rgb"].endswith("000000.jpg")
    assert image_candidates("lmo", "test", "colour")[0] == ("rgb", ".png")
    assert image_candidates("itodd", "test", "colour")[0] == ("gray", ".tif")
    assert image_candidates("itodd", "test", "depth")[0] == ("depth", ".tif")
    assert image_candidates("lmo", "train_pbr", "colour")[0] == ("rgb", ".jpg")
    assert image_candidates("lmo", "test", "colour")[0] == ("rgb", ".png")


def test_itodd_reads_gray_and_depth_tif(tmp_path):
    root = write_bop_fixture(tmp_path / "itodd")
    original = BopDataset(write_bop_fixture(tmp_path / "png" / "lmo"), "test")[0]
    convert_images(root, "test", ".tif", new_folder="gray", depth_ext=".tif")
    ds = BopDataset(root, "test")
    paths = ds.image_paths(48, 0)
    assert paths["rgb"].endswith(os.path.join("gray", "000000.tif"))
    assert paths["depth"].endswith(os.path.join("depth", "000000.tif"))
    s = ds[0]
    np.testing.assert_allclose(s.points, original.points)  # 16-bit tif depth, same cloud
    assert np.allclose(s.rgb[:, 0], s.rgb[:, 1])  # grey, repeated over the channels


def test_falls_back_to_the_existing_extension_and_names_the_missing_file(tmp_path):
    root = write_bop_fixture(tmp_path / "lmo")
    convert_images(root, "test", ".jpg")  # a test split in jpg: against the rule, but present
    ds = BopDataset(root, "test")
    assert ds.image_paths(48, 1)["rgb"].endswith("000001.jpg")
    os.remove(os.path.join(root, "test", SCENE, "rgb", "000001.jpg"))
    with pytest.raises(DatasetFormatError, match=r"rgb/000001\.png.*image not found.*jpg"):
        ds.image_paths(48, 1)


def write_targets(root, targets):
    with open(os.path.join(root, "test_targets_bop19.json"), "w") as fh:
        json.dump([{"scene_id": s, "im_id": i, "obj_id": o, "inst_count": n}
                   for s, i, o, n in targets], fh)


def test_test_targets_restrict_a_test_split(tmp_path):
    root = write_bop_fixture(tmp_path / "lmo")
    write_targets(root, [(48, 0, 2, 1), (48, 1, 1, 1)])
    ds = BopDataset(root, "test")
    assert [(a.im_id, a.obj_id) for a in ds.index] == [(0, 2), (1, 1)]
    assert ds.counts["not_targeted"] == 2 and ds.counts["annotations"] == 4
    assert ds.targets_path.endswith("test_targets_bop19.json")
    assert len(BopDataset(root, "test", test_targets=False)) == 4  # opted out
    shutil.copytree(os.path.join(root, "test"), os.path.join(root, "train"))
    assert len(BopDataset(root, "train")) == 4  # not a test split: targets do not apply


def test_test_targets_keep_the_most_visible_instances(tmp_path):
    root = write_bop_fixture(tmp_path / "lmo")
    gt_path = os.path.join(root, "test", SCENE, "scene_gt.json")
    with open(gt_path) as fh:
        gt = json.load(fh)
    gt["0"][0]["obj_id"] = 2  # image 0: two instances of object 2
    with open(gt_path, "w") as fh:
        json.dump(gt, fh)
    write_targets(root, [(48, 0, 2, 1)])
    info = json.load(open(os.path.join(root, "test", SCENE, "scene_gt_info.json")))
    most = int(np.argmax([e["visib_fract"] for e in info["0"]]))
    ds = BopDataset(root, "test")
    assert [(a.im_id, a.gt_id) for a in ds.index] == [(0, most)]
    with open(os.path.join(root, "test_targets_bop19.json"), "w") as fh:
        json.dump([{"scene_id": 48, "im_id": 0}], fh)
    with pytest.raises(DatasetFormatError, match="test_targets_bop19.json.*inst_count"):
        BopDataset(root, "test")


def test_min_visib_fract_skips_and_counts(tmp_path):
    root = write_bop_fixture(tmp_path / "lmo")
    info = json.load(open(os.path.join(root, "test", SCENE, "scene_gt_info.json")))
    fracts = sorted(e["visib_fract"] for im in info.values() for e in im)
    cut = (fracts[0] + fracts[1]) / 2  # between the least and the next visible
    ds = BopDataset(root, "test", min_visib_fract=cut)
    assert len(ds) == 3 and ds.counts["below_min_visib"] == 1
    assert len(BopDataset(root, "test")) == 4  # default 0: all
    with pytest.raises(ValueError, match="min_visib_fract"):
        BopDataset(root, "test", min_visib_fract=1.5)


def test_symmetric_ids_table_models_info_and_explicit(tmp_path):
    assert BOP_SYMMETRIC_IDS["lm"] == (3, 7, 10, 11) and BOP_SYMMETRIC_IDS["lmo"] == (10, 11)
    # a folder named lmo holding other models than LineMOD's keeps its models_info symmetries
    other = BopDataset(write_bop_fixture(tmp_path / "other" / "lmo"), "test")
    assert other.symmetry_source == "models_info" and other.model(2).symmetric
    # LineMOD's own models (their diameters): bop_toolkit's list wins over models_info.json
    # (which marks object 2 symmetric)
    root = write_bop_fixture(tmp_path / "lmo")
    path = os.path.join(root, "models", "models_info.json")
    info = json.load(open(path))
    info["1"]["diameter"], info["2"]["diameter"] = 102.10, 247.51  # ape, benchvise
    with open(path, "w") as fh:
        json.dump(info, fh)
    lmo = BopDataset(root, "test")
    assert lmo.symmetry_source == "bop_toolkit" and not lmo.model(2).symmetric
    mine = BopDataset(write_bop_fixture(tmp_path / "mine"), "test")  # unknown name: models_info
    assert mine.symmetry_source == "models_info" and mine.model(2).symmetric
    assert not mine.model(1).symmetric
    given = BopDataset(tmp_path / "mine", "test", symmetric_ids=[1])
    assert given.model(1).symmetric and not given.model(2).symmetric
    assert {s.obj_id for s in given if s.symmetric} == {1} and set(FIX_OBJS[0]) == {1, 2}
    with pytest.raises(ValueError, match="symmetric_ids"):
        BopDataset(tmp_path / "mine", "test", symmetric_ids="bop")
