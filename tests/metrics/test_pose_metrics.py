"""Pose metrics on hand-computed cases."""

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ssconv_jax.metrics import pose as M


def _rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def _ring_points(n=36, r=0.05):
    """Points on three circles about z: symmetric under rotations by 360/n degrees about z."""
    a = np.arange(n) * 2 * np.pi / n
    return np.concatenate([np.stack([r * np.cos(a), r * np.sin(a), np.full(n, z)], 1)
                           for z in (-0.04, 0.0, 0.04)])


PTS = np.random.default_rng(0).normal(scale=0.05, size=(200, 3))


def test_identical_poses_give_zero():
    R = Rotation.random(random_state=1).as_matrix()
    t = np.array([0.1, -0.2, 0.8])
    assert M.add_error(R, t, R, t, PTS) == pytest.approx(0.0, abs=1e-15)
    assert M.adds_error(R, t, R, t, PTS) == pytest.approx(0.0, abs=1e-15)
    assert M.rotation_error_deg(R, R) == pytest.approx(0.0, abs=1e-5)
    assert M.translation_error(t, t) == 0.0


def test_known_translation():
    R = Rotation.random(random_state=2).as_matrix()
    t = np.array([0.0, 0.0, 1.0])
    dt = np.array([0.003, -0.004, 0.0])  # 5 mm
    assert M.add_error(R, t + dt, R, t, PTS) == pytest.approx(0.005, rel=1e-12)
    assert M.translation_error(t + dt, t) == pytest.approx(0.005, rel=1e-12)
    assert M.adds_error(R, t + dt, R, t, PTS) <= 0.005 + 1e-12


def test_adds_under_symmetry_small_while_add_large():
    pts = _ring_points()
    t = np.array([0, 0, 0.7])
    R_gt = Rotation.random(random_state=3).as_matrix()
    R_est = R_gt @ _rz(50.0)  # 50 = 5 steps of 10 degrees: maps the point set onto itself
    adds = M.adds_error(R_est, t, R_gt, t, pts)
    add = M.add_error(R_est, t, R_gt, t, pts)
    assert adds < 1e-9
    assert add == pytest.approx(2 * 0.05 * np.sin(np.deg2rad(25)), rel=1e-9)  # chord length
    sym = M.add_or_adds(R_est, t, R_gt, t, pts, symmetric=True)
    asym = M.add_or_adds(R_est, t, R_gt, t, pts, symmetric=False)
    assert sym == pytest.approx(adds) and asym == pytest.approx(add)


def test_rotation_error_known_angles():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R_gt = Rotation.random(random_state=4).as_matrix()
    for deg in (1.0, 30.0, 90.0, 179.0):
        R = Rotation.from_rotvec(axis * np.deg2rad(deg)).as_matrix() @ R_gt
        assert M.rotation_error_deg(R, R_gt) == pytest.approx(deg, abs=1e-6)
    # clamping: a trace slightly above 3 (rounding) gives 0, not NaN
    assert M.rotation_error_deg(np.eye(3) * (1 + 1e-9), np.eye(3)) == 0.0
    assert M.rotation_error_deg(np.diag([-1.0, -1.0, 1.0]) * (1 + 1e-9),
                                np.eye(3)) == pytest.approx(180.0)


def _rot(axis, deg):
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def test_rotation_error_symmetric_about_y():
    R_gt = _rot("x", 20.0) @ _rot("z", -15.0)
    about_y = R_gt @ _rot("y", 70.0)  # a turn about the model y axis
    about_x = R_gt @ _rot("x", 30.0)  # tilts the y axis by 30 degrees
    assert M.rotation_error_deg(about_y, R_gt) == pytest.approx(70.0, abs=1e-9)
    assert M.rotation_error_deg(about_y, R_gt, symmetric=True) == pytest.approx(0.0, abs=1e-5)
    assert M.rotation_error_deg(about_x, R_gt, symmetric=True) == pytest.approx(30.0, abs=1e-9)
    # y turned upside down: 180 degrees either way
    flip = R_gt @ _rot("x", 180.0)
    assert M.rotation_error_deg(flip, R_gt, symmetric=True) == pytest.approx(180.0, abs=1e-5)
    # batched, with a per-sample flag
    R_est = np.stack([about_y, about_y, about_x])
    err = M.rotation_error_deg(R_est, R_gt, symmetric=np.array([False, True, True]))
    assert err.shape == (3,)
    np.testing.assert_allclose(err, [70.0, 0.0, 30.0], atol=1e-5)
    np.testing.assert_allclose(M.rotation_error_deg(R_est, R_gt), [70.0, 70.0, 30.0], atol=1e-9)


def test_rotation_error_jax_matches_numpy():
    R_gt = Rotation.random(5, random_state=6).as_matrix()
    R_est = Rotation.random(5, random_state=7).as_matrix()
    R_est[1] = R_gt[1] @ _rot("y", 40.0)
    sym = np.array([True, True, False, True, False])
    want = M.rotation_error_deg(R_est, R_gt, symmetric=sym)
    got = jax.jit(M.rotation_error_deg_jnp)(R_est.astype(np.float32), R_gt.astype(np.float32), sym)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-2)
    assert float(got[1]) < 0.1  # about y: no error for a symmetric object


