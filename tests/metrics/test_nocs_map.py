"""NOCS evaluation on hand-computed cases: sRT pose errors (symmetric classes, mug handle),
matching and AP (incl. ties), mAP with missing classes, tables, JSON and plots."""

import json

import numpy as np
import pytest
from srt_helpers import BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG, rot, srt

from ssconv_jax.metrics.iou3d import iou_3d
from ssconv_jax.metrics.nocs_map import (
    class_mean,
    compute_ap,
    evaluate_nocs,
    match_by_score,
    pose_errors,
    rotation_of,
)


def test_pose_errors_bottle_rotated_about_y_vs_x():
    gt = srt(0.25, rot("x", 20) @ rot("z", -15), (0.05, 0.02, 0.8))
    about_y = gt @ srt(R=rot("y", 36))
    r_err, t_err = pose_errors(about_y, gt, BOTTLE)
    assert r_err == pytest.approx(0.0, abs=1e-5) and t_err == pytest.approx(0.0, abs=1e-12)
    # any angle about y: rotation error 0
    assert pose_errors(gt @ srt(R=rot("y", 47)), gt, CAN)[0] == pytest.approx(0.0, abs=1e-5)
    # the same rotation for an asymmetric class
    assert pose_errors(about_y, gt, CAMERA)[0] == pytest.approx(36.0, abs=1e-9)
    about_x = gt @ srt(R=rot("x", 30), t=(0.0, 0.0, 0.0))
    about_x[:3, 3] += [0.03, 0.0, 0.04]
    r_err, t_err = pose_errors(about_x, gt, BOWL)
    assert r_err == pytest.approx(30.0, abs=1e-9)
    assert t_err == pytest.approx(5.0, abs=1e-9)
    # scale is removed before measuring angles
    assert pose_errors(srt(3.0, rot("z", 12)), srt(0.5), LAPTOP)[0] == pytest.approx(12.0)


def test_pose_errors_mug_handle_visibility():
    gt = srt(0.2, rot("z", 5), (0.0, 0.0, 0.5))
    pred = gt @ srt(R=rot("y", 72))
    assert pose_errors(pred, gt, MUG, handle_visible=True)[0] == pytest.approx(72.0, abs=1e-9)
    assert pose_errors(pred, gt, MUG, handle_visible=False)[0] == pytest.approx(0.0, abs=1e-5)


def test_rotation_of_removes_scale_and_checks_input():
    R = rot("x", 20) @ rot("y", 70)
    np.testing.assert_allclose(rotation_of(srt(0.37, R, (1.0, 2.0, 3.0))), R, atol=1e-12)
    with pytest.raises(ValueError, match="zero"):
        rotation_of(srt(0.0))
    with pytest.raises(ValueError, match="RT"):
        rotation_of(np.eye(3))


def test_class_mean_skips_undefined():
    assert class_mean([1.0, np.nan, 3.0]) == pytest.approx(2.0)
    assert np.isnan(class_mean([np.nan, np.nan])) and np.isnan(class_mean([]))


def test_compute_ap_hand_made_ranking():
    # P = 1, 1/2, 2/3, 1/2, 3/5 at R = 1/4, 1/4, 1/2, 1/2, 3/4; envelope 1, 2/3, 3/5
    ap = compute_ap([0.9, 0.8, 0.7, 0.6, 0.5], [1, 0, 1, 0, 1], n_gt=4)
    assert ap == pytest.approx(0.25 * 1 + 0.25 * 2 / 3 + 0.25 * 3 / 5, abs=1e-12)
    # the envelope: TP, FP, TP, TP has P = 1, 1/2, 2/3, 3/4; the TP at recall 1/2 takes 3/4
    assert compute_ap([4, 3, 2, 1], [1, 0, 1, 1], n_gt=4) == \
        pytest.approx(0.25 * 1 + 0.25 * 3 / 4 + 0.25 * 3 / 4, abs=1e-12)
    # input order does not matter, the scores do
    assert compute_ap([0.5, 0.7, 0.9, 0.6, 0.8], [1, 1, 1, 0, 0], n_gt=4) == pytest.approx(ap)
    assert compute_ap([0.9, 0.1], [1, 1], n_gt=2) == pytest.approx(1.0)
    assert compute_ap([], [], n_gt=3) == 0.0
    assert np.isnan(compute_ap([0.3], [0], n_gt=0))
    with pytest.raises(ValueError, match="n_gt"):
        compute_ap([0.3, 0.2], [1, 1], n_gt=1)


