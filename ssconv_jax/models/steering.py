"""Feature-Steering (paper Sec. 4.1): re-express per-point features in a pose's frame and
refine them with a dilating and a submanifold SS-Conv block per level.

For a pose (R, t) (stop-gradient), points go to q = R^T (p - t) and each l-block of features to
D_l(R)^T f, with D from ``Irreps.D_from_matrix`` (the kernels' convention; the original steered
with a different one). If the input is rotated by Q and the pose with it (R -> Q R,
t -> Q t), q and the steered features are unchanged, so whatever follows is invariant.
"""

from __future__ import annotations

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

__all__ = ["FeatureSteering", "steer", "steering_of"]


def steer(points, features, irreps, R, t):
    """Steer one batch: points (B, N, 3) -> R^T (p - t); features (B, N, C) -> D(R)^T f.

    R (B, 3, 3), t (B, 3). Row-vector form: f' = f D(R), q = (p - t) R.
    """
    q = jnp.einsum("bni,bij->bnj", points - t[:, None, :], R)
    return q, rotate_features(features, as_irreps(irreps), R[:, None], inverse=True)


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
            q, f = steer(points, features[k], irreps, R, t)
            if self.refine is not None and not self.refine[k]:
                outs.append(jnp.where(valid[..., None], f, 0))
                continue
            vox = functools.partial(voxelize, voxel_size=self.voxel_sizes[k],
                                    spatial_shape=self.grid_shapes[k],
                                    capacity=self.capacities[k], irreps=irreps)
            vg = jax.vmap(vox)(q, f, valid)
            x = SSConvBlock(irreps, mode="dilating", out_capacity=self.dilate_capacities[k],
                            dropout=self.dropout,
                            dropout_per=self.dropout_per, dataflow=self.dataflow, momentum=self.momentum,
                            name=f"level{k}_dilate")(vg.st, train=train)
            x = SSConvBlock(irreps, dropout=self.dropout,
                            dropout_per=self.dropout_per, dataflow=self.dataflow,
                            momentum=self.momentum, name=f"level{k}_subm")(x, train=train)
            g = (q - vg.origin[:, None, :]) / self.voxel_sizes[k]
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
