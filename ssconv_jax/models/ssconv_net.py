"""SSConvNet: stages of SSConvBlocks sharing one rulebook per level, pooling between stages."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn

from ssconv_jax.core.conv import DEFAULT_DATAFLOW
from ssconv_jax.core.rulebook import conv_rulebook
from ssconv_jax.core.sparse import SparseTensor
from ssconv_jax.nn.block import SSConvBlock
from ssconv_jax.nn.pool import AvgPool

__all__ = ["SSConvNet", "run_stages"]


def run_stages(st: SparseTensor, stages, block, *, kernel_size: int = 3, pool_last: bool = True,
               level_capacities=None, pair_capacity=None, residual: bool = False) -> list[SparseTensor]:
    """The stage loop of the sparse networks (SS-Conv and the SP-Conv baseline); call it from a
    compact method. Per stage: one submanifold rulebook (window ``kernel_size``, pair lists of
    ``pair_capacity[s]``) shared by its blocks, ``block(s, b, irreps)(x, rulebook) -> y`` for
    each block (``x + y`` where ``residual`` and the types agree), then an average pool named
    ``pool{s}`` (row capacity ``level_capacities[s]``), except after the last stage unless
    ``pool_last``. Returns the per-stage outputs (after their pool): the feature levels."""
    levels, x, n = [], st, len(stages)
    for s, stage in enumerate(stages):
        pcap = None if pair_capacity is None else pair_capacity[s]
        rb = conv_rulebook(x, kernel_size, "submanifold", pair_capacity=pcap)
        for b, irreps in enumerate(stage):
            y = block(s, b, irreps)(x, rb)
            if residual and y.irreps == x.irreps:
                y = y.with_features(y.features + x.features)
            x = y
        if s < n - 1 or pool_last:
            cap = None if level_capacities is None else level_capacities[s]
            x = AvgPool(out_capacity=cap, name=f"pool{s}")(x)
        levels.append(x)
    return levels


class SSConvNet(nn.Module):
    """A plain steerable network.

    ``stages`` is a sequence of stages, each a sequence of block output irreps. Within a stage
    every block is a submanifold SS-Conv on one shared rulebook (built once per level); after
    every stage but the last (or all, with ``pool_last``) an average pool halves the grid.
    ``level_capacities`` optionally sets the row capacity of each pooled level (default: the
    previous level's capacity, which cannot overflow). ``momentum``: batch-norm running
    statistics (flax convention; the original's PyTorch 0.01 is 0.99 here). ``residual``: add
    each block's input to its output where their irreps agree (an identity shortcut).

    Returns the list of per-stage outputs (after their pool): the feature levels.
    """

    stages: Sequence[Sequence[object]]
    _: dataclasses.KW_ONLY
    kernel_size: int = 3
    dropout: float = 0.015
    dropout_per: str = "site"
    parity: bool = False
    pool_last: bool = True
    level_capacities: Sequence[int] | None = None
    pair_capacity: Sequence[int | None] | None = None
    dataflow: str = DEFAULT_DATAFLOW
    momentum: float = 0.99
    residual: bool = False

    @nn.compact
    def __call__(self, st: SparseTensor, train: bool = True) -> list[SparseTensor]:
        def block(s, b, irreps):
            conv = SSConvBlock(irreps, kernel_size=self.kernel_size, dropout=self.dropout,
                               dropout_per=self.dropout_per,
                               parity=self.parity, dataflow=self.dataflow, momentum=self.momentum,
                               name=f"stage{s}_block{b}")
            return lambda x, rb: conv(x, rb, train=train)

        return run_stages(st, self.stages, block, kernel_size=self.kernel_size,
                          pool_last=self.pool_last, level_capacities=self.level_capacities,
                          pair_capacity=self.pair_capacity, residual=self.residual)
