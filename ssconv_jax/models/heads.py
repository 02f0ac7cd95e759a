"""Per-point pose heads and the pose they vote for.

Both heads map per-point features (and the point's position relative to the centroid) to, per
object class, a translation offset and two rotation vectors. The pose is then

    t = c + mean_i (x_i + o_i) * scale        (x_i = (p_i - c) / scale, c = centroid)
    R = GramSchmidt(mean_i a_i / |a_i|, mean_i b_i / |b_i|)

* ``MLPPoseHead`` (the original's): an MLP on all feature channels as plain numbers; outputs a
  3-vector offset and a 6D rotation. Not equivariant.
* ``EquivariantPoseHead`` (ours): e3nn linear layers with gates; the outputs are three l = 1
  (1o) vectors, so rotating the input rotates o, a, b and hence (R, t) exactly.

With ``n_scalars > 0`` a head also returns that many per-point scalars per class (the
category-level network's size and NOCS votes); in the equivariant head they are 0e outputs,
so they do not change when the input rotates.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import e3nn_jax as e3nn
import flax.linen as nn
import jax.numpy as jnp

from ssconv_jax.core.reductions import masked_mean
from ssconv_jax.core.rotations import gram_schmidt

__all__ = ["EquivariantPoseHead", "MLPPoseHead", "HEADS", "pose_from_votes"]


def _select(x, obj_index, n_objects: int):
    """x (B, N, n_objects * k, ...) -> (B, N, k, ...) of each sample's object."""
    b, n = x.shape[:2]
    x = x.reshape((b, n, n_objects, -1) + x.shape[3:])
    return jnp.take_along_axis(x, obj_index.reshape((b, 1, 1) + (1,) * (x.ndim - 3)), axis=2)[:, :, 0]


def pose_from_votes(vectors, rel, center, valid, scale: float):
    """Pose (R (B, 3, 3), t (B, 3)) from per-point votes.

    vectors: (B, N, 3, 3) = [offset, a, b] per point; rel: (B, N, 3) positions relative to
    ``center`` (B, 3) in units of ``scale`` metres; valid: (B, N).

    t = center + scale * mean over valid points of (rel + offset): each point votes for the
    object centre. R = Gram-Schmidt of the means of the unit a and b votes (columns 0 and 1).
    """
    t = center + scale * masked_mean(rel + vectors[:, :, 0], valid, axis=1)

    def unit_mean(v):
        return masked_mean(v / jnp.sqrt(jnp.sum(v * v, -1, keepdims=True) + 1e-12), valid, axis=1)

    return gram_schmidt(unit_mean(vectors[:, :, 1]), unit_mean(vectors[:, :, 2])), t


def _gated_linear(x, irreps, name):
    """e3nn Linear to ``irreps`` plus one gate scalar per l > 0 field, then the gate."""
    irreps = e3nn.Irreps(irreps)
    n_gates = sum(mul for mul, ir in irreps if ir.l > 0)
    y = e3nn.flax.Linear(e3nn.Irreps(f"{n_gates}x0e") + irreps if n_gates else irreps, name=name)(x)
    return e3nn.gate(y.regroup())


class EquivariantPoseHead(nn.Module):
    """Equivariant per-point head: features (B, N, C) of type ``irreps_in`` plus the relative
    position (a 1o vector) -> (B, N, 3, 3) vectors [offset, a, b] for each sample's object.

    hidden: irreps of each hidden layer (before the gate adds its gate scalars). Every output
    is an l = 1 vector, so the pose rotates with the input exactly.
    """

    irreps_in: object
    _: dataclasses.KW_ONLY
    n_objects: int = 1
    hidden: Sequence[str] = ("64x0e + 32x1o + 16x2e", "64x0e + 32x1o")
    n_scalars: int = 0

    @nn.compact
    def __call__(self, features, rel, obj_index, valid=None):
        x = e3nn.concatenate([e3nn.IrrepsArray(self.irreps_in, features),
                              e3nn.IrrepsArray("1x1o", rel)]).regroup()
        for i, irreps in enumerate(self.hidden):
            x = _gated_linear(x, irreps, f"linear{i}")
        n, k = self.n_objects, self.n_scalars
        out_irreps = f"{3 * n}x1o" + (f" + {k * n}x0e" if k else "")
        y = e3nn.flax.Linear(out_irreps, name="out")(x).array
        v = y[..., :9 * n].reshape(y.shape[:-1] + (3 * n, 3))
        v = _select(v, obj_index, n)
        if not k:
            return v
        return v, _select(y[..., 9 * n:], obj_index, n)


class MLPPoseHead(nn.Module):
    """The original's head: MLP on [rel, features] (all channels as numbers) -> offset and 6D."""

    irreps_in: object = None
    _: dataclasses.KW_ONLY
    n_objects: int = 1
    hidden: Sequence[int] = (256, 128)
    n_scalars: int = 0

    @nn.compact
    def __call__(self, features, rel, obj_index, valid=None):
        x = jnp.concatenate([rel, features], axis=-1)
        for i, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, name=f"dense{i}")(x))
        n, k = self.n_objects, self.n_scalars
        y = nn.Dense((9 + k) * n, name="out")(x)
        v = _select(y[..., :9 * n], obj_index, n).reshape(y.shape[:2] + (3, 3))
        # a fixed 6D offset so that the initial rotation is well defined (identity-ish)
        v = v + jnp.asarray([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        if not k:
            return v
        return v, _select(y[..., 9 * n:], obj_index, n)


HEADS = {"equivariant": EquivariantPoseHead, "mlp": MLPPoseHead}
