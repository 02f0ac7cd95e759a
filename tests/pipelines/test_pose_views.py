"""View consensus: the turns, the medoid, and the wrapper's turn-back convention."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ssconv_jax.common.config import ConfigError
from ssconv_jax.core.registration import rigid_fit
from ssconv_jax.pipelines.pose_views import (
    ViewConsensus,
    consensus_apply,
    pose_medoid,
    view_rotations,
)

rng = np.random.default_rng(0)
TEMPLATE = rng.uniform(-0.05, 0.05, (64, 3)).astype(np.float32)  # an object's points, object frame


def _scene(n=3):
    R = Rotation.random(n, random_state=1).as_matrix().astype(np.float32)
    t = np.asarray([[0.02, -0.03, 0.7], [0.1, 0.05, 0.9], [-0.08, 0.0, 0.6]], np.float32)[:n]
    points = np.einsum("bij,nj->bni", R, TEMPLATE) + t[:, None]
    return R, t, points


def _fitting_apply(wrong_calls=(), wrong_R=None, overflow=True):
    """A stand-in network that is exactly equivariant: the pose is the rigid fit of the template
    onto the cloud (known correspondences). Calls listed in ``wrong_calls`` answer ``wrong_R``
    instead (and report an overflow if ``overflow``)."""
    calls = []

    @jax.jit
    def fit(points, valid):
        return rigid_fit(jnp.broadcast_to(TEMPLATE, points.shape), points, valid)

    def apply(variables, points, rgb, valid, obj_index):
        R, t = fit(points, valid)
        bad = len(calls) in wrong_calls
        calls.append(1)
        if bad:
            R = jnp.broadcast_to(jnp.asarray(wrong_R, jnp.float32), R.shape)
        return {"R": R, "t": t, "R1": R, "overflow": jnp.full(R.shape[:1], bad and overflow)}

    apply._cache_size = lambda: 1
    return apply, calls


def test_view_rotations_turn_by_the_angle_about_spread_axes():
    Q = view_rotations(7, 15.0)
    assert Q.shape == (7, 3, 3) and Q.dtype == np.float32
    np.testing.assert_allclose(Q[0], np.eye(3))
    np.testing.assert_allclose(Q @ np.swapaxes(Q, 1, 2), np.broadcast_to(np.eye(3), Q.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(Q), 1.0, atol=1e-6)
    rv = Rotation.from_matrix(Q[1:].astype(np.float64)).as_rotvec()
    np.testing.assert_allclose(np.rad2deg(np.linalg.norm(rv, axis=1)), 15.0, atol=1e-3)
    axes = rv / np.linalg.norm(rv, axis=1, keepdims=True)
    cos = np.abs(axes @ axes.T)[~np.eye(6, dtype=bool)]
    assert cos.max() < 0.95  # no two views turn about (nearly) the same axis


def test_medoid_follows_the_agreeing_majority_and_only_usable_views():
    R_true, t_true, points = _scene(1)
    valid = np.ones(points.shape[:2], bool)
    small = Rotation.from_rotvec(rng.normal(scale=0.02, size=(4, 3))).as_matrix().astype(np.float32)
    Rs = np.concatenate([R_true @ small, (R_true @ Rotation.from_euler("x", 90, degrees=True)
                                          .as_matrix()).astype(np.float32)])[None]
    ts = np.broadcast_to(t_true[:, None], (1, 5, 3)).copy()
    Rs, ts = np.roll(Rs, 1, axis=1), np.roll(ts, 1, axis=1)  # the outlier is view 0
    usable = np.ones((1, 5), bool)
    R, t, index = pose_medoid(Rs, ts, points, valid, usable, truncate=0.02)
    assert int(index[0]) in (1, 2, 3, 4)
    np.testing.assert_allclose(np.asarray(R), Rs[:, int(index[0])])
    only = usable.copy()
    only[0, 1:] = False  # only the outlier may win
    assert int(pose_medoid(Rs, ts, points, valid, only, 0.02)[2][0]) == 0
    none = np.zeros_like(usable)
    assert int(pose_medoid(Rs, ts, points, valid, none, 0.02)[2][0]) == 0


def test_consensus_turns_each_view_back_into_the_clouds_frame():
    """An exactly equivariant stand-in gives the true pose in every turned view once turned
    back; the cloud as observed (view 0) answers wrong, so the consensus comes from the turned
    views, which agree with each other and the truth only under the right turn-back."""
    R_true, t_true, points = _scene()
    valid = np.ones(points.shape[:2], bool)
    valid[0, -5:] = False
    points[0, -5:] = 10.0  # invalid points: neither the centroid nor the medoid reads them
    wrong = Rotation.from_euler("y", 70, degrees=True).as_matrix()
    apply, calls = _fitting_apply((0,), wrong, overflow=False)
    out = consensus_apply(apply, ViewConsensus(n_views=5))(None, points, None, valid, None)
    assert len(calls) == 5 and out["view"].shape == (3,) and np.all(np.asarray(out["view"]) > 0)
    np.testing.assert_allclose(np.asarray(out["R"]), R_true, atol=2e-5)
    np.testing.assert_allclose(np.asarray(out["t"]), t_true, atol=2e-6)


def test_views_that_overflowed_do_not_vote():
    """Three of five views (calls 1-3) answer the same wrong pose and overflowed: counted, they
    would be the majority; excluded, the two right views win."""
    R_true, t_true, points = _scene()
    valid = np.ones(points.shape[:2], bool)
    wrong = Rotation.from_euler("z", 120, degrees=True).as_matrix()
    views = ViewConsensus(n_views=5)
    out = consensus_apply(_fitting_apply((1, 2, 3), wrong)[0], views)(None, points, None, valid, None)
    np.testing.assert_allclose(np.asarray(out["R"]), R_true, atol=2e-5)
    assert set(np.asarray(out["view"]).tolist()) <= {0, 4}
    assert not np.asarray(out["overflow"]).any()  # view 0's, which is the caller's to check


def test_a_nan_point_stays_the_networks_to_drop():
    _, _, points = _scene()
    valid = np.ones(points.shape[:2], bool)
    seen = []

    def apply(variables, pts, rgb, v, oi):
        seen.append(np.asarray(pts))
        return {"R": jnp.broadcast_to(jnp.eye(3), (3, 3, 3)), "t": jnp.zeros((3, 3)),
                "overflow": jnp.zeros(3, bool)}

    bad = points.copy()
    bad[1, 7] = np.nan
    out = consensus_apply(apply, ViewConsensus(n_views=3))(None, bad, None, valid, None)
    assert all(np.isnan(p[1, 7]).all() for p in seen)  # every view passes it on as NaN
    assert all(np.isfinite(np.delete(p[1], 7, axis=0)).all() for p in seen)
    assert np.isfinite(np.asarray(out["R"])).all() and np.isfinite(np.asarray(out["t"])).all()


@pytest.mark.parametrize("kw, match", [({"n_views": 1}, "n_views"), ({"n_views": True}, "n_views"),
                                       ({"angle_deg": 0.0}, "angle_deg"),
                                       ({"angle_deg": 120.0}, "angle_deg"),
                                       ({"truncate_m": 0.0}, "truncate_m")])
def test_bad_settings_are_named(kw, match):
    with pytest.raises(ConfigError, match=f"ViewConsensus.{match}"):
        ViewConsensus(**kw)
    assert ViewConsensus.from_dict(ViewConsensus().to_dict()) == ViewConsensus()
