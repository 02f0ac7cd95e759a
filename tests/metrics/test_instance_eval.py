"""evaluate_predictor on a BOP dataset written by an independent tool chain (tests/foreign_bop.py):
oracle, rotated and translated predictors against hand-computed ADD / ADD-S."""

import json
import os
import shutil
import time

import numpy as np
import pytest
from foreign_bop import OBJ_BOX, OBJ_CUBE, axis_angle, write_cube_bop_dataset
from PIL import Image

from ssconv_jax.data.batching import load_samples
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.data.sample import EmptySampleError
from ssconv_jax.metrics import pose as metrics
from ssconv_jax.metrics.instance_eval import EvalResult, evaluate_predictor


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    return write_cube_bop_dataset(tmp_path_factory.mktemp("foreign") / "cubes", n_images=3)


@pytest.fixture(scope="module")
def samples(foreign):
    return load_samples(BopDataset(foreign.root, "test"))


def oracle(batch):
    return batch["R"], batch["t"]


def fixture_vertices_m(foreign, obj_id):
    return foreign.objects[obj_id]["vertices_mm"] / 1000.0


def own_add(R, t, R_gt, t_gt, pts):
    """ADD computed here: loop over points, no metrics module."""
    return np.mean([np.linalg.norm((R @ p + t) - (R_gt @ p + t_gt)) for p in pts])


def own_adds(R, t, R_gt, t_gt, pts):
    """ADD-S by a full distance matrix."""
    est, gt = pts @ R.T + t, pts @ R_gt.T + t_gt
    d = np.linalg.norm(gt[:, None, :] - est[None, :, :], axis=-1)
    return d.min(axis=1).mean()


def rows_by_key(result):
    return {(r["im_id"], r["gt_id"]): r for r in result.rows}


def test_oracle_is_perfect(foreign, samples):
    res = evaluate_predictor(oracle, samples, batch_size=4, progress=False)
    assert isinstance(res, EvalResult)
    assert len(res.rows) == len(foreign.gt) == 6
    assert sorted(rows_by_key(res)) == sorted((g["im_id"], g["gt_id"]) for g in foreign.gt)
    assert res.mean_accuracy == 1.0 and res.per_object["overall"] == 1.0
    assert set(res.per_object["per_object"]) == {OBJ_BOX, OBJ_CUBE}
    assert res.column("error").max() < 1e-9
    assert res.column("t_err_m").max() < 1e-9
    assert res.column("r_err_deg").max() < 0.1  # arccos near 1 of float32 rotations
    for o in (OBJ_BOX, OBJ_CUBE):
        assert f"| {o} |" in res.table
    assert "**100.0**" in res.table
    metric = {r["obj_id"]: r["metric"] for r in res.rows}
    assert metric == {OBJ_BOX: "ADD", OBJ_CUBE: "ADD-S"}


def rotated(deg, axis=(0.3, -0.5, 0.8)):
    Rd = axis_angle(axis, deg)

    def predict(batch):
        return np.einsum("ij,bjk->bik", Rd, batch["R"]), batch["t"]

    return predict, Rd


def test_30_degrees_is_wrong_and_matches_hand_computed_add(foreign, samples):
    predict, Rd = rotated(30.0)
    res = evaluate_predictor(predict, samples, batch_size=4, progress=False)
    for r in res.rows:
        g = foreign.gt_pose(r["im_id"], r["gt_id"])
        pts = fixture_vertices_m(foreign, r["obj_id"])
        args = (Rd @ g["R"], g["t_m"], g["R"], g["t_m"], pts)
        assert r["r_err_deg"] == pytest.approx(30.0, abs=0.05)
        assert r["t_err_m"] < 1e-6
        if r["obj_id"] == OBJ_BOX:
            assert r["error"] == pytest.approx(own_add(*args), rel=1e-5)
            assert not r["correct"]
        else:  # ADD-S forgives any rotation of a cube (about 0.06 d here): compare values only
            assert r["error"] == pytest.approx(own_adds(*args), rel=1e-5)
            assert r["error"] < own_add(*args)
            assert r["correct"] == (own_adds(*args) < 0.1 * foreign.objects[OBJ_CUBE]["diameter_mm"]
                                    / 1000.0)
    assert res.per_object["per_object"][OBJ_BOX]["accuracy"] == 0.0


def test_symmetry_of_the_cube_is_forgiven_by_adds(foreign, samples):
    S = axis_angle((0, 0, 1), 90.0)  # listed in the cube's symmetries_discrete

    def predict(batch):
        return np.einsum("bij,jk->bik", batch["R"], S), batch["t"]

    res = evaluate_predictor(predict, samples, batch_size=4, progress=False)
    for r in res.rows:
        assert r["r_err_deg"] == pytest.approx(90.0, abs=0.05)
        if r["obj_id"] == OBJ_CUBE:
            assert r["correct"] and r["error"] < 1e-6
        else:
            assert not r["correct"]


