"""Masked reductions: the one home of "the mean over valid entries" (padding rows, invalid
points and padded batch rows are excluded everywhere by the same rule)."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["masked_mean"]


def masked_mean(x, valid, axis=None):
    """Mean of ``x`` over the entries where ``valid`` is True.

    Args:
      x: (..., ) values; ``valid`` broadcasts against its leading axes: with x (B, N, 3) and
        valid (B, N), each (b, n) row of 3 is weighted by valid[b, n].
      valid: bool (or 0/1) mask of x's leading dimensions.
      axis: axes of ``valid``'s dimensions to reduce (None: all of them). Trailing dimensions of
        ``x`` beyond ``valid.ndim`` are kept.

    Returns the masked mean; 0 where no entry is valid (never NaN). Masked-out entries are
    never read, so garbage there (NaN of a dropped point) reaches neither the value nor the
    gradient.
    """
    x = jnp.asarray(x)
    w = jnp.asarray(valid).astype(x.dtype)
    w = w.reshape(w.shape + (1,) * (x.ndim - w.ndim))
    axes = tuple(range(jnp.ndim(valid))) if axis is None else axis
    return jnp.sum(jnp.where(w > 0, x, 0) * w, axis=axes) / jnp.maximum(jnp.sum(w, axis=axes), 1.0)
