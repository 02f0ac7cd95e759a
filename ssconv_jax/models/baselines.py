"""The paper's four convolution variants of a backbone (Table 1): one layer plan, four dataflows.

======== =============================================================================== =========
variant  convolution                                                                     params
======== =============================================================================== =========
``ss``   SS-Conv: steerable kernels on sparse rulebooks (:class:`~.backbones.Backbone`)  steerable
``st``   ST-Conv: the same steerable kernels as a dense ``lax`` convolution of the grid  = ``ss``
``sp``   SP-Conv: ordinary (27, C_in, C_out) kernels on our sparse rulebooks             ordinary
``dense`` Dense-Conv: ordinary kernels as a dense ``lax`` convolution                     = ``sp``
======== =============================================================================== =========

The non-steerable variants use channel widths equal to the steerable blocks' total dimensions
(``steerable_irreps(m).dim``, as in the paper), batch norm + ReLU instead of the steerable norm
+ gate, and the same 2^3 average pooling. ``st`` has exactly the parameter tree of ``ss`` and
``dense`` exactly that of ``sp``, so one set of parameters runs through both dataflows.

The dense variants are *dense* networks, as the paper's baselines: every layer convolves the
whole grid ("SAME" padding), so features spread off the occupied voxels, and batch-norm
statistics run over every grid site. Their levels are read back at the occupied sites of each
level (the sites the sparse variants have), so the same Tensor-to-Point and head follow.
``masked=True`` instead zeroes every conv output off the occupied sites and takes the
statistics there: the dense computation of a submanifold network, equal to ``ss`` / ``sp`` at
the active sites (this is what the tests compare; see tests/models/test_baselines.py).

All four are exactly equivariant (``ss``, ``st``) or not (``sp``, ``dense``) under the 24 grid
rotations on even-sized grids.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import e3nn_jax as e3nn
import flax.linen as nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.basis import DEFAULT_SIGMA, num_basis, steerable_kernel
from ssconv_jax.core.conv import DEFAULT_DATAFLOW, sparse_conv
from ssconv_jax.core.gate import gate, gate_irreps
from ssconv_jax.core.pool import avg_pool
from ssconv_jax.core.sparse import SparseTensor
from ssconv_jax.models.backbones import Backbone, BackboneSpec
from ssconv_jax.models.ssconv_net import run_stages
from ssconv_jax.nn.dropout import FieldDropout
from ssconv_jax.nn.norm import SteerableBatchNorm

__all__ = ["VARIANTS", "DenseBackbone", "SparsePlainBackbone", "dense_avg_pool", "dense_conv",
           "level_sites", "make_backbone", "plain_irreps", "read_back"]

VARIANTS = ("ss", "st", "sp", "dense")


def plain_irreps(muls: Sequence[int]) -> e3nn.Irreps:
    """The non-steerable width of a block with steerable multiplicities ``muls``: as many
    scalar channels as the steerable type has dimensions (sum_l m_l (2l + 1))."""
    return e3nn.Irreps(f"{sum(m * (2 * l + 1) for l, m in enumerate(muls))}x0e")


def dense_conv(grid, kernel):
    """Dense 3D cross-correlation, "SAME" padding: grid (B, X, Y, Z, C_in), kernel DHWIO
    (s, s, s, C_in, C_out) -> (B, X, Y, Z, C_out) (what sparse_conv computes at active sites)."""
    return jax.lax.conv_general_dilated(grid, kernel.astype(grid.dtype), (1, 1, 1), "SAME",
                                        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))


def dense_avg_pool(grid):
    """2^3 / stride-2 average pooling of (B, X, Y, Z, C), dividing by 8 (as ``avg_pool`` with
    ``divide="window"``); odd sizes are zero-padded at the end (the rulebooks' ceil mode)."""
    B, X, Y, Z, C = grid.shape
    grid = jnp.pad(grid, ((0, 0), (0, X % 2), (0, Y % 2), (0, Z % 2), (0, 0)))
    X, Y, Z = grid.shape[1:4]
    return grid.reshape(B, X // 2, 2, Y // 2, 2, Z // 2, 2, C).mean(axis=(2, 4, 6))


def read_back(grid, sites: SparseTensor):
    """Features (B, capacity, C) of a dense grid (B, X, Y, Z, C) at the rows of ``sites``
    (a stacked SparseTensor on the same grid); zero on padding rows."""
    def one(g, c, m):
        f = g.at[c[:, 0], c[:, 1], c[:, 2]].get(mode="fill", fill_value=0)
        return jnp.where(m[:, None], f, 0)
    return jax.vmap(one)(grid, sites.coords, sites.mask)


def level_sites(st: SparseTensor, spec: BackboneSpec, level_capacities=None) -> list[SparseTensor]:
    """The occupied sites of every stage's grid (before its pool) and of every level (after it):
    returns (stage_inputs, levels), pooled from ``st`` exactly as the sparse backbones pool."""
    n = len(spec.stages)
    stage_in, levels, x = [], [], st
    for s in range(n):
        stage_in.append(x)
        if s < n - 1 or spec.pool_last:
            cap = None if level_capacities is None else level_capacities[s]
            x = avg_pool(x, out_capacity=cap)
        levels.append(x)
    return stage_in, levels


def _as_rows(grid, mask, irreps) -> SparseTensor:
    """A dense grid viewed as a SparseTensor of X*Y*Z rows (for the norm / dropout modules,
    which only read features, mask and irreps; the coordinates are never used)."""
    B, X, Y, Z, C = grid.shape
    coords = jnp.zeros((B, X * Y * Z, 3), jnp.int32)
    return SparseTensor(coords, grid.reshape(B, -1, C), mask.reshape(B, -1), jnp.zeros((B,), bool),
                        irreps, (X, Y, Z))


class SteerableDenseConv(nn.Module):
    """ST-Conv: the steerable kernel of an :class:`~ssconv_jax.nn.SSConv` (same ``weights``
    parameter, same basis) applied densely by ``lax.conv_general_dilated``."""

    irreps_out: object
    _: dataclasses.KW_ONLY
    kernel_size: int = 3
    parity: bool = False
    band_limit: Sequence[int] | None = None
    sigma: float = DEFAULT_SIGMA

    @nn.compact
    def __call__(self, grid, irreps_in):
        irreps_out = e3nn.Irreps(self.irreps_out)
        kw = dict(band_limit=self.band_limit, parity=self.parity)
        n = num_basis(irreps_in, irreps_out, self.kernel_size, **kw)
        w = self.param("weights", nn.initializers.normal(1.0), (n,), jnp.float32)
        kernel = steerable_kernel(w, irreps_in, irreps_out, self.kernel_size, sigma=self.sigma, **kw)
        return dense_conv(grid, kernel)


class PlainConv(nn.Module):
    """An ordinary s^3 convolution kernel (s, s, s, C_in, C_out) (He-normal init, no bias: batch
    norm follows), applied sparsely over a rulebook or densely to a grid."""

    features: int
    _: dataclasses.KW_ONLY
    kernel_size: int = 3

    @nn.compact
    def kernel(self, c_in: int):
        s = self.kernel_size
        return self.param("kernel", nn.initializers.he_normal(), (s, s, s, c_in, self.features),
                          jnp.float32)

    def __call__(self, x, rulebook=None, dataflow: str = DEFAULT_DATAFLOW):
        if isinstance(x, SparseTensor):
            k = self.kernel(x.features.shape[-1])
            return sparse_conv(x, k, rulebook=rulebook, irreps_out=f"{self.features}x0e",
                               dataflow=dataflow)
        return dense_conv(x, self.kernel(x.shape[-1]))


class _DenseBlock(nn.Module):
    """One dense block, parameter names as SSConvBlock's: conv -> norm -> gate / ReLU -> dropout."""

    irreps_out: object
    _: dataclasses.KW_ONLY
    steerable: bool
    dropout: float
    dropout_per: str = "site"
    momentum: float
    masked: bool

    @nn.compact
    def __call__(self, grid, mask, irreps_in, train: bool):
        irreps_out = e3nn.Irreps(self.irreps_out)
        if self.steerable:
            conv_irreps = gate_irreps(irreps_out)
            y = SteerableDenseConv(conv_irreps, name="conv")(grid, irreps_in)
        else:
            conv_irreps = irreps_out
            y = PlainConv(irreps_out.dim, name="conv")(grid)
        stat_mask = mask if self.masked else jnp.ones(mask.shape, bool)
        x = _as_rows(y, stat_mask, conv_irreps)
        x = SteerableBatchNorm(momentum=self.momentum, name="norm")(x, use_running_average=not train)
        f = gate(x.features, irreps_out) if self.steerable else jax.nn.relu(x.features)
        x = x.with_features(f, irreps_out)
        if self.dropout > 0:
            x = FieldDropout(self.dropout, per=self.dropout_per, name="dropout")(x, deterministic=not train)
        return x.features.reshape(grid.shape[:4] + (irreps_out.dim,))


class _DenseNet(nn.Module):
    stages: Sequence[Sequence[object]]
    _: dataclasses.KW_ONLY
    steerable: bool
    pool_last: bool
    dropout: float
    dropout_per: str = "site"
    momentum: float
    masked: bool
    residual: bool = False

    @nn.compact
    def __call__(self, st: SparseTensor, stage_in, train: bool):
        grid, irreps = st.to_dense(), st.irreps
        outs, n = [], len(self.stages)
        for s, stage in enumerate(self.stages):
            sites = stage_in[s]
            mask = _occupancy(sites)
            for b, irr in enumerate(stage):
                y = _DenseBlock(irr, steerable=self.steerable, dropout=self.dropout,
                                dropout_per=self.dropout_per,
                                momentum=self.momentum, masked=self.masked,
                                name=f"stage{s}_block{b}")(grid, mask, irreps, train)
                if self.residual and e3nn.Irreps(irr) == irreps:
                    y = y + grid
                grid, irreps = y, e3nn.Irreps(irr)
            if s < n - 1 or self.pool_last:
                grid = dense_avg_pool(grid)
            outs.append((grid, irreps))
        return outs


def _occupancy(sites: SparseTensor):
    """Dense occupancy (B, X, Y, Z) bool of a stacked SparseTensor."""
    def one(c, m):
        g = jnp.zeros(sites.spatial_shape, bool)
        return g.at[c[:, 0], c[:, 1], c[:, 2]].set(m, mode="drop")
    return jax.vmap(one)(sites.coords, sites.mask)


class DenseBackbone(nn.Module):
    """ST-Conv (``steerable=True``) or Dense-Conv backbone on the densified input grid.

    Call ``(st, train)`` with a stacked SparseTensor like :class:`~.backbones.Backbone`;
    returns the levels as SparseTensors on the occupied sites of each level (read back from
    the dense grids; ``level_capacities`` as in Backbone). See the module docstring for
    ``masked``.
    """

    spec: BackboneSpec
    _: dataclasses.KW_ONLY
    steerable: bool = True
    level_capacities: Sequence[int] | None = None
    dropout: float = 0.015
    dropout_per: str = "site"
    momentum: float = 0.99
    masked: bool = False

    @nn.compact
    def __call__(self, st: SparseTensor, train: bool = True) -> list[SparseTensor]:
        if st.coords.ndim != 3:
            raise ValueError(f"st: DenseBackbone needs a stacked batch, got coords {st.coords.shape}")
        stages = self.spec.stage_irreps() if self.steerable else [
            [plain_irreps(m) for m in stage] for stage in self.spec.stages]
        stage_in, levels = level_sites(st, self.spec, self.level_capacities)
        outs = _DenseNet(stages, steerable=self.steerable, pool_last=self.spec.pool_last,
                         dropout=self.dropout,
                         dropout_per=self.dropout_per, momentum=self.momentum, masked=self.masked,
                         residual=self.spec.residual, name="net")(st, stage_in, train)
        return [lv.with_features(read_back(g, lv), irr) for lv, (g, irr) in zip(levels, outs, strict=True)]


class _SparsePlainBlock(nn.Module):
    irreps_out: object
    _: dataclasses.KW_ONLY
    dropout: float
    dropout_per: str = "site"
    momentum: float
    dataflow: str

    @nn.compact
    def __call__(self, st: SparseTensor, rulebook, train: bool) -> SparseTensor:
        irreps_out = e3nn.Irreps(self.irreps_out)
        x = PlainConv(irreps_out.dim, name="conv")(st, rulebook, self.dataflow)
        x = SteerableBatchNorm(momentum=self.momentum, name="norm")(x, use_running_average=not train)
        x = x.with_features(jax.nn.relu(x.features))
        if self.dropout > 0:
            x = FieldDropout(self.dropout, per=self.dropout_per, name="dropout")(x, deterministic=not train)
        return x


class _SparsePlainNet(nn.Module):
    stages: Sequence[Sequence[object]]
    _: dataclasses.KW_ONLY
    pool_last: bool
    level_capacities: Sequence[int] | None
    pair_capacity: Sequence[int | None] | None
    dropout: float
    dropout_per: str = "site"
    momentum: float
    dataflow: str
    residual: bool = False

    @nn.compact
    def __call__(self, st: SparseTensor, train: bool) -> list[SparseTensor]:
        def block(s, b, irreps):
            conv = _SparsePlainBlock(irreps, dropout=self.dropout,
                                     dropout_per=self.dropout_per, momentum=self.momentum,
                                     dataflow=self.dataflow, name=f"stage{s}_block{b}")
            return lambda x, rb: conv(x, rb, train)

        return run_stages(st, self.stages, block, pool_last=self.pool_last,
                          level_capacities=self.level_capacities, pair_capacity=self.pair_capacity,
                          residual=self.residual)


class SparsePlainBackbone(nn.Module):
    """SP-Conv backbone: ordinary sparse convolutions on one shared rulebook per level (same
    rulebooks, pooling and capacities as :class:`~.backbones.Backbone`), batch norm over active
    sites, ReLU, channel dropout (FieldDropout on 0e channels)."""

    spec: BackboneSpec
    _: dataclasses.KW_ONLY
    level_capacities: Sequence[int] | None = None
    pair_capacity: Sequence[int | None] | None = None
    dropout: float = 0.015
    dropout_per: str = "site"
    dataflow: str = DEFAULT_DATAFLOW
    momentum: float = 0.99

    @nn.compact
    def __call__(self, st: SparseTensor, train: bool = True) -> list[SparseTensor]:
        stages = [[plain_irreps(m) for m in stage] for stage in self.spec.stages]
        return _SparsePlainNet(stages, pool_last=self.spec.pool_last,
                               level_capacities=self.level_capacities,
                               pair_capacity=self.pair_capacity, dropout=self.dropout,
                               dropout_per=self.dropout_per,
                               momentum=self.momentum, dataflow=self.dataflow,
                               residual=self.spec.residual, name="net")(st, train)


def make_backbone(variant: str, spec: BackboneSpec, level_capacities=None, *, dropout: float = 0.015,
                  dropout_per: str = "site", dataflow: str = DEFAULT_DATAFLOW, momentum: float = 0.99,
                  masked: bool = False, pair_capacity=None, name: str | None = None) -> nn.Module:
    """The backbone module of ``variant`` (one of VARIANTS); all are called ``(st, train)`` and
    return the list of feature levels (SparseTensors on the same sites)."""
    if variant == "ss":
        return Backbone(spec, level_capacities=level_capacities, pair_capacity=pair_capacity,
                        dropout=dropout, dropout_per=dropout_per, dataflow=dataflow,
                        momentum=momentum, name=name)
    if variant == "sp":
        return SparsePlainBackbone(spec, level_capacities=level_capacities,
                                   pair_capacity=pair_capacity, dropout=dropout,
                                   dropout_per=dropout_per, dataflow=dataflow,
                                   momentum=momentum, name=name)
    if variant in ("st", "dense"):
        return DenseBackbone(spec, steerable=variant == "st", level_capacities=level_capacities,
                             dropout=dropout, dropout_per=dropout_per, momentum=momentum,
                             masked=masked, name=name)
    raise ValueError(f"variant: unknown {variant!r}; choose one of {VARIANTS}")