@pytest.mark.parametrize("frac, ok", [(0.05, True), (0.15, False)])
def test_translation_threshold(foreign, samples, frac, ok):
    u = np.array([0.48, -0.6, 0.64])  # unit vector

    def predict(batch):
        return batch["R"], batch["t"] + frac * batch["diameter"][:, None] * u

    res = evaluate_predictor(predict, samples, batch_size=4, progress=False)
    for r in res.rows:
        d = r["diameter"]
        assert r["t_err_m"] == pytest.approx(frac * d, rel=1e-5)
        g = foreign.gt_pose(r["im_id"], r["gt_id"])
        pts = fixture_vertices_m(foreign, r["obj_id"])
        t_est = g["t_m"] + frac * d * u
        if r["obj_id"] == OBJ_BOX:  # ADD of a pure translation is its length
            assert r["error"] == pytest.approx(frac * d, rel=1e-5)
            assert r["correct"] is ok
        else:
            assert r["error"] == pytest.approx(own_adds(g["R"], t_est, g["R"], g["t_m"], pts),
                                               rel=1e-4, abs=1e-7)
            assert r["error"] <= frac * d * (1 + 1e-6)
            assert r["correct"] == (r["error"] < 0.1 * d)
    assert res.per_object["per_object"][OBJ_BOX]["accuracy"] == (1.0 if ok else 0.0)


def test_scores_use_all_model_points_and_padding_is_ignored(foreign, samples):
    predict, _ = rotated(20.0)
    calls = []

    def predict_nan_padding(batch):
        calls.append(len(batch["valid"]))
        R, t = predict(batch)
        R, t = R.copy(), t.copy()
        R[~batch["valid"]] = np.nan  # padding rows must not be looked at
        return R, t

    a = evaluate_predictor(predict_nan_padding, samples, batch_size=4, n_model_points=7,
                           progress=False)
    b = evaluate_predictor(predict, samples, batch_size=6, n_model_points=300, progress=False)
    assert calls == [4, 4]
    np.testing.assert_allclose(a.column("error"), b.column("error"), rtol=1e-7)
    assert len(samples[0].model_points) == len(foreign.objects[samples[0].obj_id]["vertices_mm"])


def test_reads_a_dataset_directly_and_jax_predictor_throughput(foreign):
    import jax
    import jax.numpy as jnp

    @jax.jit
    def predict(batch):
        return jnp.asarray(batch["R"]), jnp.asarray(batch["t"]) + 0.0

    ds = BopDataset(foreign.root, "test")
    res = evaluate_predictor(lambda b: predict({"R": b["R"], "t": b["t"]}), ds, batch_size=2,
                             n_points=64, progress=True)
    assert res.mean_accuracy == 1.0 and len(res.rows) == 6
    tp = res.throughput
    assert tp["n_batches"] == 3 and tp["n_predicted"] == 6
    assert tp["samples_per_s"] > 0 and tp["samples_per_s_with_first"] > 0
    assert tp["first_batch_s"] > 0 and tp["predict_s"] >= tp["first_batch_s"]
    assert all(r["time"] > 0 for r in res.rows)


def test_bop_csv_and_json(foreign, samples, tmp_path):
    predict, Rd = rotated(10.0)
    res = evaluate_predictor(predict, samples, batch_size=4, progress=False)
    res.write_bop_csv(tmp_path / "res.csv")
    back = metrics.read_bop_csv(tmp_path / "res.csv")
    assert len(back) == len(res.rows)
    times = {}
    for r, b in zip(res.rows, back, strict=True):
        assert (b["scene_id"], b["im_id"], b["obj_id"]) == (r["scene_id"], r["im_id"], r["obj_id"])
        np.testing.assert_allclose(b["R"], r["R"], atol=1e-12)
        np.testing.assert_allclose(b["t"], r["t"], atol=1e-12)
        times.setdefault(b["im_id"], set()).add(b["time"])
    assert all(len(v) == 1 for v in times.values())  # one time per image, as BOP requires
    res.to_json(tmp_path / "res.json")
    doc = json.loads((tmp_path / "res.json").read_text())
    assert doc["summary"]["mean_accuracy"] == res.mean_accuracy
    assert set(doc["summary"]["per_object"]) == {str(OBJ_BOX), str(OBJ_CUBE)}
    assert len(doc["rows"]) == 6 and np.asarray(doc["rows"][0]["R"]).shape == (3, 3)
    assert doc["table"] == res.table
    s = res.summary()
    assert s["n_samples"] == 6 and s["mean_r_err_deg"] == pytest.approx(10.0, abs=0.05)


