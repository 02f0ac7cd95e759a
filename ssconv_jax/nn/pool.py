"""AvgPool: a parameter-free module over ``ssconv_jax.core.pool.avg_pool``."""

from __future__ import annotations

import flax.linen as nn

from ssconv_jax.core.pool import avg_pool
from ssconv_jax.core.rulebook import Rulebook
from ssconv_jax.core.sparse import SparseTensor


class AvgPool(nn.Module):
    """Average pooling (default 2^3 window, stride 2, dense-equivalent division)."""

    window: int = 2
    stride: int = 2
    out_capacity: int | None = None
    divide: str = "window"

    def __call__(self, st: SparseTensor, rulebook: Rulebook | None = None) -> SparseTensor:
        return avg_pool(st, self.window, self.stride, rulebook=rulebook,
                        out_capacity=self.out_capacity, divide=self.divide)
