"""The point encoder shared by every pose network: segmented cloud -> features at the points.

    points + RGB --voxelise (grid centred on the centroid)--> SparseTensor
      --backbone (EncoderConfig.variant)--> one feature level per stage
      --Tensor-to-Point--> per-point features of every level

With an equivariant backbone ("ss", "st") grid rotations of the cloud about its centroid permute
the voxels exactly, so the per-point features rotate with their Wigner-D matrices.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.point_voxel import point_features, tensor_to_point, voxelize
from ssconv_jax.core.reductions import masked_mean
from ssconv_jax.models.baselines import make_backbone
from ssconv_jax.models.configs import EncoderConfig

__all__ = ["EncodedCloud", "PointEncoder"]


class EncodedCloud(NamedTuple):
    """Output of :class:`PointEncoder` for a batch of B clouds of N points.

    level_features: per level, (B, N, C_l) features at the points (zero on invalid points).
    level_irreps: per level, the irreps string of its channels.
    center: (B, 3) centroid of the valid points; rel: (B, N, 3) points relative to it, in units
        of ``EncoderConfig.scale`` (the heads' length unit).
    in_grid: (B, N) bool, valid points that landed in a voxel: the only ones that may vote (a
        point outside the grid has no features; the original drops such points too).
    overflow: (B,) bool, some capacity was too small (results not trustworthy).
    n_dropped: (B,) int32 valid points outside the grid (counted, never silent).
    """

    level_features: list
    level_irreps: list
    center: jax.Array
    rel: jax.Array
    in_grid: jax.Array
    overflow: jax.Array
    n_dropped: jax.Array

    @property
    def features(self):
        """(B, N, sum C_l): all levels concatenated (the heads' input)."""
        return jnp.concatenate(self.level_features, -1)

    @property
    def irreps(self) -> str:
        return "+".join(self.level_irreps)


def centroid(points, valid):
    """(B, 3) mean of the valid points of (B, N, 3) clouds (valid (B, N))."""
    return masked_mean(points, valid, axis=1)


class PointEncoder(nn.Module):
    """Call ``(points (B, N, 3), rgb (B, N, 3), valid (B, N), train)`` -> :class:`EncodedCloud`."""

    config: EncoderConfig
    _: dataclasses.KW_ONLY

    @nn.compact
    def __call__(self, points, rgb, valid, train: bool = True) -> EncodedCloud:
        cfg = self.config
        # a NaN / inf point is dropped and counted (voxelize counts it in n_dropped); zeroing it
        # here keeps it out of the centroid and the relative positions as well
        given = jnp.asarray(valid, bool)
        finite = jnp.all(jnp.isfinite(points), axis=-1, keepdims=True)
        vg = jax.vmap(lambda p, f, v: voxelize(p, f, v, cfg.voxel_size, (cfg.grid,) * 3,
                                               capacity=cfg.input_capacity))(
            points, point_features(rgb, given), given)
        points = jnp.where(finite, points, 0.0)
        valid = given & finite[..., 0]
        levels = make_backbone(cfg.variant, cfg.spec, cfg.level_caps(), dropout=cfg.dropout,
                               dropout_per=cfg.dropout_per,
                               dataflow=cfg.dataflow, momentum=cfg.bn_momentum,
                               name="backbone")(vg.st, train=train)
        interp = functools.partial(tensor_to_point, method=cfg.interpolation)
        level_feats = [jax.vmap(lambda st, p, o, v, vs=vs: interp([st], p, o, [vs], v))(
            st, points, vg.origin, valid) for st, vs in zip(levels, cfg.level_voxel_sizes, strict=True)]
        center = centroid(points, valid)
        rel = (points - center[:, None]) / cfg.scale
        overflow = vg.st.overflow | jnp.any(jnp.stack([x.overflow for x in levels]), axis=0)
        in_grid = valid & (vg.point_row >= 0)
        return EncodedCloud(level_feats, [str(x.irreps) for x in levels], center, rel, in_grid,
                            overflow, vg.n_dropped)
