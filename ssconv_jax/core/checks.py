"""Argument checks and the overflow error shared by every module.

Flags computed inside ``jit`` cannot raise; they are returned as arrays and raised here as soon
as their values are concrete (eager calls), or by an explicit ``.check()`` outside ``jit``.
"""

from __future__ import annotations

import e3nn_jax as e3nn
import jax
import numpy as np


class CapacityOverflowError(RuntimeError):
    """An op needed more rows (sites or pairs) than its static capacity allows."""


def as_irreps(irreps, name: str = "irreps") -> e3nn.Irreps:
    """Irreps from a string / Irreps / list, with an error that names the argument."""
    if isinstance(irreps, e3nn.Irreps):
        return irreps
    try:
        return e3nn.Irreps(irreps)
    except Exception as err:  # e3nn raises ValueError / TypeError / AssertionError
        raise ValueError(f"{name}: cannot parse {irreps!r} as e3nn Irreps ({err})") from None


def check_capacity(capacity) -> int:
    """``capacity`` as an int: a row capacity must be a positive (static) int, numpy ints
    included; ValueError naming it otherwise."""
    if not isinstance(capacity, (int, np.integer)) or isinstance(capacity, bool) or capacity < 1:
        raise ValueError(f"capacity: must be a positive int (static), got {capacity!r}")
    return int(capacity)


def concrete_value(x):
    """numpy value of ``x`` if it is concrete, else None (inside jit / vmap tracing)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def raise_if_overflow(flag, what: str, force: bool = False) -> None:
    """Raise CapacityOverflowError if ``flag`` (any element) is concretely True."""
    value = concrete_value(flag)
    if value is None:
        if force:
            raise RuntimeError(f"{what}: call .check() outside jit (the flag is traced)")
        return
    if np.any(value):
        n = int(np.sum(value))
        raise CapacityOverflowError(
            f"{what}: capacity overflow in {n} sample(s); sites or pairs would be dropped. "
            "Increase the capacity argument."
        )