def test_strict_threshold():
    d = np.array([0.2, 0.2, 0.2])
    err = np.array([0.1 * 0.2, 0.0199999, 0.03])  # exactly at the threshold: not correct
    np.testing.assert_array_equal(M.correct(err, d, k=0.1), [False, True, False])
    assert M.accuracy(err, d) == pytest.approx(1 / 3)
    assert M.accuracy(err, d, k=0.2) == 1.0


def test_batched_numpy_and_jax_agree():
    rng = np.random.default_rng(5)
    B = 4
    R_gt = Rotation.random(B, random_state=6).as_matrix()
    R_est = Rotation.random(B, random_state=7).as_matrix()
    t_gt = rng.normal(size=(B, 3))
    t_est = t_gt + rng.normal(scale=0.01, size=(B, 3))
    pts = rng.normal(scale=0.05, size=(B, 64, 3))
    add = M.add_error(R_est, t_est, R_gt, t_gt, pts)
    adds = M.adds_error(R_est, t_est, R_gt, t_gt, pts)
    assert add.shape == adds.shape == (B,)
    for i in range(B):
        assert add[i] == pytest.approx(M.add_error(R_est[i], t_est[i], R_gt[i], t_gt[i], pts[i]))
    assert (adds <= add + 1e-12).all()
    np.testing.assert_allclose(M.add_jnp(R_est, t_est, R_gt, t_gt, pts), add, rtol=1e-4)
    np.testing.assert_allclose(M.adds_jnp(R_est, t_est, R_gt, t_gt, pts), adds, rtol=1e-3,
                               atol=1e-5)
    sym = np.array([True, False, True, False])
    mixed = M.add_or_adds(R_est, t_est, R_gt, t_gt, pts, sym)
    np.testing.assert_allclose(mixed, np.where(sym, adds, add))
    np.testing.assert_allclose(M.add_or_adds_jnp(R_est, t_est, R_gt, t_gt, pts, sym), mixed,
                               rtol=1e-3, atol=1e-5)


def test_jax_add_is_differentiable():
    import jax
    import jax.numpy as jnp

    pts = jnp.asarray(PTS[None], jnp.float32)
    R = jnp.eye(3)[None]
    g = jax.grad(lambda t: M.add_jnp(R, t, R, jnp.zeros((1, 3)), pts).sum())(
        jnp.array([[0.01, 0.0, 0.0]]))
    np.testing.assert_allclose(g, [[1.0, 0.0, 0.0]], atol=1e-4)
    g0 = jax.grad(lambda t: M.add_jnp(R, t, R, jnp.zeros((1, 3)), pts).sum())(jnp.zeros((1, 3)))
    assert np.all(np.isfinite(g0))


def test_per_object_table():
    res = M.per_object_accuracy([1, 1, 10, 10, 10], [0.001, 0.05, 0.001, 0.002, 0.1],
                                [0.1, 0.1, 0.16, 0.16, 0.16])
    assert res["per_object"][1]["accuracy"] == 0.5
    assert res["per_object"][10]["accuracy"] == pytest.approx(2 / 3)
    assert res["per_object"][10]["count"] == 3
    assert res["mean"] == pytest.approx((0.5 + 2 / 3) / 2)
    assert res["overall"] == pytest.approx(3 / 5)
    table = M.format_accuracy_table(res)
    lines = table.splitlines()
    assert lines[0].startswith("| id | object |")
    assert "| 1 | ape | 2 | 50.0 |" in table and "eggbox" in table
    assert "**58.3**" in lines[-1]
    assert "mug" in M.format_accuracy_table(res, names={1: "mug", 10: "bowl"})
    with pytest.raises(ValueError, match="shapes"):
        M.per_object_accuracy([1, 2], [0.1], [0.1, 0.1])


def test_bop_csv_round_trip(tmp_path):
    R = Rotation.random(random_state=8).as_matrix()
    rows = [{"scene_id": 48, "im_id": 3, "obj_id": 2, "score": 0.9, "R": R,
             "t": np.array([0.01, -0.02, 0.75]), "time": 0.12},
            {"scene_id": 1, "im_id": 0, "obj_id": 1, "score": 1.0, "R": np.eye(3).ravel(),
             "t": [0.0, 0.0, 1.0]}]
    path = tmp_path / "res.csv"
    M.write_bop_csv(path, rows)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert fields[:3] == ["48", "3", "2"]
    assert len(fields[4].split(" ")) == 9 and len(fields[5].split(" ")) == 3
    np.testing.assert_allclose([float(x) for x in fields[5].split()], [10.0, -20.0, 750.0])
    assert lines[2].split(",")[-1] == "-1.0"
    back = M.read_bop_csv(path)
    np.testing.assert_allclose(back[0]["R"], R, rtol=0, atol=0)
    np.testing.assert_allclose(back[0]["t"], rows[0]["t"], rtol=1e-15)
    assert back[1]["time"] == -1.0
    with pytest.raises(ValueError, match="R needs 9"):
        M.write_bop_csv(path, [dict(rows[0], R=np.eye(2))])
