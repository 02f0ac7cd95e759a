"""Per-point pose heads and the pose they vote for.

Both heads map per-point features (and the point's position relative to the centroid) to, per
object class, a translation offset and two rotation vectors. The pose is then

    t = c + mean_i (x_i + o_i) * scale        (x_i = (p_i - c) / scale, c = centroid)
    R = GramSchmidt(mean_i a_i / |a_i|, mean_i b_i / |b_i|)

* ``MLPPoseHead`` (the original's): an MLP on all feature channels as plain numbers; outputs a
  3-vector offset and a 6D rotation. Not equivariant.
* ``EquivariantPoseHead`` (ours): gated e3nn layers with products of types (every input l
  reaches the votes) and an equivariant summary of the whole cloud; the outputs are three l = 1
  vectors, so rotating the input rotates o, a, b and hence (R, t) exactly.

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

__all__ = ["EquivariantPoseHead", "MLPPoseHead", "HEADS", "VOTE_MODES", "make_head", "pose_from_votes",
           "vote_axes"]


def _select(x, obj_index, n_objects: int):
    """x (B, N, n_objects * k, ...) -> (B, N, k, ...) of each sample's object."""
    b, n = x.shape[:2]
    x = x.reshape((b, n, n_objects, -1) + x.shape[3:])
    return jnp.take_along_axis(x, obj_index.reshape((b, 1, 1) + (1,) * (x.ndim - 3)), axis=2)[:, :, 0]


VOTE_MODES = ("unit", "weighted")


def pose_from_votes(vectors, rel, center, valid, scale: float, votes: str = "unit"):
    """Pose (R (B, 3, 3), t (B, 3)) from per-point votes.

    vectors: (B, N, 3, 3) = [offset, a, b] per point; rel: (B, N, 3) positions relative to
    ``center`` (B, 3) in units of ``scale`` metres; valid: (B, N).

    t = center + scale * mean over valid points of (rel + offset): each point votes for the
    object centre. R = Gram-Schmidt of the means of the a and b votes (columns 0 and 1): with
    ``votes="unit"`` (the original's) each vote is normalised first, so every point counts the
    same; with ``"weighted"`` the raw vectors are averaged, so a point counts with the length of
    its vote, and a point whose neighbourhood does not decide the orientation (a flat patch, a
    near-symmetric part) can abstain by voting short (trained towards the unit axes by L2, its
    vote shrinks to the mean of the axes it cannot tell apart).
    """
    t = center + scale * masked_mean(rel + vectors[:, :, 0], valid, axis=1)

    def mean(v):
        if votes == "unit":
            v = v / jnp.sqrt(jnp.sum(v * v, -1, keepdims=True) + 1e-12)
        return masked_mean(v, valid, axis=1)

    return gram_schmidt(mean(vectors[:, :, 1]), mean(vectors[:, :, 2])), t


def vote_axes(vectors, votes: str = "unit"):
    """The rotation votes (..., 2, 3) = [a, b] as the vote losses compare them with the label's
    axes: unit vectors (``votes="unit"``) or the raw ones (``"weighted"``)."""
    v = vectors[..., 1:, :]
    if votes == "unit":
        v = v / jnp.sqrt(jnp.sum(v * v, -1, keepdims=True) + 1e-12)
    return v


def _rotational(irreps) -> e3nn.Irreps:
    """The same irreps with every parity even. The pose only has to follow proper rotations
    (SO(3)), under which 1o and 1e transform alike; relabelling lets products such as
    2e x 2e -> 1 (a pseudo-vector under reflections) feed the vector votes, which e3nn's parity
    bookkeeping would otherwise forbid."""
    return e3nn.Irreps([(mul, (ir.l, 1)) for mul, ir in e3nn.Irreps(irreps)])


def _gated(x, irreps, name):
    """e3nn Linear to ``irreps`` plus one gate scalar per l > 0 field, then the gate."""
    irreps = e3nn.Irreps(irreps)
    n_gates = sum(mul for mul, ir in irreps if ir.l > 0)
    y = e3nn.flax.Linear(e3nn.Irreps(f"{n_gates}x0e") + irreps if n_gates else irreps, name=name)(x)
    return e3nn.gate(y.regroup())