def test_ties_keep_input_order():
    # equal scores: the earlier prediction ranks first (stable sort)
    fp_first = compute_ap([0.9, 0.8, 0.8], [1, 0, 1], n_gt=2)
    assert fp_first == pytest.approx(0.5 * 1 + 0.5 * 2 / 3, abs=1e-12)
    assert compute_ap([0.9, 0.8, 0.8], [1, 1, 0], n_gt=2) == pytest.approx(1.0)
    # matching: two predictions of equal score on one ground truth -> the first one gets it
    pm, gm = match_by_score([[0.6], [0.9]], [0.5, 0.5], 0.5)
    assert pm.tolist() == [0, -1] and gm.tolist() == [0]
    pm, gm = match_by_score([[0.9], [0.6]], [0.5, 0.5], 0.5)
    assert pm.tolist() == [0, -1]


def test_matching_greedy_by_score():
    # A (0.9) takes gt 0 (its best), B (0.8) would prefer gt 0 but only gt 1 is free (IoU 0.2)
    overlaps = [[0.6, 0.5], [0.7, 0.2]]
    pm, gm = match_by_score(overlaps, [0.9, 0.8], 0.5)
    assert pm.tolist() == [0, -1] and gm.tolist() == [0, -1]
    pm, gm = match_by_score(overlaps, [0.9, 0.8], 0.2)  # at or above the threshold
    assert pm.tolist() == [0, 1] and gm.tolist() == [0, 1]
    pm, _ = match_by_score(overlaps, [0.8, 0.9], 0.5)  # B first now
    assert pm.tolist() == [1, 0]
    pm, gm = match_by_score(np.zeros((2, 0)), [0.9, 0.8], 0.5)
    assert pm.tolist() == [-1, -1] and gm.shape == (0,)


def _nocs_results():
    """Image A: bottle (exact up to a y turn) + laptop shifted 2 cm; image B: laptop rotated
    7 deg, a duplicate and a mug false positive (no mug ground truth anywhere); image C: a
    laptop nobody detected."""
    cube = np.full(3, 0.5)  # with s = 0.2: a 10 cm cube
    bottle_scales = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    bottle = srt(0.3, rot("x", 10), (-0.1, 0.0, 0.7))
    laptop_a = srt(0.2, np.eye(3), (0.0, 0.0, 0.6))
    laptop_b = srt(0.2, rot("y", 30), (0.1, 0.1, 0.9))
    laptop_c = srt(0.2, np.eye(3), (0.0, 0.0, 1.0))
    a = {"gt_class_ids": np.array([BOTTLE, LAPTOP]), "gt_RTs": np.stack([bottle, laptop_a]),
         "gt_scales": np.stack([bottle_scales, cube]), "gt_handle_visibility": np.array([1, 1]),
         "pred_class_ids": np.array([LAPTOP, BOTTLE]),
         "pred_RTs": np.stack([srt(0.2, np.eye(3), (0.02, 0.0, 0.6)), bottle @ srt(R=rot("y", 90))]),
         "pred_scales": np.stack([cube, bottle_scales]), "pred_scores": np.array([0.8, 0.9])}
    b = {"gt_class_ids": np.array([LAPTOP]), "gt_RTs": laptop_b[None], "gt_scales": cube[None],
         "gt_handle_visibility": np.array([1]), "pred_class_ids": np.array([MUG, LAPTOP, LAPTOP]),
         "pred_RTs": np.stack([laptop_b, laptop_b, laptop_b @ srt(R=rot("z", 7))]),
         "pred_scales": np.stack([cube, cube, cube]), "pred_scores": np.array([0.95, 0.1, 0.7])}
    c = {"gt_class_ids": np.array([LAPTOP]), "gt_RTs": laptop_c[None], "gt_scales": cube[None],
         "gt_handle_visibility": np.array([1]), "pred_class_ids": np.zeros(0, int),
         "pred_RTs": np.zeros((0, 4, 4)), "pred_scales": np.zeros((0, 3)),
         "pred_scores": np.zeros(0)}
    return [a, b, c]


