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
    parity: bool = False
    pool_last: bool = True
    level_capacities: Sequence[int] | None = None
    pair_capacity: Sequence[int | None] | None = None
    dataflow: str = DEFAULT_DATAFLOW
    momentum: float = 0.99
    residual: bool = False

    @nn.compact
    def __call__(self, st: SparseTensor, train: bool = True) -> list[SparseTensor]:
        levels = []
        x = st
        n = len(self.stages)
        for s, stage in enumerate(self.stages):
            pcap = None if self.pair_capacity is None else self.pair_capacity[s]
            rb = conv_rulebook(x, self.kernel_size, "submanifold", pair_capacity=pcap)
            for b, irreps in enumerate(stage):
                y = SSConvBlock(irreps, kernel_size=self.kernel_size, dropout=self.dropout,
                                parity=self.parity, dataflow=self.dataflow,
                                momentum=self.momentum, name=f"stage{s}_block{b}")(x, rb, train=train)
                if self.residual and y.irreps == x.irreps:
                    y = y.with_features(y.features + x.features)
                x = y
            if s < n - 1 or self.pool_last:
                cap = None if self.level_capacities is None else self.level_capacities[s]
                x = AvgPool(out_capacity=cap, name=f"pool{s}")(x)
            levels.append(x)
        return levels