def _products(x, mul: int, lmax_out: int, name: str):
    """Pairwise products of types: two linear projections a, b of ``x`` multiplied field by field
    (e3nn elementwise tensor product), pairing l = (0, 1, 2, 3) of a with l = (1, 1, 1, 2) of b.
    Every input l then reaches every output l <= ``lmax_out``, l = 2 and 3 included (0 x 1 -> 1,
    1 x 1 -> 0, 1, 2, 2 x 1 -> 1, 2, 3, 3 x 2 -> 1 ... 5): the self-interaction a plain e3nn
    Linear (which connects equal irreps only) cannot do. Shape (..., dim) -> (..., dim')."""
    ls = sorted({ir.l for _, ir in x.irreps})
    partner = {0: 1, 1: 1, 2: 1, 3: 2}
    a = e3nn.flax.Linear(e3nn.Irreps([(mul, (l, 1)) for l in ls]), name=f"{name}_a")(x)
    b = e3nn.flax.Linear(e3nn.Irreps([(mul, (partner.get(l, 1), 1)) for l in ls]),
                         name=f"{name}_b", force_irreps_out=True)(x)
    keep = [e3nn.Irrep(l, 1) for l in range(lmax_out + 1)]
    return e3nn.elementwise_tensor_product(a, b, filter_ir_out=keep).regroup()


class EquivariantPoseHead(nn.Module):
    """Equivariant per-point head: features (B, N, C) of type ``irreps_in`` plus the relative
    position (a vector) -> (B, N, 3, 3) vectors [offset, a, b] for each sample's object.

    Each hidden layer: x -> gate(Linear([x, products(x)])), with the type products of
    :func:`_products`, so every input type (l = 0 ... 3) reaches the l = 1 votes. With
    ``context`` the mean over the valid points of the input features (an equivariant summary of
    the whole visible surface) is appended to every point's features first: a point far from a
    mug's handle still sees where the handle is.

    hidden: irreps of each hidden layer (before the gate adds its gate scalars); products: the
    multiplicity of each projection multiplied in :func:`_products`. Every output is an l = 1
    vector, so the pose rotates with the input exactly (SO(3); parities are not tracked, see
    :func:`_rotational`).
    """

    irreps_in: object
    _: dataclasses.KW_ONLY
    n_objects: int = 1
    hidden: Sequence[str] = ("64x0e + 32x1e + 16x2e + 8x3e", "64x0e + 32x1e + 8x2e")
    products: int = 16
    context: bool = True
    n_scalars: int = 0

    @nn.compact
    def __call__(self, features, rel, obj_index, valid=None):
        f = e3nn.IrrepsArray(_rotational(self.irreps_in), features)
        parts = [f, e3nn.IrrepsArray("1x1e", rel)]
        if self.context:
            w = jnp.ones(features.shape[:2], bool) if valid is None else valid
            g = masked_mean(features, w, axis=1)[:, None]
            parts.append(e3nn.IrrepsArray(f.irreps, jnp.broadcast_to(g, features.shape)))
        x = e3nn.concatenate(parts).regroup()
        for i, irreps in enumerate(self.hidden):
            lmax = max(ir.l for _, ir in e3nn.Irreps(irreps))
            x = e3nn.concatenate([x, _products(x, self.products, lmax, f"products{i}")]).regroup()
            x = _gated(x, _rotational(irreps), f"linear{i}")
        n, k = self.n_objects, self.n_scalars
        out_irreps = f"{3 * n}x1e" + (f" + {k * n}x0e" if k else "")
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


def make_head(config, irreps_in, *, n_objects: int, n_scalars: int = 0, name: str | None = None):
    """The head module of a :class:`~ssconv_jax.models.configs.HeadConfig`."""
    return HEADS[config.kind](irreps_in, n_objects=n_objects, n_scalars=n_scalars, name=name,
                              **config.module_kwargs())