def test_bad_inputs_and_outputs(samples):
    with pytest.raises(ValueError, match="samples_or_dataset"):
        evaluate_predictor(oracle, [], progress=False)
    with pytest.raises(ValueError, match="batch_size"):
        evaluate_predictor(oracle, samples, batch_size=0, progress=False)
    bad = [
        (lambda b: (b["R"][:, :2], b["t"]), r"predict_fn: returned R of shape \(4, 2, 3\)"),
        (lambda b: (b["R"], b["t"][:1]), r"predict_fn: returned t of shape \(1, 3\)"),
        (lambda b: (b["R"], np.where(b["valid"][:, None], np.nan, b["t"])),
         "predict_fn: returned NaN or inf in t for 4 sample"),
        (lambda b: (2.0 * b["R"], b["t"]), "predict_fn: returned R that is not a rotation"),
        (lambda b: b["R"], "predict_fn: must return"),
        (lambda b: (b["R"], b["t"], np.ones(3)), "predict_fn: returned score of shape"),
    ]
    for fn, message in bad:
        with pytest.raises(ValueError, match=message):
            evaluate_predictor(fn, samples, batch_size=4, progress=False)


def test_empty_masks(foreign, tmp_path):
    root = tmp_path / "cubes"
    shutil.copytree(foreign.root, root)
    mpath = os.path.join(root, "test", f"{foreign.scene_id:06d}", "mask_visib", "000001_000000.png")
    Image.fromarray(np.zeros((foreign.size[1], foreign.size[0]), np.uint8)).save(mpath)
    ds = BopDataset(root, "test")
    with pytest.raises(EmptySampleError):
        evaluate_predictor(oracle, ds, batch_size=4, progress=False)
    skip = evaluate_predictor(oracle, ds, batch_size=4, progress=False, on_empty="skip")
    assert len(skip.rows) == 5 and skip.skipped == [(1, 1, 10, 0)] and skip.mean_accuracy == 1.0
    fail = evaluate_predictor(oracle, ds, batch_size=4, progress=False, on_empty="fail")
    assert len(fail.rows) == 6
    row = rows_by_key(fail)[(1, 0)]
    assert not row["predicted"] and not row["correct"] and row["error"] == np.inf
    assert fail.per_object["per_object"][OBJ_CUBE]["accuracy"] == pytest.approx(2 / 3)
    fail.write_bop_csv(tmp_path / "r.csv")
    assert len(metrics.read_bop_csv(tmp_path / "r.csv")) == 5
    fail.to_json(tmp_path / "r.json")  # inf / NaN become null
    assert json.loads((tmp_path / "r.json").read_text())["rows"][2]["error"] is None


def test_batches_in_flight_give_the_same_rows_in_order(samples):
    """Two batches at once on threads: the same rows in dataset order as one after the other;
    a bad output of a later batch is still reported, naming predict_fn."""
    predict, _ = rotated(12.0)
    calls = []

    def slow(batch):
        calls.append(int(batch["im_id"][0]))
        time.sleep(0.05 if len(calls) % 2 else 0.0)  # uneven: a later batch may finish first
        return predict(batch)

    one = evaluate_predictor(predict, samples, batch_size=1, progress=False)
    two = evaluate_predictor(slow, samples, batch_size=1, progress=False, in_flight=2)
    assert len(calls) == len(samples) == 6
    assert [(r["im_id"], r["gt_id"]) for r in two.rows] == [(r["im_id"], r["gt_id"]) for r in one.rows]
    for key in ("error", "r_err_deg", "t_err_m", "correct"):
        np.testing.assert_array_equal(two.column(key), one.column(key))
    assert two.throughput["in_flight"] == 2 and one.throughput["in_flight"] == 1
    assert two.throughput["samples_per_s"] > 0 and two.throughput["n_batches"] == 6

    def nan_in_image_2(batch):
        R, t = predict(batch)
        return (R * np.nan, t) if int(batch["im_id"][0]) == 2 else (R, t)

    assert 2 in [r["im_id"] for r in one.rows[2:]]  # not the first batch, which runs alone
    with pytest.raises(ValueError, match="predict_fn: returned NaN"):
        evaluate_predictor(nan_in_image_2, samples, batch_size=1, progress=False, in_flight=2)
    with pytest.raises(ValueError, match="in_flight"):
        evaluate_predictor(predict, samples, progress=False, in_flight=0)
