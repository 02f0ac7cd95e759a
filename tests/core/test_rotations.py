"""Rotations and poses, directly: Gram-Schmidt, 6D rotations, pose composition, geodesic
distance, Euler jitter, and rotate_features against e3nn's D_from_matrix (and its inverse)."""

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.rotations import (
    compose_poses,
    geodesic_distance,
    gram_schmidt,
    random_jitter_rotation,
    rotate_features,
    rotation_from_6d,
)

Q = e3nn.rand_matrix(jax.random.PRNGKey(0), (5,))


def test_gram_schmidt_is_a_rotation_spanning_a_and_b_and_commutes_with_rotations():
    r = np.random.default_rng(0)
    a, b = r.normal(size=(5, 3)), r.normal(size=(5, 3))
    R = np.asarray(gram_schmidt(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_allclose(R[:, :, 0], a / np.linalg.norm(a, axis=1, keepdims=True), atol=1e-6)
    # b lies in the plane of the first two columns, on the positive side of e2
    assert np.all(np.abs(np.einsum("bi,bi->b", R[:, :, 2], b)) < 1e-5)
    assert np.all(np.einsum("bi,bi->b", R[:, :, 1], b) > 0)
    RQ = np.asarray(gram_schmidt(jnp.einsum("bij,bj->bi", Q, a), jnp.einsum("bij,bj->bi", Q, b)))
    np.testing.assert_allclose(RQ, np.asarray(Q) @ R, atol=1e-5)
    # an identity 6D vector gives the identity
    np.testing.assert_allclose(rotation_from_6d(jnp.asarray([1.0, 0, 0, 0, 1, 0])), np.eye(3), atol=1e-7)


def test_compose_poses_maps_points_like_applying_both():
    r = np.random.default_rng(1)
    t1, t2 = r.normal(size=(5, 3)), r.normal(size=(5, 3))
    R2 = e3nn.rand_matrix(jax.random.PRNGKey(1), (5,))
    R, t = compose_poses(Q, jnp.asarray(t1), R2, jnp.asarray(t2))
    m = r.normal(size=(5, 3))
    direct = np.einsum("bij,bj->bi", Q, np.einsum("bij,bj->bi", R2, m) + t2) + t1
    np.testing.assert_allclose(np.einsum("bij,bj->bi", R, m) + t, direct, atol=1e-5)


def test_geodesic_distance_and_jitter_bounds():
    ang = np.deg2rad(np.array([0.0, 10.0, 90.0, 170.0]))
    Rz = np.stack([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in ang])
    d = np.asarray(geodesic_distance(jnp.asarray(Rz, jnp.float32), jnp.eye(3)))
    np.testing.assert_allclose(d[1:], ang[1:], atol=1e-3)
    assert d[0] < 2e-3  # clamped for a finite gradient
    J = np.asarray(random_jitter_rotation(jax.random.PRNGKey(2), (200,), 5.0))
    # three Euler angles of at most 5 deg each: at most ~8.7 deg in all
    assert np.rad2deg(np.asarray(geodesic_distance(jnp.asarray(J), jnp.eye(3)))).max() < 5 * np.sqrt(3)


def test_rotate_features_agrees_with_d_from_matrix_and_round_trips():
    irreps = e3nn.Irreps("2x0e + 1x1o + 2x2e + 1x3o")
    f = jax.random.normal(jax.random.PRNGKey(3), (5, 7, irreps.dim))
    D = jax.jit(jax.vmap(irreps.D_from_matrix))(Q)  # (5, dim, dim) block diagonal
    want = jnp.einsum("bij,bnj->bni", D, f)
    rotate = jax.jit(rotate_features, static_argnames=("irreps", "inverse"))  # eager e3nn is slow
    got = rotate(f, irreps, Q[:, None])
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)
    back = rotate(got, irreps, Q[:, None], inverse=True)
    np.testing.assert_allclose(np.asarray(back), np.asarray(f), atol=1e-5)
    # l = 1 is (x, y, z): D^1(R) = R
    vec = rotate(f[..., 2:5], "1x1o", Q[:, None])
    np.testing.assert_allclose(np.asarray(vec), np.einsum("bij,bnj->bni", Q, f[..., 2:5]), atol=1e-5)


def test_gram_schmidt_is_a_rotation_for_degenerate_votes():
    """A vanishing or parallel vote mean (an untrained head, a head on scalar features) still
    gives a rotation: a fallback axis completes the frame instead of a non-unit column."""
    cases = [([1, 2, 3], [2, 4, 6]), ([0, 0, 0], [0, 1, 0]), ([1e-9, 0, 0], [0, 1e-9, 0]),
             ([0, 0, 0], [0, 0, 0]), ([0, 0, 2], [0, 0, -1e-8])]
    R = np.asarray(gram_schmidt(jnp.asarray([c[0] for c in cases], jnp.float32),
                                jnp.asarray([c[1] for c in cases], jnp.float32)))
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    np.testing.assert_allclose(R[0, :, 0], np.asarray([1, 2, 3]) / np.sqrt(14), atol=1e-6)  # e1 kept
