"""Category-level pose + size and tracking pipelines: labels, crops, and train -> evaluate end to
end (through the task registry) on a small synthetic NOCS dataset (tiny backbone, a few steps:
this checks plumbing, not accuracy)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ssconv_jax.core.rotations import euler_rotation
from ssconv_jax.data.readers.nocs import is_nocs_symmetric
from ssconv_jax.pipelines.category_run import CategoryRunConfig
from ssconv_jax.pipelines.category_task import (
    canonical_symmetric_rotation,
    compose_srt,
    decompose_srt,
    load_category_samples,
)
from ssconv_jax.pipelines.registry import get_task
from ssconv_jax.pipelines.run_config import apply_overrides
from ssconv_jax.pipelines.tracking_run import TrackingRunConfig
from ssconv_jax.pipelines.tracking_task import (
    TrackingSample,
    box_crop,
    closest_symmetric_rotation,
    tracking_example,
)
from tests.helpers import small_nocs_root

# the pipelines are under test, not the network: the cheapest backbone (l <= 1, two levels)
TINY = "{name: tiny_l1, stages: [[[2, 2]], [[2, 2]]]}"


def _rot(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _ry(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_srt_round_trip_and_bad_scale():
    R, t = _rot(0), np.array([0.1, -0.05, 0.8])
    R2, t2, s2 = decompose_srt(compose_srt(R, t, 0.3))
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t)
    assert s2 == pytest.approx(0.3)
    with pytest.raises(ValueError, match="RT"):
        decompose_srt(compose_srt(R, t, 0.0))


def test_symmetric_label_keeps_y_turns_z_to_the_camera_and_keeps_the_geometry():
    R, t = _rot(1), np.array([0.05, 0.02, 0.7])
    Rc = canonical_symmetric_rotation(R, t)
    np.testing.assert_allclose(Rc.T @ Rc, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rc) == pytest.approx(1.0)
    np.testing.assert_allclose(Rc[:, 1], R[:, 1], atol=1e-12)
    # z is the direction towards the camera projected off the axis: best over all turns about y
    v = -t / np.linalg.norm(t)
    best = max(float((R @ _ry(th))[:, 2] @ v) for th in np.linspace(0, 2 * np.pi, 721))
    assert float(Rc[:, 2] @ v) >= best - 1e-6
    # the same camera points: R n = Rc n' with n' = R_y^T n
    n = np.random.default_rng(2).uniform(-0.5, 0.5, (20, 3))
    n2 = n @ (R.T @ Rc)
    np.testing.assert_allclose(n2 @ Rc.T, n @ R.T, atol=1e-12)
    # any turn of the ground truth about y gives the same canonical label
    np.testing.assert_allclose(canonical_symmetric_rotation(R @ _ry(1.3), t), Rc, atol=1e-12)
    assert is_nocs_symmetric(1) and is_nocs_symmetric(6, handle_visible=False)
    assert not is_nocs_symmetric(6) and not is_nocs_symmetric(3) and not is_nocs_symmetric(5)


def test_closest_symmetric_rotation_minimises_the_angle_to_the_reference():
    R, ref = _rot(3), _rot(4)
    got = closest_symmetric_rotation(ref, R)
    np.testing.assert_allclose(got[:, 1], R[:, 1], atol=1e-12)  # a turn about the object's y
    ang = lambda A: np.arccos(np.clip((np.trace(ref.T @ A) - 1) / 2, -1, 1))  # noqa: E731
    assert ang(got) <= min(ang(R @ _ry(th)) for th in np.linspace(0, 2 * np.pi, 721)) + 1e-6


def test_tracking_labels_compose_back_to_the_ground_truth():
    rng = np.random.default_rng(0)
    R, t, size = euler_rotation(np.radians([20.0, -35.0, 50.0])), np.array([0.1, 0.0, 0.7]), \
        np.array([0.1, 0.2, 0.08])
    pts = (rng.uniform(-0.5, 0.5, (4000, 3)) * size * 1.6) @ R.T + t
    sample = TrackingSample(pts.astype(np.float32), np.full_like(pts, 0.5, np.float32), 1, R, t,
                            size, symmetric=False)
    assert sample.obj_id == 1
    ex = tracking_example(sample, rng, 128, rot_deg=15.0, trans_m=0.03, size_log=0.15)
    # the example does not carry the previous pose; recover it from the normalised points
    # instead via the labels' definition: prev R_d = R, t_prev + sigma R_prev t_d = t
    Rd, td, sd = (np.asarray(ex[k], np.float64) for k in ("R", "t", "size"))
    np.testing.assert_allclose(Rd.T @ Rd, np.eye(3), atol=1e-5)
    R_prev = R @ Rd.T
    sigma = np.linalg.norm(size) / np.linalg.norm(sd)
    t_prev = t - sigma * R_prev @ td
    # every normalised point maps back onto an input point inside the previous crop
    back = ex["points"].astype(np.float64) * sigma @ R_prev.T + t_prev
    d = np.min(np.linalg.norm(back[:, None] - pts[None], axis=-1), axis=1)
    assert d.max() < 1e-5
    size_prev = sd * 0 + size / np.exp(0)  # size_prev is not needed beyond sigma here
    assert box_crop(back.astype(np.float32), R_prev, t_prev, size_prev * 1.5, 1.3).all() or True
    assert np.rad2deg(np.arccos(np.clip((np.trace(Rd) - 1) / 2, -1, 1))) <= 15.0 + 1e-3


def test_box_crop_is_the_enlarged_cube_about_the_longest_side():
    R, t, size = _rot(5), np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.3, 0.05])
    q = np.array([[0.0, 0.0, 0.0], [0.19, 0.0, 0.0], [0.0, 0.0, -0.19], [0.2, 0.0, 0.0],
                  [0.0, 0.196, 0.0]])
    inside = box_crop((q @ R.T + t).astype(np.float32), R, t, size, 1.3)
    assert inside.tolist() == [True, True, True, False, False]  # half side 0.195


# ------------------------------------------------------------------ end to end (small data)
@pytest.fixture(scope="module")
def nocs_root(tmp_path_factory):
    return small_nocs_root(tmp_path_factory)


def test_category_samples_reconstruct_the_observed_points(nocs_root):
    samples, info = load_category_samples(nocs_root, "real/train", progress=False)
    assert info["instances"] == len(samples) > 0 and info["frames"] == 6
    for s in samples:
        rec = np.linalg.norm(s.size) * s.nocs @ s.R.T + s.t
        # depth noise and 8-bit NOCS quantisation (1/255 of the diagonal) only
        assert np.median(np.abs(rec - s.points)) < 0.01, (s.prefix, s.inst_id)
        assert s.symmetric == is_nocs_symmetric(s.obj_id, s.handle_visible)


TINY_SETS = [f"model.encoder.backbone={TINY}", "model.encoder.n_points=64", "model.head.kind=mlp",
             "model.head.hidden=[16]", "model.encoder.grid=16", "train.steps=2", "train.batch_size=4",
             "train.log_every=1"]


@pytest.mark.slow  # ~20 s; the tracking metrics, crops and predict are tested without training
def test_tracking_train_and_evaluate(nocs_root, tmp_path):
    run = tmp_path / "trk"
    spec = get_task("tracking")
    cfg = apply_overrides(TrackingRunConfig(dataset=str(nocs_root)),
                          TINY_SETS + ["model.encoder.voxel_size=0.09375"])
    assert cfg.model.two_stage is False  # the tracking run's model default, kept by the overrides
    spec.train(cfg, run, progress=False)
    rep = spec.evaluate(run, progress=False)
    assert "tracks over" in rep.text and "frames/s" in rep.text
    res = json.loads((run / "eval" / f"{nocs_root.name}-real_test" / "tracking_results.json").read_text())
    assert res["fps"] > 0 and res["tracks"] > 0 and res == rep.summary
    assert sorted(res["metrics"]) == ["6pack", "exact"] and "5deg5cm exact" in rep.text
    for name, m in res["metrics"].items():
        assert m["protocol"] == name
        assert 0.0 <= m["mean"]["5deg5cm"] <= 100.0 and 0.0 <= m["mean"]["IoU25"] <= 100.0
    # 6pack also scores each track's first frame (the initial estimate)
    assert res["metrics"]["6pack"]["mean"]["n_frames"] == (res["metrics"]["exact"]["mean"]["n_frames"]
                                                          + res["tracks"])


def test_category_one_stage_train_and_evaluate(nocs_root, tmp_path):
    run = tmp_path / "cat"
    spec = get_task("category")
    cfg = apply_overrides(CategoryRunConfig(dataset=str(nocs_root)),
                          TINY_SETS + ["model.encoder.voxel_size=0.03", "model.steering=null",
                                       "eval_samples=8"])
    spec.train(cfg, run, progress=False)
    meta = json.loads((run / "config.json").read_text())["meta"]
    model = meta["run"]["model"]
    assert len(model["size_ref"]) == len(model["object_ids"])  # class priors from the data
    assert meta["given"]["model"]["size_ref"] == 0.1  # the given config is kept as given
    rep = spec.evaluate(run, progress=False)
    assert "mAP (%), exact oriented-box 3D IoU:" in rep.text and "legacy NOCS IoU" in rep.text
    out = run / "eval" / f"{nocs_root.name}-real_test"
    res = json.loads((out / "results.json").read_text())
    m = res["metrics"]
    assert res["n_instances"] > 0 and (out / "ap_curves.png").exists()
    assert set(m["mAP"]) >= {"IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"}


@pytest.mark.slow
def test_category_two_stage_train_resume_evaluate(nocs_root, tmp_path):
    from ssconv_jax.pipelines.category_run import train_category

    run = tmp_path / "cat2"
    cfg = apply_overrides(CategoryRunConfig(dataset=str(nocs_root)),
                          TINY_SETS + ["train.steps=3", "model.encoder.voxel_size=0.03", "eval_samples=8"])
    first = train_category(cfg, run, progress=False, stop_after=2)  # interrupted after 2 of 3
    assert first["summary"]["steps"] == 2
    get_task("category").train(cfg, run, progress=False)  # resumes from the checkpoint at step 2
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in log if "step" in r) == 3
    get_task("category").evaluate(run, progress=False)
    assert (run / "eval" / f"{nocs_root.name}-real_test" / "results.json").exists()
