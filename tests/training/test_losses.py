"""point_matching_loss (ssconv_jax/training/losses.py) on hand-made poses: ADD, ADD-S, padding,
diameter normalisation."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ssconv_jax.training.losses import point_matching_loss

N_RING = 12
# The distances are sqrt(d^2 + 1e-12) (a finite gradient at 0), so "exactly 0" reads 1e-6; ADD-S
# expands |a - b|^2 = |a|^2 + |b|^2 - 2 a.b, which cancels in float32 at ~0.7 m from the camera.
EPS_ADD = 2e-6
EPS_ADDS = 5e-4


def _ring_object() -> np.ndarray:
    """(2 * N_RING, 3) points on two rings about the z axis: symmetric under rotations about z by
    multiples of 360 / N_RING degrees."""
    a = 2 * np.pi * np.arange(N_RING) / N_RING
    ring = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), np.zeros(N_RING)], 1)
    return np.concatenate([ring, ring + [0, 0, 0.04]]).astype(np.float32)


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix().astype(np.float32)


def _poses(B):
    rng = np.random.default_rng(0)
    R_gt = Rotation.random(B, random_state=1).as_matrix().astype(np.float32)
    t_gt = rng.uniform(-0.1, 0.1, (B, 3)).astype(np.float32) + np.float32([0, 0, 0.7])
    return R_gt, t_gt


def test_pure_translation_offset_gives_exactly_that_distance():
    B = 3
    R_gt, t_gt = _poses(B)
    offsets = np.float32([[0.03, 0, 0], [0, -0.01, 0.02], [0, 0, 0]])
    pts = np.broadcast_to(_ring_object(), (B, 2 * N_RING, 3))
    loss, err = point_matching_loss(R_gt, t_gt + offsets, R_gt, t_gt, pts, np.zeros(B, bool))
    expected = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(np.asarray(err), expected, atol=EPS_ADD)
    assert float(loss) == pytest.approx(expected.mean(), abs=EPS_ADD)
    # ADD-S never exceeds ADD, and is 0 for the exact pose
    _, err_s = point_matching_loss(R_gt, t_gt + offsets, R_gt, t_gt, pts, np.ones(B, bool))
    assert np.all(np.asarray(err_s) <= np.asarray(err) + EPS_ADDS)
    assert float(err_s[2]) == pytest.approx(0, abs=EPS_ADDS)


def test_symmetric_object_rotated_about_its_axis_adds_zero_add_positive():
    B = 2
    R_gt, t_gt = _poses(B)
    # rotate the object about its own z (symmetry) axis by one and two ring steps
    steps = (1, 2)
    R = np.stack([R_gt[b] @ _rz(360 / N_RING * steps[b]) for b in range(B)])
    pts = np.broadcast_to(_ring_object(), (B, 2 * N_RING, 3))
    _, add = point_matching_loss(R, t_gt, R_gt, t_gt, pts, np.zeros(B, bool))
    _, adds = point_matching_loss(R, t_gt, R_gt, t_gt, pts, np.ones(B, bool))
    np.testing.assert_allclose(np.asarray(adds), 0.0, atol=EPS_ADDS)
    # each point moves along its ring to a neighbour k steps on: chord 2 r sin(pi k / n)
    chord = [2 * 0.05 * np.sin(np.pi * k / N_RING) for k in steps]
    np.testing.assert_allclose(np.asarray(add), chord, rtol=1e-5)
    # symmetric is per sample: sample 0 scored with ADD-S, sample 1 with ADD
    loss, mixed = point_matching_loss(R, t_gt, R_gt, t_gt, pts, np.array([True, False]))
    np.testing.assert_allclose(np.asarray(mixed), [0.0, chord[1]], atol=EPS_ADDS)
    assert float(loss) == pytest.approx((0.0 + chord[1]) / 2, abs=EPS_ADDS)


def test_padding_rows_are_ignored_and_diameter_divides():
    B = 3
    R_gt, t_gt = _poses(B)
    offsets = np.float32([[0.02, 0, 0], [0, 0.04, 0], [5.0, 0, 0]])  # row 2: padding, huge error
    pts = np.broadcast_to(_ring_object(), (B, 2 * N_RING, 3))
    sym = np.zeros(B, bool)
    valid = np.array([True, True, False])
    loss, err = point_matching_loss(R_gt, t_gt + offsets, R_gt, t_gt, pts, sym, valid=valid)
    assert float(loss) == pytest.approx(0.03, abs=EPS_ADD)
    assert float(err[2]) == pytest.approx(5.0, rel=1e-6)  # per-sample errors keep every row
    diameter = np.float32([0.1, 0.2, 1.0])
    loss_d, err_d = point_matching_loss(R_gt, t_gt + offsets, R_gt, t_gt, pts, sym, valid=valid,
                                        diameter=diameter)
    assert float(loss_d) == pytest.approx((0.02 / 0.1 + 0.04 / 0.2) / 2, rel=1e-5)
    np.testing.assert_allclose(np.asarray(err_d), np.asarray(err))  # errors stay in metres
    none_valid, _ = point_matching_loss(R_gt, t_gt + offsets, R_gt, t_gt, pts, sym, valid=np.zeros(B, bool))
    assert float(none_valid) == 0.0  # no valid row: 0, never NaN
