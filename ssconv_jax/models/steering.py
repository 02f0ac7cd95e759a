"""Feature-Steering (paper Sec. 4.1): re-express per-point features in a pose's frame and
refine them with a dilating and a submanifold SS-Conv block per level.

For a pose (R, t) (stop-gradient), points go to q = R^T (p - t) and each l-block of features to
D_l(R)^T f, with D from ``Irreps.D_from_matrix`` (the kernels' convention; the original steered
with a different one). If the input is rotated by Q and the pose with it (R -> Q R,
t -> Q t), q and the steered features are unchanged, so whatever follows is invariant.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.checks import as_irreps
from ssconv_jax.core.conv import DEFAULT_DATAFLOW
from ssconv_jax.core.point_voxel import INTERPOLATIONS, voxelize
from ssconv_jax.core.rotations import rotate_features
from ssconv_jax.nn.block import SSConvBlock

__all__ = ["STEER_ROTATIONS", "FeatureSteering", "steer", "steer_rotation", "steering_of"]

#: How :func:`steer` applies D(R)^T to the features: "fma" skips the 0e blocks (D_0 = 1) and
#: writes each output component of an l-block as 2l + 1 multiply-adds of per-sample scalars,
#: which XLA fuses into one pass over the block; "einsum" is ``rotate_features`` (a batched
#: matmul with a 2l + 1 contraction). On XLA:CPU (the demo's four levels, batch 16, 256
#: points) "fma" is ~1.8x faster forward (5-12 ms against 9-20 ms) but its gradient ~2x slower
#: (the backward of the unrolled sums), so "auto" (default) takes "fma" for an eval-mode
#: forward (``train=False``) and "einsum" where gradients are taken. Same result to float
#: rounding (another summation order).
STEER_ROTATIONS = ("auto", "fma", "einsum")
_ROTATION = ["auto"]


@contextlib.contextmanager
def steer_rotation(kind: str):
    """Within the block, :func:`steer` rotates features with ``kind`` (:data:`STEER_ROTATIONS`;
    "einsum" everywhere is the previous implementation, kept for A/B measurements); read when a
    function is traced (a compiled function keeps the one it was traced with)."""
    if kind not in STEER_ROTATIONS:
        raise ValueError(f"kind: unknown {kind!r}; choose one of {STEER_ROTATIONS}")
    _ROTATION.append(kind)
    try:
        yield
    finally:
        _ROTATION.pop()


def _unrotate_fma(features, irreps, R):
    """D(R)^T f for features (B, N, C) of type ``irreps``, R (B, 3, 3): per l-block
    (B, N, mul, d), out[..., i] = sum_j f[..., j] D[b, j, i] as d fused multiply-adds."""
    cache, pieces, start = {}, [], 0
    for mul, ir in irreps:
        block = features[..., start: start + mul * ir.dim]
        start += mul * ir.dim
        if ir.l == 0 or mul == 0:  # D_0(R) = 1 for a rotation (det 1): the block is unchanged
            pieces.append(block)
            continue
        if ir not in cache:
            cache[ir] = jax.vmap(ir.D_from_matrix)(R).astype(features.dtype)[:, None, None]
        D = cache[ir]  # (B, 1, 1, d, d)
        x = block.reshape(block.shape[:-1] + (mul, ir.dim))
        cols = [sum(x[..., j] * D[..., j, i] for j in range(ir.dim)) for i in range(ir.dim)]
        pieces.append(jnp.stack(cols, -1).reshape(block.shape))
    return jnp.concatenate(pieces, axis=-1) if pieces else features


def steer(points, features, irreps, R, t, train: bool = True):
    """Steer one batch: points (B, N, 3) -> R^T (p - t); features (B, N, C) -> D(R)^T f.

    R (B, 3, 3) rotations, t (B, 3). Row-vector form: f' = f D(R), q = (p - t) R. The
    features' rotation is the one of :func:`steer_rotation`; with "auto" (default) ``train``
    says whether gradients will be taken ("einsum") or not ("fma", the faster forward).
    """
    q = jnp.einsum("bni,bij->bnj", points - t[:, None, :], R)
    irreps = as_irreps(irreps)
    kind = _ROTATION[-1]
    if kind == "fma" or (kind == "auto" and not train):
        return q, _unrotate_fma(features, irreps, R)
    return q, rotate_features(features, irreps, R[:, None], inverse=True)


class FeatureSteering(nn.Module):
    """Steer per-point features of every level into a pose's frame and refine them.

    Attributes:
        level_irreps: feature type of each level.
        voxel_sizes: voxel size (metres) of each level's grid; grid_shapes its shape.
        capacities: row capacity of each re-voxelised level; dilate_capacities: of the
            dilating conv's output (grows the active set by up to 27x).
        refine: per level, whether it is re-voxelised and refined by the two SS-Conv blocks
            (the paper: all). A level left out passes on its steered features D^T f unchanged
            (still exactly invariant; saves the costly high-channel levels on a CPU).
        interpolation: "trilinear" or "nearest3" (see interp.py), back to the points.

    Call ``(features, points, valid, R, t, train)`` with per-level features (B, N, C_k);
    returns (steered points q (B, N, 3), refined per-point features (B, N, sum C_k),
    in_grid (B, N) bool: valid points inside the steered grids (the only ones with refined
    features, so the only ones that may vote), overflow (B,) bool, n_dropped (B,) int32).
    """

    level_irreps: Sequence[object]
    _: dataclasses.KW_ONLY
    voxel_sizes: Sequence[float]
    grid_shapes: Sequence[Sequence[int]]
    capacities: Sequence[int]
    dilate_capacities: Sequence[int]
    refine: Sequence[bool] | None = None
    dropout: float = 0.015
    dropout_per: str = "site"
    dataflow: str = DEFAULT_DATAFLOW
    momentum: float = 0.99
    interpolation: str = "trilinear"

    @nn.compact
    def __call__(self, features, points, valid, R, t, train: bool = True):
        R, t = jax.lax.stop_gradient(R), jax.lax.stop_gradient(t)
        outs, overflow, dropped = [], False, 0
        q, in_grid = None, valid
        for k, irreps in enumerate(self.level_irreps):
            irreps = as_irreps(irreps)
            with jax.named_scope(f"level{k}_steer"):
                q, f = steer(points, features[k], irreps, R, t, train)
            if self.refine is not None and not self.refine[k]:
                outs.append(jnp.where(valid[..., None], f, 0))
                continue
            vox = functools.partial(voxelize, voxel_size=self.voxel_sizes[k],
                                    spatial_shape=self.grid_shapes[k],
                                    capacity=self.capacities[k], irreps=irreps)
            with jax.named_scope(f"level{k}_voxelize"):  # named for the profiles
                vg = jax.vmap(vox)(q, f, valid)
            x = SSConvBlock(irreps, mode="dilating", out_capacity=self.dilate_capacities[k],
                            dropout=self.dropout,
                            dropout_per=self.dropout_per, dataflow=self.dataflow, momentum=self.momentum,
                            name=f"level{k}_dilate")(vg.st, train=train)
            x = SSConvBlock(irreps, dropout=self.dropout,
                            dropout_per=self.dropout_per, dataflow=self.dataflow,
                            momentum=self.momentum, name=f"level{k}_subm")(x, train=train)
            g = (q - vg.origin[:, None, :]) / self.voxel_sizes[k]
            with jax.named_scope(f"level{k}_to_points"):
                fk, _ = jax.vmap(INTERPOLATIONS[self.interpolation])(x, g, valid)
            outs.append(fk)
            overflow = overflow | x.overflow | vg.st.overflow
            dropped = dropped + vg.n_dropped
            in_grid = in_grid & (vg.point_row >= 0)
        return q, jnp.concatenate(outs, -1), in_grid, overflow, dropped


def steering_of(config, level_irreps, name: str | None = None) -> FeatureSteering:
    """The FeatureSteering stage of a pose network's config (InstancePoseConfig or
    CategoryPoseConfig with ``steering`` set): one re-voxelised grid per encoder level, of the
    encoder's level shapes at ``config.steer_voxel_sizes``, with the steering part's capacities
    and refined levels and the encoder's dropout, dataflow, momentum and interpolation."""
    enc, st = config.encoder, config.steering
    caps, dilate = st.caps(enc, enc.level_shapes)
    return FeatureSteering(level_irreps, voxel_sizes=config.steer_voxel_sizes,
                           grid_shapes=enc.level_shapes, capacities=caps, dilate_capacities=dilate,
                           refine=st.refine_mask(enc.n_levels), dropout=enc.dropout,
                           dropout_per=enc.dropout_per,
                           dataflow=enc.dataflow, momentum=enc.bn_momentum,
                           interpolation=enc.interpolation, name=name)
