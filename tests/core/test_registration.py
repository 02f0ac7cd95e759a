"""Rigid fit and ICP (core/registration.py) against hand-built cases: known transforms,
outliers, partial views, the turn limit and degenerate inputs."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ssconv_jax.core import registration as rg


def _box_surface(n, rng, size=(0.12, 0.06, 0.04)):
    """Points on the surface of an axis-aligned box (object frame, metres): a shape whose pose
    is fully determined by its surface."""
    half = np.asarray(size) / 2
    p = rng.uniform(-half, half, size=(n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -1, 1) * half[axis]
    return p


def test_rigid_fit_recovers_transform_and_ignores_zero_weights():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=3).as_matrix()
    t = np.array([0.3, -0.1, 0.8])
    dst = src @ R.T + t
    dst[:5] += 10.0  # outliers, weighted out
    w = np.ones(50)
    w[:5] = 0
    Rf, tf = rg.rigid_fit(src, dst, w)
    np.testing.assert_allclose(np.asarray(Rf), R, atol=1e-5)
    np.testing.assert_allclose(np.asarray(tf), t, atol=1e-5)
    assert np.linalg.det(np.asarray(Rf)) == pytest.approx(1.0, abs=1e-5)


def test_rigid_fit_is_a_rotation_for_reflected_data_and_identity_when_underdetermined():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    Rf, _ = rg.rigid_fit(src, src * np.array([1, 1, -1]), np.ones(30))  # a mirror image
    assert np.linalg.det(np.asarray(Rf)) == pytest.approx(1.0, abs=1e-5)
    Rf, tf = rg.rigid_fit(src, src + 1.0, np.r_[1.0, 1.0, np.zeros(28)])  # 2 weighted points
    np.testing.assert_allclose(np.asarray(Rf), np.eye(3))
    np.testing.assert_allclose(np.asarray(tf), np.ones(3), atol=1e-5)


def test_nearest_matches_brute_force_argmin():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(2, 40, 3)).astype(np.float32)
    m = rng.normal(size=(2, 300, 3)).astype(np.float32)
    mv = rng.random((2, 300)) < 0.8
    j, src, d2 = rg._nearest(q, m, mv)
    full = ((q[:, :, None] - m[:, None]) ** 2).sum(-1)
    full[~np.broadcast_to(mv[:, None], full.shape)] = np.inf
    np.testing.assert_array_equal(np.asarray(j), full.argmin(-1))
    np.testing.assert_allclose(np.asarray(d2), full.min(-1), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.asarray(src), np.take_along_axis(m, np.asarray(j)[..., None], 1))


@pytest.mark.parametrize("metric", ["point", pytest.param("plane", marks=pytest.mark.slow)])
def test_icp_refines_a_partial_noisy_view_with_outliers(metric):
    """A box seen from one side (its far faces never observed), 2 mm noise and 8 % background
    points far off the surface; the initial pose is off by 12 deg and 2 cm: trimmed ICP brings
    it back within 1.5 deg (point-to-plane, whose normals come from the noisy cloud: 4 deg) and
    3 mm; the model has points everywhere, the view only in front."""
    rng = np.random.default_rng(3)
    model = _box_surface(2000, rng)
    R = Rotation.from_euler("xyz", [20, -30, 40], degrees=True).as_matrix()
    t = np.array([0.05, -0.02, 0.7])
    seen = model[(model @ R.T + t)[:, 2] < t[2]][:240]  # the camera-facing half
    obs = seen @ R.T + t + rng.normal(scale=0.002, size=seen.shape)
    obs = np.concatenate([obs, t + rng.uniform(-0.15, 0.15, size=(20, 3)) + [0, 0, 0.15]])
    R0 = Rotation.from_rotvec(np.deg2rad(12) * np.array([0.6, 0.8, 0.0])).as_matrix() @ R
    t0 = t + np.array([0.015, -0.01, 0.008])
    args = (obs[None], np.ones((1, len(obs)), bool), model[None], np.ones((1, len(model)), bool),
            R0[None], t0[None])
    Rr, tr, rms, ok = rg.icp_refine(*args, iters=40, keep=0.85, metric=metric)
    ang = np.rad2deg(np.arccos(np.clip((np.trace(np.asarray(Rr[0]).T @ R) - 1) / 2, -1, 1)))
    assert bool(ok[0]) and ang < (1.5 if metric == "point" else 4.0)
    assert np.linalg.norm(np.asarray(tr[0]) - t) < 0.003
    assert float(rms[0]) < 0.004
    # without trimming, the background points pull the fit away
    Rp, tp, _, _ = rg.icp_refine(*args, iters=40, keep=1.0, metric=metric)
    assert np.linalg.norm(np.asarray(tp[0]) - t) > 0.01


def test_icp_turn_limit_undoes_large_turns_and_empty_clouds_keep_their_pose():
    rng = np.random.default_rng(4)
    model = _box_surface(800, rng)
    t = np.array([0.0, 0.0, 0.6])
    obs = np.stack([model[:200] + t] * 2)
    valid = np.stack([np.ones(200, bool), np.zeros(200, bool)])  # sample 1: no valid point
    R0 = np.stack([Rotation.from_euler("z", 25, degrees=True).as_matrix()] * 2)
    args = (obs, valid, np.stack([model] * 2), np.ones((2, 800), bool), R0, np.stack([t] * 2))
    Rr, tr, rms, ok = rg.icp_refine(*args, iters=30)
    assert bool(ok[0]) and np.abs(np.asarray(Rr[0]) - np.eye(3)).max() < 0.02  # 25 deg fixed
    assert not bool(ok[1]) and float(rms[1]) == 0.0  # the empty cloud keeps its pose
    np.testing.assert_allclose(np.asarray(Rr[1]), R0[1], atol=1e-6)
    Rr, tr, _, ok = rg.icp_refine(*args, iters=30, max_rotation_deg=10.0)
    assert not bool(ok[0])  # the fix turned it by 25 deg > 10: undone
    np.testing.assert_allclose(np.asarray(Rr[0]), R0[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(tr[0]), t, atol=1e-6)


def test_icp_argument_errors():
    z = np.zeros((1, 4, 3))
    args = (z, np.ones((1, 4), bool), z, np.ones((1, 4), bool), np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="keep"):
        rg.icp_refine(*args, keep=0.0)
    with pytest.raises(ValueError, match="metric"):
        rg.icp_refine(*args, metric="points")
    with pytest.raises(ValueError, match="iters"):
        rg.icp_refine(*args, iters=-1)
