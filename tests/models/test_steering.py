"""Feature-Steering: steering a posed input at its pose gives the features of the unposed input
(exactly for grid rotations, approximately for continuous ones), and the check is sensitive."""

import dataclasses

import e3nn_jax as e3nn
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.equivariance import grid_rotations
from ssconv_jax.models.backbones import BackboneSpec
from ssconv_jax.models.configs import EncoderConfig
from ssconv_jax.models.encoder import PointEncoder
from ssconv_jax.models.steering import FeatureSteering, steer
from tests.pose_helpers import surface_cloud

# two levels (one pool), every l <= 3: the smallest network that steers every feature type
SPEC = BackboneSpec("steer2", (((1, 1, 1, 1),), ((1, 1, 1, 1),)))
N = 48
ENC = EncoderConfig(backbone=SPEC, voxel_size=0.02, grid=16, n_points=N, dropout=0.0)


class _SteerProbe(nn.Module):
    """Encoder -> Feature-Steering at (R, t), as in the pose networks."""

    @nn.compact
    def __call__(self, points, rgb, R, t):
        valid = jnp.ones(points.shape[:2], bool)
        enc = PointEncoder(ENC, name="encoder")(points, rgb, valid, train=False)
        steering = FeatureSteering(enc.level_irreps, voxel_sizes=ENC.level_voxel_sizes,
                                   grid_shapes=ENC.level_shapes, capacities=[N] * 2,
                                   dilate_capacities=[400, 216], dropout=0.0, name="steering")
        return steering(enc.level_features, points, valid, R, t, train=False)[1]


def test_modules_take_their_options_by_keyword_only():
    try:
        FeatureSteering(["1x0e"], [0.1], [(4, 4, 4)], [8], [8])
    except TypeError:
        pass
    else:
        raise AssertionError("positional options must be refused (dropout and momentum are both floats)")
    assert dataclasses.fields(FeatureSteering)[0].name == "level_irreps"


def test_steer_rotates_points_and_features_into_the_pose_frame():
    Q = jnp.asarray(grid_rotations()[5], jnp.float32)[None]
    t = jnp.asarray([[0.1, 0.2, 0.3]])
    p = jnp.asarray(np.random.default_rng(0).normal(size=(1, 4, 3)), jnp.float32)
    rotated = jnp.einsum("bij,bnj->bni", Q, p)
    q, f = steer(rotated + t[:, None], rotated, "1x1o", Q, t)
    np.testing.assert_allclose(np.asarray(q), np.asarray(p), atol=1e-6)  # R^T (R p + t - t) = p
    np.testing.assert_allclose(np.asarray(f), np.asarray(p), atol=1e-6)  # D(R)^T (R p) = p


def test_steering_a_posed_input_gives_the_features_of_the_input():
    pts, rgb = surface_cloud(5, n=N, center=(0.0, 0.0, 0.0))
    rots = jnp.asarray(grid_rotations(), jnp.float32)  # (24, 3, 3), the identity first
    cont = e3nn.rand_matrix(jax.random.PRNGKey(1), (2,))
    wrong_pose = jnp.asarray(grid_rotations()[3], jnp.float32)
    Qs = jnp.concatenate([rots, cont, wrong_pose[None]])  # one batch: one compile, one run
    t = jnp.asarray([0.25, -0.125, 0.75])  # exactly representable offsets
    posed = jnp.einsum("bij,nj->bni", Qs, jnp.asarray(pts)) + t
    R_used = Qs.at[-1].set(jnp.eye(3))  # the last one is steered with the wrong pose
    rgb_b = jnp.broadcast_to(jnp.asarray(rgb), posed.shape)
    ts = jnp.broadcast_to(t, (len(Qs), 3))
    probe = _SteerProbe()
    variables = jax.jit(probe.init)(jax.random.PRNGKey(0), posed[:1], rgb_b[:1], R_used[:1], ts[:1])
    out = np.asarray(jax.jit(probe.apply)(variables, posed, rgb_b, R_used, ts))
    base = out[0]
    grid_err = np.abs(out[1:24] - base).max()
    assert grid_err < 1e-4 * max(1.0, np.abs(base).max()), grid_err
    # continuous rotations: approximate (the voxel grid is not rotation invariant); reported
    errs = [np.linalg.norm(o - base) / np.linalg.norm(base) for o in out[24:26]]
    print(f"steering, continuous rotations: relative error {np.mean(errs):.3f} (mean of 2)")
    assert np.mean(errs) < 1.0  # same order as the features, not garbage
    # and the check is sensitive: steering with the wrong pose breaks the equality
    assert np.abs(out[-1] - base).max() > 1e-2


def test_steer_rotations_agree_and_the_switch_is_checked():
    import pytest

    from ssconv_jax.models.steering import steer_rotation

    irreps = "1x0e+2x1o+1x3o+1x0o"  # l = 3 (the largest), a mul > 1, a pseudoscalar
    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.normal(size=(3, 3, 3)))[0]
    R = jnp.asarray(R * np.linalg.det(R)[:, None, None], jnp.float32)  # proper rotations
    t = jnp.asarray(rng.normal(size=(3, 3)), jnp.float32)
    p = jnp.asarray(rng.normal(size=(3, 5, 3)), jnp.float32)
    f = jnp.asarray(rng.normal(size=(3, 5, e3nn.Irreps(irreps).dim)), jnp.float32)

    def both(p, f, R, t):  # one compile: "auto" in eval mode ("fma") and "einsum"
        q, fast = steer(p, f, irreps, R, t, train=False)
        with steer_rotation("einsum"):
            q2, ref = steer(p, f, irreps, R, t, train=False)
        with steer_rotation("fma"):
            forced = steer(p, f, irreps, R, t)[1]
        back = jnp.einsum("bij,bnj->bni", jax.vmap(e3nn.Irreps(irreps).D_from_matrix)(R), fast)
        return q, q2, fast, ref, forced, back

    q, q2, fast, ref, forced, back = jax.jit(both)(p, f, R, t)
    np.testing.assert_array_equal(np.asarray(q), np.asarray(q2))
    np.testing.assert_array_equal(np.asarray(fast), np.asarray(forced))
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=1e-5, atol=1e-6)
    # and both are D(R)^T f: rotating back with D(R) gives f
    np.testing.assert_allclose(np.asarray(back), np.asarray(f), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="kind"):
        with steer_rotation("loop"):
            pass
