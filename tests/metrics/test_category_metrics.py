"""Category-level metrics on hand-computed cases: IoU (exact / aabb / legacy), symmetric classes,
pose errors, matching and AP (incl. ties), NOCS mAP with missing classes, tracking."""

import json

import numpy as np
import pytest

from ssconv_jax.metrics.category import (
    box_corners,
    class_iou,
    compute_ap,
    evaluate_nocs,
    iou_3d,
    iou_3d_aabb,
    iou_3d_nocs_legacy,
    match_by_score,
    pose_errors,
    rotation_y,
    tracking_metrics,
)

BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = 1, 2, 3, 4, 5, 6


def rot(axis, deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def srt(s=1.0, R=None, t=(0.0, 0.0, 0.0)):
    out = np.eye(4)
    out[:3, :3] = s * (np.eye(3) if R is None else np.asarray(R))
    out[:3, 3] = t
    return out


CUBE = np.full(3, 0.1)  # a 10 cm cube with s = 1


def test_box_corners_order_and_extent():
    c = box_corners([2.0, 4.0, 6.0])
    assert c.shape == (8, 3)
    np.testing.assert_array_equal(c[0], [1, 2, 3])
    np.testing.assert_array_equal(c[1], [1, 2, -3])
    np.testing.assert_array_equal(c[7], [-1, -2, -3])
    assert len({tuple(r) for r in c}) == 8


def test_shifted_cube_exact_aabb_legacy():
    a = srt(t=(0.0, 0.0, 0.6))
    b = srt(t=(0.02, 0.0, 0.6))
    # exact: overlap 8 x 10 x 10 cm^3, union 2000 - 800 - ... = 1200
    assert iou_3d(a, CUBE, b, CUBE) == pytest.approx(800 / 1200, abs=1e-12)
    assert iou_3d_aabb(a, CUBE, b, CUBE) == pytest.approx(2 / 3, abs=1e-12)
    # legacy by hand: per corner "interval" [min(x, y, z), max(x, y, z)] = [min(x, y), z]
    # (z >= 0.55 exceeds |x|, |y|). Box 1 corners (x, y signs ++, -+, +-, --; z 0.65 / 0.55):
    # lo = 0.05 for ++ else -0.05. Box 2 (x + 0.02): lo = 0.05 (++), -0.03 (-+), -0.05 (+-, --).
    # Intersection lo = max(lo1, lo2) = box 2's, so inter = box 2's product and
    # IoU = prod2 / prod1 = (0.65 + 0.03)(0.55 + 0.03) / ((0.65 + 0.05)(0.55 + 0.05)).
    legacy = (0.68 * 0.58) / (0.70 * 0.60)
    assert legacy == pytest.approx(0.939, abs=5e-4)
    assert iou_3d_nocs_legacy(a, CUBE, b, CUBE) == pytest.approx(legacy, abs=1e-12)
    # legacy depends on where the pair is; the true IoU does not
    far = srt(t=(0.0, 0.0, 2.0)), srt(t=(0.02, 0.0, 2.0))
    assert iou_3d(*far[:1], CUBE, far[1], CUBE) == pytest.approx(2 / 3, abs=1e-12)
    assert abs(iou_3d_nocs_legacy(far[0], CUBE, far[1], CUBE) - legacy) > 0.03


def test_axis_aligned_boxes_exact_equals_aabb():
    rng = np.random.default_rng(0)
    for _ in range(10):
        s1, s2 = rng.uniform(0.05, 0.3, 3), rng.uniform(0.05, 0.3, 3)
        a, b = srt(t=rng.normal(0, 0.05, 3)), srt(t=rng.normal(0, 0.05, 3))
        assert iou_3d(a, s1, b, s2) == pytest.approx(iou_3d_aabb(a, s1, b, s2), abs=1e-10)


def test_rotated_boxes():
    # unit cube vs itself rotated 45 deg about y: the xz cross-section is a regular octagon of
    # area 2 (sqrt 2 - 1); exact IoU = 1 / sqrt 2; the rotated box's aabb is sqrt2 x 1 x sqrt2.
    one = np.ones(3)
    a, b = srt(), srt(R=rot("y", 45))
    octagon = 2 * (np.sqrt(2) - 1)
    assert iou_3d(a, one, b, one) == pytest.approx(octagon / (2 - octagon), abs=1e-10)
    assert octagon / (2 - octagon) == pytest.approx(1 / np.sqrt(2))
    assert iou_3d_aabb(a, one, b, one) == pytest.approx(0.5, abs=1e-12)
    # two diamonds (45 deg about y) shifted by half their diagonal along x: the intersection is a
    # diamond of half the diagonal (area 1/4): exact 1/7 < aabb (sqrt2/2) / (3 sqrt2/2) = 1/3
    d = np.sqrt(2) / 2
    a, b = srt(R=rot("y", 45)), srt(R=rot("y", 45), t=(d, 0.0, 0.0))
    assert iou_3d(a, one, b, one) == pytest.approx(1 / 7, abs=1e-10)
    assert iou_3d_aabb(a, one, b, one) == pytest.approx(1 / 3, abs=1e-10)


def test_exact_iou_against_monte_carlo_and_invariances():
    rng = np.random.default_rng(5)
    for trial in range(3):
        q1, q2 = (np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2))
        q1, q2 = q1 * np.sign(np.linalg.det(q1)), q2 * np.sign(np.linalg.det(q2))
        a = srt(0.3, q1, rng.normal(0, 0.02, 3))
        b = srt(0.25, q2, rng.normal(0, 0.02, 3))
        s1, s2 = rng.uniform(0.3, 0.8, 3), rng.uniform(0.3, 0.8, 3)
        exact = iou_3d(a, s1, b, s2)
        assert exact == pytest.approx(iou_3d(b, s2, a, s1), abs=1e-12)
        # a common similarity transform changes nothing
        g = srt(1.7, rot("x", 33) @ rot("y", -71), (0.4, -1.0, 2.0))
        assert iou_3d(g @ a, s1, g @ b, s2) == pytest.approx(exact, abs=1e-10)
        # Monte Carlo over the union's bounding box (binomial std < 0.003 here)
        c = np.concatenate([a[:3, :3] @ (s1 / 2 * (2 * np.array(sg) - 1)) + a[:3, 3]
                            for sg in np.ndindex(2, 2, 2)] +
                           [b[:3, :3] @ (s2 / 2 * (2 * np.array(sg) - 1)) + b[:3, 3]
                            for sg in np.ndindex(2, 2, 2)]).reshape(-1, 3)
        p = rng.uniform(c.min(0), c.max(0), (200_000, 3))

        def inside(T, s, p=p):
            return np.all(np.abs((p - T[:3, 3]) @ np.linalg.inv(T[:3, :3]).T) <= s / 2, axis=1)

        ia, ib = inside(a, s1), inside(b, s2)
        mc = (ia & ib).sum() / (ia | ib).sum()
        assert exact == pytest.approx(mc, abs=0.012), trial


