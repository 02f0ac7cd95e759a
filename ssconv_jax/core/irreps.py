"""Small helpers for feature types."""

from __future__ import annotations

from typing import Sequence

import e3nn_jax as e3nn

__all__ = ["steerable_irreps"]


def steerable_irreps(muls: Sequence[int]) -> e3nn.Irreps:
    """Irreps with multiplicity muls[l] for l = 0, 1, ... and natural parity (-1)^l.

    >>> steerable_irreps((4, 4, 4, 4))
    4x0e+4x1o+4x2e+4x3o
    """
    muls = tuple(int(m) for m in muls)
    if not muls or min(muls) < 0:
        raise ValueError(f"muls must be non-negative multiplicities per l, got {muls}")
    return e3nn.Irreps([(m, (l, (-1) ** l)) for l, m in enumerate(muls) if m > 0])
