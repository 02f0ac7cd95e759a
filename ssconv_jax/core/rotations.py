"""Rotations and poses: Gram-Schmidt from two vectors, 6D -> matrix, geodesic distance, Euler
jitter, pose composition, and features rotated by the Wigner-D of their type (the kernels'
convention).

All functions are pure jnp and broadcast over leading batch axes. Rotations act on column
vectors (x' = R x); a pose (R, t) maps model points to the camera: p = R m + t.
"""

from __future__ import annotations

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp

__all__ = [
    "compose_poses",
    "euler_rotation",
    "geodesic_distance",
    "gram_schmidt",
    "random_jitter_rotation",
    "rotate_features",
    "rotation_from_6d",
]

_EPS = 1e-20  # keeps |v| = 0 finite without biasing small vectors (float32-safe)


def _normalize(v, eps=_EPS):
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + eps)


def gram_schmidt(a, b):
    """Rotation (..., 3, 3) whose first two columns span (a, b): e1 = a/|a|, e2 = the part of b
    orthogonal to e1, normalised, e3 = e1 x e2. Commutes with rotations: GS(Qa, Qb) = Q GS(a, b)."""
    e1 = _unit_or(a, jnp.asarray([1.0, 0.0, 0.0], a.dtype))
    # the axis least aligned with e1 (never parallel to it) completes a degenerate b
    axes = jnp.eye(3, dtype=a.dtype)
    fallback = jnp.cross(e1, axes[jnp.argmin(jnp.abs(e1), axis=-1)])
    e2 = _unit_or(b - jnp.sum(e1 * b, axis=-1, keepdims=True) * e1, fallback)
    e3 = jnp.cross(e1, e2)
    return jnp.stack([e1, e2, e3], axis=-1)


def _unit_or(v, fallback, tiny=1e-12):
    """v / |v|, or ``fallback`` / |fallback| where |v|^2 <= tiny (a vanishing or parallel vote
    mean, which an untrained or degenerate head can produce): the result is always a rotation,
    exactly equivariant wherever the input is not degenerate."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > tiny
    safe = jnp.where(ok, v, fallback)
    return safe / jnp.sqrt(jnp.sum(safe * safe, axis=-1, keepdims=True) + _EPS)


def rotation_from_6d(x):
    """(..., 6) -> (..., 3, 3): the 6D representation (two column vectors) via Gram-Schmidt."""
    return gram_schmidt(x[..., :3], x[..., 3:6])


def geodesic_distance(R1, R2):
    """Angle (radians) of R1 R2^T, (...,); clamped so that the gradient stays finite."""
    tr = jnp.trace(R1 @ jnp.swapaxes(R2, -1, -2), axis1=-2, axis2=-1)
    return jnp.arccos(jnp.clip((tr - 1.0) / 2.0, -1.0 + 1e-6, 1.0 - 1e-6))


def compose_poses(R1, t1, R2, t2):
    """(R1, t1) o (R2, t2) = (R1 R2, t1 + R1 t2): pose 2 is expressed in the frame of pose 1."""
    return R1 @ R2, t1 + jnp.einsum("...ij,...j->...i", R1, t2)


def euler_rotation(angles):
    """Rotation R_z(c) R_y(b) R_x(a) for angles (..., 3) = (a, b, c) in radians."""
    a, b, c = angles[..., 0], angles[..., 1], angles[..., 2]
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)

    def mat(rows):
        return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)

    rx = mat([[one, zero, zero], [zero, jnp.cos(a), -jnp.sin(a)], [zero, jnp.sin(a), jnp.cos(a)]])
    ry = mat([[jnp.cos(b), zero, jnp.sin(b)], [zero, one, zero], [-jnp.sin(b), zero, jnp.cos(b)]])
    rz = mat([[jnp.cos(c), -jnp.sin(c), zero], [jnp.sin(c), jnp.cos(c), zero], [zero, zero, one]])
    return rz @ ry @ rx


def random_jitter_rotation(key, shape=(), max_deg: float = 5.0):
    """Rotations (*shape, 3, 3) with each Euler angle uniform in +-max_deg degrees."""
    ang = jax.random.uniform(key, tuple(shape) + (3,), minval=-1.0, maxval=1.0)
    return euler_rotation(ang * jnp.deg2rad(max_deg))


def rotate_features(features, irreps, R, inverse: bool = False):
    """Apply D(R) (or D(R)^T with ``inverse``) to features (..., C) of type ``irreps``.

    R (..., 3, 3) broadcasts against the features' leading axes. One small D_l per distinct
    irrep, applied to each (mul, 2l + 1) block: no (C, C) block-diagonal matrix is built (that
    is what makes steering cheap to compile and run).
    """
    irreps = e3nn.Irreps(irreps)
    cache, pieces, start = {}, [], 0
    for mul, ir in irreps:
        if ir not in cache:
            fn = ir.D_from_matrix
            for _ in range(R.ndim - 2):
                fn = jax.vmap(fn)
            cache[ir] = fn(R).astype(features.dtype)
        D = cache[ir]  # (..., d, d)
        block = features[..., start: start + mul * ir.dim]
        block = block.reshape(block.shape[:-1] + (mul, ir.dim))
        eq = "...ji,...mj->...mi" if inverse else "...ij,...mj->...mi"
        lead = D.shape[:-2]
        Db = D.reshape(lead + (1,) * (block.ndim - 2 - len(lead)) + D.shape[-2:])
        pieces.append(jnp.einsum(eq, Db, block).reshape(block.shape[:-2] + (mul * ir.dim,)))
        start += mul * ir.dim
    return jnp.concatenate(pieces, axis=-1)
