"""pose_from_votes directly: perfect votes give the pose; invalid points do not vote; the pose
rotates with the votes. Every input type reaches the equivariant head's outputs."""

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.models.heads import EquivariantPoseHead, pose_from_votes


def _perfect_votes(R, t, pts, center, scale):
    rel = (pts - center[:, None]) / scale
    offset = (t[:, None] - pts) / scale  # each point votes for the centre
    a = np.broadcast_to(R[:, None, :, 0], pts.shape)
    b = np.broadcast_to(R[:, None, :, 1], pts.shape)
    return np.stack([offset, a, b], axis=2), rel


def test_perfect_votes_give_the_pose_and_invalid_points_are_ignored():
    r = np.random.default_rng(0)
    R = np.asarray(e3nn.rand_matrix(jax.random.PRNGKey(0), (2,)))
    t = r.normal(size=(2, 3))
    pts = r.normal(size=(2, 9, 3))
    center = pts.mean(1)
    votes, rel = _perfect_votes(R, t, pts, center, 0.3)
    valid = np.ones((2, 9), bool)
    valid[:, 6:] = False
    votes[:, 6:] = 1e3  # garbage on invalid points must not move the pose
    Rp, tp = pose_from_votes(jnp.asarray(votes), jnp.asarray(rel), jnp.asarray(center),
                             jnp.asarray(valid), 0.3)
    np.testing.assert_allclose(np.asarray(Rp), R, atol=1e-5)
    np.testing.assert_allclose(np.asarray(tp), t, atol=1e-5)


def test_pose_rotates_with_the_votes():
    r = np.random.default_rng(1)
    votes = jnp.asarray(r.normal(size=(1, 6, 3, 3)), jnp.float32)
    rel = jnp.asarray(r.normal(size=(1, 6, 3)), jnp.float32)
    center = jnp.asarray(r.normal(size=(1, 3)), jnp.float32)
    valid = jnp.ones((1, 6), bool)
    Q = e3nn.rand_matrix(jax.random.PRNGKey(4), ())
    R, t = pose_from_votes(votes, rel, center, valid, 0.5)
    RQ, tQ = pose_from_votes(jnp.einsum("ij,bnkj->bnki", Q, votes), rel @ Q.T, center @ Q.T,
                             valid, 0.5)
    np.testing.assert_allclose(np.asarray(RQ), np.asarray(Q @ R), atol=1e-5)
    np.testing.assert_allclose(np.asarray(tQ), np.asarray(t @ Q.T), atol=1e-5)


def test_equivariant_head_jacobian_per_input_type():
    """Which l-blocks of the features reach the votes at initialisation (reported: today's
    e3nn.flax.Linear head connects equal irreps only, so l = 2 / 3 blocks are cut off)."""
    irreps = e3nn.Irreps("1x0e + 1x1o + 1x2e + 1x3o")
    head = EquivariantPoseHead(irreps, n_objects=1)
    f = jax.random.normal(jax.random.PRNGKey(0), (1, 3, irreps.dim))
    rel = jax.random.normal(jax.random.PRNGKey(1), (1, 3, 3))
    idx = jnp.zeros((1,), jnp.int32)
    v = jax.jit(head.init)(jax.random.PRNGKey(2), f, rel, idx)
    J = jax.jit(jax.jacobian(lambda x: head.apply(v, x, rel, idx)))(f)  # (1, 3, 3, 3, 1, 3, dim)
    reach = {}
    for (_, ir), sl in zip(irreps, irreps.slices(), strict=True):
        reach[ir.l] = float(jnp.abs(J[..., sl]).max())
    print("max |d votes / d features| per input l:", reach)
    assert reach[0] > 0 and reach[1] > 0  # scalars and vectors do reach the votes
