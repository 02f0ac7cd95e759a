"""The BOP results file and lost detections of evaluate_predictor, on the real-spec BOP fixture
of tests/data/conftest.py. The CSV is parsed with bop_toolkit's rules, re-implemented here from
``bop_toolkit_lib/inout.py`` (load_bop_results) and ``scripts/eval_bop19_pose.py`` (file name,
per-image time check), not imported."""

import json
import os
import re

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.metrics.instance_eval import bop_csv_name, evaluate_predictor
from tests.data.conftest import write_bop_fixture

BOP_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def bop_toolkit_parse(path):
    """bop_toolkit's reading of a results file: the name gives method / dataset / split
    (split at "_" then "-"), the first line may be the header, every other line has 7 comma
    separated fields, R 9 and t 3 space-separated floats, and one time per image."""
    name = os.path.basename(path)
    assert re.fullmatch(r"[^_.]+_[^_.\-]+-[^_.]+(-[^_.]+)?\.csv", name), name
    method, rest = name.split(".")[0].split("_")
    dataset, split = rest.split("-")[:2]
    with open(path, newline="") as fh:
        text = fh.read()
    assert "\r" not in text and text.endswith("\n")
    lines = text.split("\n")[:-1]
    assert lines[0] == BOP_HEADER
    ests, times = [], {}
    for line in lines[1:]:
        elems = line.split(",")
        assert len(elems) == 7, line
        R = [float(x) for x in elems[4].split()]
        t = [float(x) for x in elems[5].split()]
        assert len(R) == 9 and len(t) == 3, line
        key = (int(elems[0]), int(elems[1]))
        times.setdefault(key, float(elems[6]))
        assert times[key] == float(elems[6]), f"time differs within image {key}"
        ests.append({"scene_id": key[0], "im_id": key[1], "obj_id": int(elems[2]),
                     "score": float(elems[3]), "R": np.reshape(R, (3, 3)),
                     "t": np.asarray(t)})
    return {"method": method, "dataset": dataset, "split": split, "ests": ests}


def oracle(batch):
    return batch["R"], batch["t"]


@pytest.fixture
def lmo(tmp_path):
    return write_bop_fixture(tmp_path / "lmo")


def test_csv_follows_bop_toolkit_rules(lmo, tmp_path):
    ds = BopDataset(lmo, "test")
    res = evaluate_predictor(oracle, ds, batch_size=3, progress=False)
    name = bop_csv_name("ss_conv", lmo, "test")
    assert name == "ssconv_lmo-test.csv"
    res.write_bop_csv(tmp_path / name)
    parsed = bop_toolkit_parse(tmp_path / name)
    assert (parsed["method"], parsed["dataset"], parsed["split"]) == ("ssconv", "lmo", "test")
    assert len(parsed["ests"]) == 4
    for est, s in zip(parsed["ests"], ds, strict=True):
        np.testing.assert_allclose(est["R"], s.R, atol=1e-6)
        np.testing.assert_allclose(est["t"], 1000.0 * s.t, atol=1e-3)  # mm
    # a split type is "-<type>", the way bop_toolkit names test_primesense, train_pbr
    assert bop_csv_name("m", "tless", "test_primesense") == "m_tless-test-primesense.csv"
    assert bop_csv_name("m", "/data/my_objs/", "train_pbr") == "m_myobjs-train-pbr.csv"
    with pytest.raises(ValueError, match="method"):
        bop_csv_name("_", "lm", "test")


def lose_one(root):
    """Empty the visible mask of image 1, annotation 0 (object 2): a lost detection."""
    path = os.path.join(root, "test", "000048", "mask_visib", "000001_000000.png")
    Image.fromarray(np.zeros((60, 80), np.uint8)).save(path)


def test_lost_detections_exclude_and_fail(lmo, tmp_path):
    lose_one(lmo)
    ds = BopDataset(lmo, "test")
    names = {1: "obj 1", 2: "obj 2"}
    excl = evaluate_predictor(oracle, ds, batch_size=4, progress=False, on_empty="exclude",
                              names=names)
    fail = evaluate_predictor(oracle, ds, batch_size=4, progress=False, on_empty="fail",
                              names=names)
    for res in (excl, fail):
        assert len(res.rows) == 4 and [r["predicted"] for r in res.rows].count(False) == 1
        assert res.summary()["n_lost"] == 1 and res.per_object["lost"] == {2: 1}
        assert res.per_object["per_object"][2]["lost"] == 1
    # exclude: the lost sample is not in the denominator; fail: it is, as wrong
    assert excl.per_object["per_object"][2] == {"accuracy": 1.0, "count": 1,
                                                "mean_error": pytest.approx(0.0, abs=1e-6),
                                                "lost": 1}
    assert fail.per_object["per_object"][2]["accuracy"] == 0.5
    assert fail.per_object["per_object"][2]["count"] == 2
    assert "| 2 | obj 2 | 1 | 1 | 100.0 |" in excl.table
    assert "| 2 | obj 2 | 2 | 1 | 50.0 |" in fail.table
    assert "excluded from n" in excl.table and "counted as wrong" in fail.table
    excl.to_json(tmp_path / "results.json")
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["summary"]["n_lost"] == 1 and doc["summary"]["lost_mode"] == "exclude"
    assert [r["predicted"] for r in doc["rows"]].count(False) == 1
    fail.write_bop_csv(tmp_path / "m_lmo-test.csv")
    assert len(bop_toolkit_parse(tmp_path / "m_lmo-test.csv")["ests"]) == 3  # lost: no line


def test_all_lost_and_excluded_is_an_error(lmo):
    ds = BopDataset(lmo, "test", obj_ids=[2])
    lose_one(lmo)
    path = os.path.join(lmo, "test", "000048", "mask_visib", "000000_000001.png")
    Image.fromarray(np.zeros((60, 80), np.uint8)).save(path)
    with pytest.raises(ValueError, match="all 2 samples were lost"):
        evaluate_predictor(oracle, ds, batch_size=2, progress=False, on_empty="exclude",
                           names={2: "obj 2"})