def test_identical_nested_touching_disjoint():
    R = rot("x", 23) @ rot("z", 61)
    a = srt(0.3, R, (0.1, -0.2, 0.7))
    s = np.array([0.5, 0.7, 0.3])
    for fn in (iou_3d, iou_3d_aabb, iou_3d_nocs_legacy):
        assert fn(a, s, a, s) == pytest.approx(1.0, abs=1e-12)
    # nested: the same box at half size, same centre
    inner = srt(0.3, R, (0.1, -0.2, 0.7))
    assert iou_3d(a, s, inner, s / 2) == pytest.approx(1 / 8, abs=1e-10)
    assert iou_3d(inner, s / 2, a, s) == pytest.approx(1 / 8, abs=1e-10)
    # a rotated 2 cm cube inside the 10 cm cube (circumradius 1.7 cm, centre 1 cm off): 8/1000
    inside = srt(R=rot("z", 30) @ rot("x", 10), t=(0.01, 0.0, 0.0))
    assert iou_3d(srt(), CUBE, inside, np.full(3, 0.02)) == pytest.approx(0.008, abs=1e-12)
    # touching faces: zero intersection volume
    assert iou_3d(srt(), CUBE, srt(t=(0.1, 0.0, 0.0)), CUBE) == 0.0
    assert iou_3d_aabb(srt(), CUBE, srt(t=(0.1, 0.0, 0.0)), CUBE) == 0.0
    # disjoint
    assert iou_3d(srt(), CUBE, srt(R=rot("y", 30), t=(0.3, 0.0, 0.0)), CUBE) == 0.0
    # a degenerate (zero-size) prediction
    assert iou_3d(srt(), CUBE, srt(), np.zeros(3)) == 0.0


def test_bottle_rotated_about_y_vs_x():
    gt = srt(0.25, rot("x", 20) @ rot("z", -15), (0.05, 0.02, 0.8))
    scales = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    about_y = gt @ srt(R=rot("y", 36))  # 2 of the 20 steps
    assert class_iou(gt, scales, about_y, scales, BOTTLE) == pytest.approx(1.0, abs=1e-9)
    r_err, t_err = pose_errors(about_y, gt, BOTTLE)
    assert r_err == pytest.approx(0.0, abs=1e-5) and t_err == pytest.approx(0.0, abs=1e-12)
    # any angle about y: rotation error 0 (the IoU then is the best of the 20 steps, < 1)
    assert pose_errors(gt @ srt(R=rot("y", 47)), gt, CAN)[0] == pytest.approx(0.0, abs=1e-5)
    # the same rotation for an asymmetric class
    assert class_iou(gt, scales, about_y, scales, CAMERA) < 0.9
    assert pose_errors(about_y, gt, CAMERA)[0] == pytest.approx(36.0, abs=1e-9)
    about_x = gt @ srt(R=rot("x", 30), t=(0.0, 0.0, 0.0))
    about_x[:3, 3] += [0.03, 0.0, 0.04]
    r_err, t_err = pose_errors(about_x, gt, BOWL)
    assert r_err == pytest.approx(30.0, abs=1e-9)
    assert t_err == pytest.approx(5.0, abs=1e-9)
    # scale is removed before measuring angles
    assert pose_errors(srt(3.0, rot("z", 12)), srt(0.5), LAPTOP)[0] == pytest.approx(12.0)