def test_evaluate_nocs_hand_computed(tmp_path):
    results = _nocs_results()
    # the premises of the hand computation
    b = results[1]
    rotated = iou_3d(b["gt_RTs"][0], b["gt_scales"][0], b["pred_RTs"][2], b["pred_scales"][2])
    assert 0.75 < rotated < 1.0
    ev = evaluate_nocs(results)
    names = list(ev.class_names)
    assert names == ["bottle", "bowl", "camera", "can", "laptop", "mug"]
    L, Bo = names.index("laptop"), names.index("bottle")
    assert ev.n_gt.tolist() == [1, 0, 0, 0, 3, 0] and ev.n_pred.tolist() == [1, 0, 0, 0, 3, 1]
    # laptop, by score: A (IoU 2/3, r 0, t 2 cm), B (IoU ~0.9, r 7, t 0), duplicate (FP); 3 gts
    assert ev.ap["IoU25"][L] == pytest.approx(2 / 3) and ev.ap["IoU50"][L] == pytest.approx(2 / 3)
    assert ev.ap["IoU75"][L] == pytest.approx(1 / 3 * 1 / 2)  # FP, TP, FP
    # pose on the 2 pairs matched at IoU 0.1; t_err 2 cm passes "2 cm" (at or below)
    assert ev.n_pose_pairs[L] == 2
    assert ev.ap["5deg2cm"][L] == pytest.approx(0.5) and ev.ap["5deg5cm"][L] == pytest.approx(0.5)
    assert ev.ap["10deg2cm"][L] == pytest.approx(1.0) and ev.ap["10deg5cm"][L] == pytest.approx(1.0)
    for key in ev.ap:
        assert ev.ap[key][Bo] == pytest.approx(1.0)
        for cls in ("bowl", "camera", "can", "mug"):  # no ground truth: undefined, left out
            assert np.isnan(ev.ap[key][names.index(cls)])
    assert ev.mAP["IoU25"] == pytest.approx((1 + 2 / 3) / 2)
    assert ev.mAP["IoU75"] == pytest.approx((1 + 1 / 6) / 2)
    assert ev.mAP["5deg2cm"] == pytest.approx(0.75) and ev.mAP["10deg5cm"] == pytest.approx(1.0)
    # the curves pass through the tabulated points
    assert ev.curves["iou"][L][list(ev.curves["iou_grid"]).index(0.75)] == \
        pytest.approx(ev.ap["IoU75"][L])
    assert ev.curves["deg"][L][5] == pytest.approx(0.5) and ev.curves["deg"][L][7] == 1.0
    # every prediction and ground truth in the pose AP: denominator 3, the duplicate is a FP
    ev_all = evaluate_nocs(results, pose_on_matches=False)
    assert ev_all.ap["5deg2cm"][L] == pytest.approx(1 / 3)
    assert ev_all.ap["10deg2cm"][L] == pytest.approx(2 / 3)
    # legacy IoU: laptop A becomes 0.939 (a TP at 0.75), B stays above 0.75
    ev_legacy = evaluate_nocs(results, iou_method="legacy")
    assert ev_legacy.ap["IoU75"][L] == pytest.approx(2 / 3)
    assert ev_legacy.ap["IoU50"][L] == pytest.approx(ev.ap["IoU50"][L])
    # outputs
    table = ev.table()
    assert "| laptop | 3 | 66.7 | 66.7 | 16.7 | 50.0 | 50.0 | 100.0 | 100.0 |" in table
    assert "| mug | 0 | - |" in table and "**58.3**" in table
    d = json.loads(ev.to_json(tmp_path / "eval.json"))
    assert d["mAP"]["IoU75"] == pytest.approx(7 / 12) and d["ap"]["can"]["IoU25"] is None
    assert json.loads((tmp_path / "eval.json").read_text()) == d
    png = ev.plot(tmp_path / "ap.png")
    assert png.stat().st_size > 1000


def test_evaluate_nocs_bad_input():
    results = _nocs_results()
    bad = dict(results[0], pred_scores=np.array([0.5]))
    with pytest.raises(ValueError, match=r"results\[0\]: pred_scores"):
        evaluate_nocs([bad])
    with pytest.raises(ValueError, match="missing keys"):
        evaluate_nocs([{"gt_class_ids": [1]}])
    with pytest.raises(ValueError, match="iou_method"):
        evaluate_nocs(results, iou_method="gIoU")
