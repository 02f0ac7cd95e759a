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


def _head(n=3):
    irreps = e3nn.Irreps("2x0e + 2x1o + 2x2e + 2x3o")
    head = EquivariantPoseHead(irreps, n_objects=2, hidden=("8x0e + 4x1o + 2x2e", "8x0e + 4x1o"),
                               products=4)
    f = jax.random.normal(jax.random.PRNGKey(0), (2, n, irreps.dim))
    rel = jax.random.normal(jax.random.PRNGKey(1), (2, n, 3))
    idx = jnp.asarray([0, 1], jnp.int32)
    valid = jnp.asarray([[True] * n, [True] * (n - 1) + [False]])
    v = jax.jit(head.init)(jax.random.PRNGKey(2), f, rel, idx, valid)
    return irreps, head, v, f, rel, idx, valid


def test_equivariant_head_every_input_type_reaches_the_votes():
    """The Jacobian of the votes with respect to each l-block of the features is non-zero at
    initialisation, for every l (the old e3nn.flax.Linear head cut l = 2 and 3 off)."""
    irreps, head, v, f, rel, idx, valid = _head()
    J = jax.jit(jax.jacobian(lambda x: head.apply(v, x, rel, idx, valid)))(f)  # (2,3,3,3, 2,3,dim)
    reach = {}
    for (_, ir), sl in zip(irreps, irreps.slices(), strict=True):
        reach[ir.l] = float(jnp.abs(J[..., sl]).max())
    print("max |d votes / d features| per input l:", reach)
    assert all(reach[l] > 1e-3 for l in (0, 1, 2, 3)), reach
    # the invalid point does not reach the other points' votes (it is left out of the summary)
    assert float(jnp.abs(J[1, :2, :, :, 1, 2]).max()) == 0.0
    assert float(jnp.abs(J[0, :2, :, :, 0, 2]).max()) > 0.0  # a valid one does


def test_equivariant_head_is_equivariant_under_continuous_rotations():
    irreps, head, v, f, rel, idx, valid = _head()
    apply = jax.jit(head.apply)  # one compile for the four calls (eager e3nn is slow)
    out = apply(v, f, rel, idx, valid)
    for k in range(3):
        Q = e3nn.rand_matrix(jax.random.PRNGKey(10 + k), ())
        outQ = apply(v, f @ irreps.D_from_matrix(Q).T, rel @ Q.T, idx, valid)
        err = float(jnp.abs(outQ - jnp.einsum("ij,bnkj->bnki", Q, out)).max())
        assert err < 1e-5 * max(1.0, float(jnp.abs(out).max())), err
    assert float(jnp.abs(out).max()) > 1e-3  # not trivially zero