def test_mug_handle_visibility():
    gt = srt(0.2, rot("z", 5), (0.0, 0.0, 0.5))
    scales = np.array([0.7, 0.5, 0.5]) / np.linalg.norm([0.7, 0.5, 0.5])
    pred = gt @ srt(R=rot("y", 72))
    assert pose_errors(pred, gt, MUG, handle_visible=True)[0] == pytest.approx(72.0, abs=1e-9)
    assert pose_errors(pred, gt, MUG, handle_visible=False)[0] == pytest.approx(0.0, abs=1e-5)
    assert class_iou(gt, scales, pred, scales, MUG, handle_visible=False) == \
        pytest.approx(1.0, abs=1e-9)
    visible = class_iou(gt, scales, pred, scales, MUG, handle_visible=True)
    assert visible == pytest.approx(iou_3d(gt, scales, pred, scales)) and visible < 0.9
    # the symmetric max also applies to the other IoU methods
    assert class_iou(gt, scales, pred, scales, MUG, False, method="legacy") == \
        pytest.approx(1.0, abs=1e-9)
    with pytest.raises(ValueError, match="method"):
        class_iou(gt, scales, pred, scales, MUG, method="best")


def test_rotation_y_steps():
    R = rotation_y(np.pi / 2)[:3, :3]
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(R @ [0.0, 1.0, 0.0], [0.0, 1.0, 0.0])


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


def test_tracking_metrics_known_errors():
    cube = np.full(3, 0.5)
    gt = srt(0.2, rot("x", 15), (0.0, 0.05, 0.7))
    shift = np.array([1.0, 0.0, 0.0])
    frames = [gt.copy(), gt.copy(), gt @ srt(R=rot("z", 10)), gt.copy()]
    frames[1][:3, 3] += 0.03 * shift  # IoU 7/13, t 3 cm
    frames[3][:3, 3] += 0.08 * shift  # IoU 2/18 < 0.25, t 8 cm
    laptop = {"class_id": LAPTOP, "gt_RTs": np.stack([gt] * 4), "gt_scales": np.stack([cube] * 4),
              "pred_RTs": np.stack(frames), "pred_scales": cube}
    bscales = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    bgt = srt(0.3, np.eye(3), (0.1, 0.0, 0.8))
    bottle = {"class_id": BOTTLE, "gt_RTs": np.stack([bgt, bgt]), "gt_scales": bscales,
              "pred_RTs": np.stack([bgt @ srt(R=rot("y", 54)), bgt @ srt(R=rot("x", 20))]),
              "pred_scales": np.stack([bscales, bscales]), "handle_visible": [True, True]}
    ev = tracking_metrics([laptop, bottle])
    iou = ev.per_frame[0]["iou"]
    np.testing.assert_allclose(iou[[0, 1, 3]], [1.0, 7 / 13, 2 / 18], atol=1e-10)
    lap, bot = ev.per_class["laptop"], ev.per_class["bottle"]
    assert lap["n_frames"] == 4 and lap["n_sequences"] == 1
    assert lap["5deg5cm"] == pytest.approx(50.0) and lap["IoU25"] == pytest.approx(75.0)
    assert lap["r_err"] == pytest.approx(10 / 3) and lap["t_err"] == pytest.approx(1.0)
    assert bot["5deg5cm"] == pytest.approx(50.0) and bot["IoU25"] == pytest.approx(100.0)
    assert bot["r_err"] == pytest.approx(10.0, abs=1e-6) and bot["t_err"] == pytest.approx(0.0)
    assert ev.mean["5deg5cm"] == pytest.approx(50.0) and ev.mean["IoU25"] == pytest.approx(87.5)
    assert ev.mean["r_err"] == pytest.approx((10 / 3 + 10) / 2, abs=1e-6)
    assert ev.mean["t_err"] == pytest.approx(0.5) and ev.mean["n_frames"] == 6
    assert "| laptop | 1 | 4 | 50.0 | 75.0 | 3.3 | 1.0 |" in ev.table()
    assert json.loads(ev.to_json())["mean"]["IoU25"] == pytest.approx(87.5)
    # no frame above IoU 0.25: mean errors undefined
    lost = dict(laptop, pred_RTs=np.stack([frames[3]] * 4))
    assert np.isnan(tracking_metrics([lost]).mean["r_err"])
    with pytest.raises(ValueError, match="pred_RTs"):
        tracking_metrics([dict(laptop, pred_RTs=np.stack(frames[:3]))])
