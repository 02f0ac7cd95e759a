"""Training losses of the pose networks (pure jnp, batched)."""

from __future__ import annotations

import jax.numpy as jnp

from ssconv_jax.core.reductions import masked_mean
from ssconv_jax.metrics.pose import add_or_adds_jnp

__all__ = ["point_matching_loss"]


def point_matching_loss(R, t, R_gt, t_gt, model_points, symmetric, valid=None, diameter=None):
    """ADD (or ADD-S where ``symmetric``) point-matching loss, metres (paper Sec. 4.1).

    R, R_gt (B, 3, 3); t, t_gt (B, 3); model_points (B, M, 3) metres; symmetric (B,) bool;
    valid (B,) bool (padding rows of a batch are left out). With ``diameter`` (B,) each
    sample's error is divided by its object's diameter (objects weigh equally).
    Returns (loss (), per-sample errors (B,) in metres, not divided by ``diameter``).
    """
    err = add_or_adds_jnp(R, t, R_gt, t_gt, model_points, symmetric)
    valid = jnp.ones(err.shape, bool) if valid is None else valid
    e = err if diameter is None else err / diameter
    return masked_mean(e, valid), err
