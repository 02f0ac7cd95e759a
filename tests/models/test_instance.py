"""InstancePoseNet: shapes, equivariance of the whole two-stage network, MLP-head deviation."""

import numpy as np
import pytest

from ssconv_jax.core.equivariance import grid_rotations
from ssconv_jax.models.configs import InstancePoseConfig
from tests.pose_helpers import batch_of, net_of, surface_cloud, tiny_config, tiny_net

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("instance_net")

ROTS = grid_rotations()


def _pose_equivariance(head, rotations, config=None):
    net, variables, apply = tiny_net(head) if config is None else net_of(config)
    pts, rgb, valid, oi = batch_of([surface_cloud(2), surface_cloud(3)], [0, 1])
    base = apply(variables, pts, rgb, valid, oi)
    errs = []
    for Q in rotations:
        Q = np.asarray(Q, np.float32)
        out = apply(variables, pts @ Q.T, rgb, valid, oi)
        eR = np.abs(np.asarray(out["R"]) - Q @ np.asarray(base["R"])).max()
        et = np.abs(np.asarray(out["t"]) - np.asarray(base["t"]) @ Q.T).max()
        eR1 = np.abs(np.asarray(out["R1"]) - Q @ np.asarray(base["R1"])).max()
        errs.append(max(eR, et, eR1))
    return np.asarray(errs), base


def test_outputs_are_poses():
    _, variables, apply = tiny_net("equivariant")
    out = apply(variables, *batch_of([surface_cloud(0), surface_cloud(1)], [0, 1]))
    R = np.asarray(out["R"])
    assert R.shape == (2, 3, 3) and out["t"].shape == (2, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    assert not np.asarray(out["overflow"]).any() and int(np.asarray(out["n_dropped"]).sum()) == 0


def test_equivariant_head_whole_network_is_exactly_equivariant():
    errs, base = _pose_equivariance("equivariant", ROTS)
    assert errs.max() < 2e-5, errs
    # the stage-2 residual is not the identity, so stage 2 is exercised by the check
    assert np.abs(np.asarray(base["R"]) - np.asarray(base["R1"])).max() > 1e-4


@pytest.mark.slow  # ~20 s: the control (the check can fail); the demo prints the MLP's deviation
def test_mlp_head_is_not_equivariant():
    errs, _ = _pose_equivariance("mlp", ROTS[1:])
    assert errs.max() > 1e-2, errs  # the original's heads: a large, reported deviation


def test_points_outside_the_grid_do_not_vote():
    """Two valid points 1 m either side of the centroid (the 0.32 m grid cannot hold them, and
    the centroid does not move): the poses equal those with the two points marked invalid. The
    mask is the encoder's, shared by both heads (the equivariant one is tested: it failed too
    before the fix)."""
    _, variables, apply = tiny_net("equivariant")
    pts, rgb, valid, oi = batch_of([surface_cloud(2), surface_cloud(3)], [0, 1])
    c0 = pts[:, :-2].mean(1)
    pts[:, -2], pts[:, -1] = c0 + [1.0, 0, 0], c0 - [1.0, 0, 0]
    out = apply(variables, pts, rgb, valid, oi)
    without = valid.copy()
    without[:, -2:] = False
    ref = apply(variables, pts, rgb, without, oi)
    assert np.asarray(out["n_dropped"]).tolist() == [2, 2]
    assert not np.asarray(out["voters1"])[:, -2:].any()
    for k in ("R1", "t1", "R", "t"):
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref[k]), atol=2e-5, err_msg=k)


def test_a_nan_point_is_dropped_and_counted():
    _, variables, apply = tiny_net("equivariant")
    pts, rgb, valid, oi = batch_of([surface_cloud(2), surface_cloud(3)], [0, 1])
    without = valid.copy()
    without[0, 5] = False
    ref = apply(variables, pts, rgb, without, oi)
    # a copy: on CPU jax may alias a numpy input (jax-ml/jax#37830) and runs asynchronously,
    # so writing NaN into ``pts`` could reach the ``ref`` call still in flight (CI saw it)
    bad = pts.copy()
    bad[0, 5] = np.nan
    out = apply(variables, bad, rgb, valid, oi)
    assert np.asarray(out["n_dropped"]).tolist() == [1, 0]
    for k in ("R", "t"):
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref[k]), atol=2e-5, err_msg=k)


@pytest.mark.slow  # ~26 s: compiles a third network (equivariant stage 1 + MLP stage 2)
def test_stage_heads_are_selectable_and_the_mixed_network_is_equivariant():
    """Equivariant stage 1 + MLP stage 2: stage 2 sees steered (invariant) inputs, so the whole
    network stays exactly equivariant under the grid rotations."""
    cfg = tiny_config(steer_head="mlp")
    assert cfg.head.kind == "equivariant" and cfg.stage2_head.kind == "mlp"
    errs, base = _pose_equivariance("equivariant", ROTS[1:], cfg)
    assert errs.max() < 2e-5, errs
    assert np.abs(np.asarray(base["R"]) - np.asarray(base["R1"])).max() > 1e-4


def test_config_round_trip_and_errors():
    cfg = tiny_config(steer_levels=(0,))
    again = InstancePoseConfig.from_dict(cfg.to_dict())
    assert again == cfg
    with pytest.raises(ValueError, match="HeadConfig.kind: unknown 'transformer'"):
        tiny_config(head="transformer")
    with pytest.raises(ValueError, match="backbone"):
        InstancePoseConfig.from_dict({"encoder": {"backbone": "resnet"}})
    with pytest.raises(ValueError, match="steering.levels"):
        tiny_config(steer_levels=(5,))
    with pytest.raises(ValueError, match="EncoderConfig.level_capacities"):
        tiny_config(level_capacities=(8, 8))
    with pytest.raises(ValueError, match="unknown key"):
        InstancePoseConfig.from_dict({"voxelsize": 1})
    with pytest.raises(ValueError, match="InstancePoseConfig.encoder.grid: expected an int, got 'abc'"):
        InstancePoseConfig.from_dict({"encoder": {"grid": "abc"}})
    with pytest.raises(ValueError, match="EncoderConfig.grid: must be an even number"):
        InstancePoseConfig.from_dict({"encoder": {"grid": 0}})
    with pytest.raises(ValueError, match="must be a finite number"):
        InstancePoseConfig.from_dict({"encoder": {"voxel_size": float("nan")}})
