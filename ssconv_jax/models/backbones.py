"""Backbones Plain12, Plain24, Plain24Lite (REFERENCE.md) as configurable specs.

A spec lists stages; each stage is a list of block multiplicities per l = 0..3 and (except
the last) ends in a 2^3 average pool. Each stage's output (after its pool) is a feature level
for Tensor-to-Point.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import e3nn_jax as e3nn
import flax.linen as nn

from ssconv_jax.core.conv import DEFAULT_DATAFLOW
from ssconv_jax.core.irreps import steerable_irreps
from ssconv_jax.core.sparse import SparseTensor
from ssconv_jax.models.ssconv_net import SSConvNet

__all__ = ["BACKBONES", "Backbone", "BackboneSpec", "backbone_spec"]


@dataclass(frozen=True)
class BackboneSpec:
    """stages: per stage, the multiplicities (m_0, m_1, m_2, m_3) of each block's output.
    pool_last: also pool after the last stage (the published backbones do not).
    residual: add each block's input to its output where their types agree (x + block(x))."""

    name: str
    stages: tuple[tuple[tuple[int, ...], ...], ...]
    pool_last: bool = False
    residual: bool = False

    @property
    def num_layers(self) -> int:
        return sum(len(s) for s in self.stages)

    def stage_irreps(self) -> list[list[e3nn.Irreps]]:
        return [[steerable_irreps(m) for m in stage] for stage in self.stages]

    def level_irreps(self) -> list[e3nn.Irreps]:
        """Feature type of each level (the last block of each stage)."""
        return [steerable_irreps(stage[-1]) for stage in self.stages]

    def level_strides(self) -> list[int]:
        """Voxel size of each level in input voxels (2 per pool so far)."""
        n = len(self.stages)
        return [2 ** min(s + 1, n if self.pool_last else n - 1) for s in range(n)]


def _stages(plan: Sequence[tuple[int, tuple[int, ...]]], pools_after: Sequence[int]):
    """Expand [(count, muls), ...] into blocks and cut them into stages after ``pools_after``."""
    blocks = [tuple(m) for count, m in plan for _ in range(count)]
    cuts = [0, *pools_after, len(blocks)]
    return tuple(tuple(blocks[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=False))


def _m(k):
    return (k, k, k, k)


BACKBONES = {
    "plain12": BackboneSpec(
        "plain12",
        _stages([(1, _m(1)), (1, _m(2)), (3, _m(2)), (1, _m(4)), (3, _m(4)), (1, _m(8)),
                 (1, _m(8)), (1, _m(16))], pools_after=(2, 6, 10)),
    ),
    # a deeper residual network (not in the paper: Fig. 4's third curve): Plain24Lite's plan
    # with identity shortcuts around every block whose input and output types agree
    "res24lite": BackboneSpec(
        "res24lite", _stages([(3, _m(2)), (12, _m(4)), (9, _m(8))], pools_after=(6, 12, 18)),
        residual=True,
    ),
    "plain24": BackboneSpec(
        "plain24", _stages([(3, _m(4)), (12, _m(8)), (9, _m(16))], pools_after=(6, 12, 18))
    ),
    "plain24lite": BackboneSpec(
        "plain24lite", _stages([(3, _m(2)), (12, _m(4)), (9, _m(8))], pools_after=(6, 12, 18))
    ),
}


def backbone_spec(name_or_spec) -> BackboneSpec:
    """A BackboneSpec from a name in BACKBONES (case-insensitive) or a spec itself."""
    if isinstance(name_or_spec, BackboneSpec):
        return name_or_spec
    key = str(name_or_spec).lower()
    if key not in BACKBONES:
        raise ValueError(f"backbone: unknown {name_or_spec!r}; choose one of {sorted(BACKBONES)}")
    return BACKBONES[key]


class Backbone(nn.Module):
    """An SSConvNet built from a spec. ``level_capacities[s]`` is the row capacity after the
    pool of stage s (None = the input capacity, which cannot overflow).

    Call ``(st, train)`` with a (stacked) SparseTensor; returns the list of feature levels.
    """

    spec: BackboneSpec
    _: dataclasses.KW_ONLY
    level_capacities: Sequence[int] | None = None
    pair_capacity: Sequence[int | None] | None = None
    dropout: float = 0.015
    dropout_per: str = "site"
    parity: bool = False
    dataflow: str = DEFAULT_DATAFLOW
    momentum: float = 0.99

    @nn.compact
    def __call__(self, st: SparseTensor, train: bool = True) -> list[SparseTensor]:
        return SSConvNet(self.spec.stage_irreps(), dropout=self.dropout,
                         dropout_per=self.dropout_per, parity=self.parity,
                         pool_last=self.spec.pool_last, level_capacities=self.level_capacities,
                         pair_capacity=self.pair_capacity, dataflow=self.dataflow,
                         momentum=self.momentum, residual=self.spec.residual, name="net")(st, train=train)
