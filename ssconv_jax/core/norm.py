"""Equivariant batch statistics over active sites (paper Sec. 3.3), as pure functions.

Scalars (l = 0) are centred and divided by sqrt(Var + eps). An l > 0 field f is divided by
sqrt(E ||f||^2 / (2l + 1) + eps) ("component" normalisation: a normalised field has unit mean
square per component, like the scalars). Means run over the active rows of every sample in the
batch; padding rows never enter the statistics and come out as zeros.
"""

from __future__ import annotations

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp

__all__ = ["field_statistics", "normalize_fields"]


def _fields(features, irreps):
    """Yield (l, start, mul, dim) per irreps entry."""
    start = 0
    for mul, ir in irreps:
        yield ir.l, start, mul, ir.dim
        start += mul * ir.dim


def field_statistics(features, mask, irreps: e3nn.Irreps):
    """Batch statistics over active rows.

    features (..., N, C), mask (..., N). Returns (mean (n_scalars,), msq (n_fields,)): the mean
    of each scalar channel, and per field the variance (scalars) or E||f||^2 / (2l + 1) (l > 0).
    """
    w = mask.astype(features.dtype)[..., None]
    count = jnp.maximum(jnp.sum(w), 1.0)
    means, msqs = [], []
    for l, start, mul, dim in _fields(features, irreps):
        x = features[..., start: start + mul * dim]
        x = x.reshape(x.shape[:-1] + (mul, dim))
        if l == 0:
            mu = jnp.sum(x[..., 0] * w, axis=tuple(range(x.ndim - 2))) / count
            var = jnp.sum(((x[..., 0] - mu) ** 2) * w, axis=tuple(range(x.ndim - 2))) / count
            means.append(mu)
            msqs.append(var)
        else:
            sq = jnp.sum(x**2, axis=-1) / dim  # (..., N, mul)
            msqs.append(jnp.sum(sq * w, axis=tuple(range(sq.ndim - 1))) / count)
    zero = jnp.zeros((0,), features.dtype)
    mean = jnp.concatenate(means) if means else zero
    return mean, jnp.concatenate(msqs) if msqs else zero


def normalize_fields(features, mask, irreps: e3nn.Irreps, mean, msq, scale=None, bias=None,
                     eps: float = 1e-5):
    """Normalise with given statistics; optional per-field ``scale`` and per-scalar ``bias``."""
    pieces, si, fi = [], 0, 0
    for l, start, mul, dim in _fields(features, irreps):
        x = features[..., start: start + mul * dim].reshape(features.shape[:-1] + (mul, dim))
        inv = jax.lax.rsqrt(msq[fi: fi + mul] + eps)
        if scale is not None:
            inv = inv * scale[fi: fi + mul]
        if l == 0:
            x = (x - mean[si: si + mul, None]) * inv[:, None]
            if bias is not None:
                x = x + bias[si: si + mul, None]
            si += mul
        else:
            x = x * inv[:, None]
        fi += mul
        pieces.append(x.reshape(features.shape[:-1] + (mul * dim,)))
    out = jnp.concatenate(pieces, axis=-1) if pieces else features
    return jnp.where(mask[..., None], out, 0)
