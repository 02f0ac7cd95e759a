"""SSConvBlock: SSConv (with gate scalars) -> SteerableBatchNorm -> Gate -> FieldDropout."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn

from ssconv_jax.core.basis import DEFAULT_SIGMA
from ssconv_jax.core.checks import as_irreps
from ssconv_jax.core.conv import DEFAULT_DATAFLOW
from ssconv_jax.core.gate import gate, gate_irreps
from ssconv_jax.core.rulebook import Rulebook
from ssconv_jax.core.sparse import SparseTensor
from ssconv_jax.nn.conv import SSConv
from ssconv_jax.nn.dropout import FieldDropout
from ssconv_jax.nn.norm import SteerableBatchNorm


class SSConvBlock(nn.Module):
    """One equivariant block. The conv emits ``gate_irreps(irreps_out)`` (an extra 0e gate per
    l > 0 field); after norm, the gate maps it to ``irreps_out``.

    Call ``block(st, rulebook=None, train=True)``; ``train`` selects batch statistics and
    dropout (needs the ``dropout`` rng when ``dropout > 0``).
    """

    irreps_out: object
    _: dataclasses.KW_ONLY
    kernel_size: int = 3
    mode: str = "submanifold"
    out_capacity: int | None = None
    dropout: float = 0.015
    dropout_per: str = "site"
    parity: bool = False
    band_limit: Sequence[int] | None = None
    sigma: float = DEFAULT_SIGMA
    momentum: float = 0.99
    dataflow: str = DEFAULT_DATAFLOW

    @nn.compact
    def __call__(self, st: SparseTensor, rulebook: Rulebook | None = None,
                 train: bool = True) -> SparseTensor:
        irreps_out = as_irreps(self.irreps_out, "irreps_out")
        x = SSConv(gate_irreps(irreps_out), kernel_size=self.kernel_size, mode=self.mode,
                   out_capacity=self.out_capacity, parity=self.parity, band_limit=self.band_limit,
                   sigma=self.sigma, dataflow=self.dataflow, name="conv")(st, rulebook)
        x = SteerableBatchNorm(momentum=self.momentum, name="norm")(x, use_running_average=not train)
        x = x.with_features(gate(x.features, irreps_out), irreps_out)
        if self.dropout > 0:
            x = FieldDropout(self.dropout, per=self.dropout_per, name="dropout")(x, deterministic=not train)
        return x
