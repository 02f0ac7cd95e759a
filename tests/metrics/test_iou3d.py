"""3D IoU on hand-computed cases: exact / axis-aligned / legacy, Monte Carlo and invariances,
nested / touching / disjoint boxes, the symmetric-class rule (bottle about y, mug handle)."""

import numpy as np
import pytest
from srt_helpers import BOTTLE, CAMERA, CUBE, MUG, rot, srt

from ssconv_jax.metrics.iou3d import (
    box_corners,
    class_iou,
    iou_3d,
    iou_3d_aabb,
    iou_3d_nocs_legacy,
    rotation_y,
)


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


def test_bottle_class_iou_rotated_about_y():
    gt = srt(0.25, rot("x", 20) @ rot("z", -15), (0.05, 0.02, 0.8))
    scales = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    about_y = gt @ srt(R=rot("y", 36))  # 2 of the 20 steps
    assert class_iou(gt, scales, about_y, scales, BOTTLE) == pytest.approx(1.0, abs=1e-9)
    # the same rotation for an asymmetric class
    assert class_iou(gt, scales, about_y, scales, CAMERA) < 0.9


def test_mug_class_iou_handle_visibility():
    gt = srt(0.2, rot("z", 5), (0.0, 0.0, 0.5))
    scales = np.array([0.7, 0.5, 0.5]) / np.linalg.norm([0.7, 0.5, 0.5])
    pred = gt @ srt(R=rot("y", 72))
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
