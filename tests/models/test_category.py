"""CategoryPoseNet: pose rotates with the input, size and NOCS do not (exactly, grid rotations)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssconv_jax.core.equivariance import grid_rotations
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.models.configs import CategoryPoseConfig, tracking_config
from tests.pose_helpers import N_POINTS, TINY_SPEC, batch_of, nested, surface_cloud

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("category_net")


def _config(**kw):
    base = dict(object_ids=(1, 6), backbone=TINY_SPEC, voxel_size=0.02, grid=16, n_points=N_POINTS,
                head_hidden=("8x0e + 4x1o",), dropout=0.0)
    base.update(kw)
    d = nested(**base)
    d["steering"]["voxel_size"] = 0.15
    return CategoryPoseConfig.from_dict(d)


@functools.lru_cache(maxsize=None)
def _net(head: str = "equivariant"):
    cfg = _config(head=head, head_hidden=(16,) if head == "mlp" else ("8x0e + 4x1o",))
    net = CategoryPoseNet(cfg)
    args = batch_of([surface_cloud(0), surface_cloud(1)], [0, 1])
    variables = jax.jit(lambda k: net.init({"params": k, "dropout": k}, *args, train=False))(
        jax.random.PRNGKey(0))
    apply = jax.jit(lambda v, p, r, m, o: net.apply(v, p, r, m, o, train=False))
    return net, variables, apply, args


def _rotated_outputs(head):
    _, variables, apply, args = _net(head)
    base = apply(variables, *args)
    # rotate about each cloud's voxel-grid centre = its centroid (voxelize centres there)
    pts = jnp.asarray(args[0])
    c = jnp.mean(pts, axis=1, keepdims=True)
    errs = []
    for Q in grid_rotations()[1:]:
        Q = jnp.asarray(Q, jnp.float32)
        out = apply(variables, jnp.einsum("ij,bnj->bni", Q, pts - c) + c, *args[1:])
        t_exp = jnp.einsum("ij,bj->bi", Q, base["t"] - c[:, 0]) + c[:, 0]
        t1_exp = jnp.einsum("ij,bj->bi", Q, base["t1"] - c[:, 0]) + c[:, 0]
        errs.append({
            "R": float(jnp.max(jnp.abs(out["R"] - Q @ base["R"]))),
            "R1": float(jnp.max(jnp.abs(out["R1"] - Q @ base["R1"]))),
            "t": float(jnp.max(jnp.abs(out["t"] - t_exp))),
            "t1": float(jnp.max(jnp.abs(out["t1"] - t1_exp))),
            "s": float(jnp.max(jnp.abs(out["s"] - base["s"]) / base["s"])),
            "s1": float(jnp.max(jnp.abs(out["s1"] - base["s1"]) / base["s1"])),
            "nocs": float(jnp.max(jnp.abs(out["nocs"] - base["nocs"]))),
            "nocs1": float(jnp.max(jnp.abs(out["nocs1"] - base["nocs1"]))),
        })
    return base, {k: max(e[k] for e in errs) for k in errs[0]}


def test_outputs_have_the_documented_shapes_and_positive_sizes():
    _, variables, apply, args = _net("equivariant")
    out = apply(variables, *args)
    assert out["R"].shape == (2, 3, 3) and out["t"].shape == (2, 3) and out["s"].shape == (2, 3)
    assert out["nocs"].shape == (2, N_POINTS, 3) and out["nocs1"].shape == (2, N_POINTS, 3)
    assert bool(jnp.all(out["s"] > 0)) and bool(jnp.all(out["s1"] > 0))
    np.testing.assert_allclose(np.asarray(out["R"] @ jnp.swapaxes(out["R"], 1, 2)),
                               np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-5)
    assert not bool(jnp.any(out["overflow"]))


def test_equivariant_head_pose_rotates_and_size_nocs_are_invariant():
    _, err = _rotated_outputs("equivariant")
    # both stages: pose rotates with the input, size and NOCS stay (float32 tolerance; the
    # final R composes two Gram-Schmidt frames of averaged unit votes, ~1e-4 in float32)
    assert err["R1"] < 3e-4 and err["R"] < 3e-4, err
    assert err["t1"] < 1e-5 and err["t"] < 1e-5, err
    assert err["s1"] < 1e-4 and err["s"] < 1e-4, err
    assert err["nocs1"] < 1e-4 and err["nocs"] < 1e-4, err


@pytest.mark.slow  # the control of the pose-level check is tests/models/test_instance.py's twin
def test_mlp_head_is_not_equivariant():
    _, err = _rotated_outputs("mlp")
    assert err["R1"] > 1e-2 and err["nocs1"] > 1e-3, err


def test_tracking_config_is_one_stage_in_normalised_units():
    cfg = tracking_config(encoder={"backbone": TINY_SPEC, "grid": 16, "voxel_size": 1.5 / 16})
    assert not cfg.two_stage and cfg.size_ref == pytest.approx(1 / np.sqrt(3))
    assert tracking_config().encoder.grid == 32 and tracking_config().steering is None
    # a partial dict overrides the tracking defaults field by field (not the class defaults)
    assert CategoryPoseConfig.from_dict({**tracking_config().to_dict(), "head": {"kind": "mlp"}}) \
        == tracking_config(head={"kind": "mlp"})
    with pytest.raises(ValueError, match="object_ids"):
        CategoryPoseConfig(object_ids=())
