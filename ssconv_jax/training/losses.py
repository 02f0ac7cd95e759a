"""Training losses of the pose networks (pure jnp, batched)."""

from __future__ import annotations

import jax.numpy as jnp

from ssconv_jax.metrics.pose import add_or_adds_jnp

__all__ = ["masked_mean", "point_matching_loss"]


def masked_mean(x, valid):
    """Mean of x (B,) over the rows where valid (B,) is True (0 if none)."""
    w = valid.astype(x.dtype)
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def point_matching_loss(R, t, R_gt, t_gt, model_points, symmetric, valid=None, diameter=None):
    """ADD (or ADD-S where ``symmetric``) point-matching loss, metres (paper Sec. 4.1).

    R, R_gt (B, 3, 3); t, t_gt (B, 3); model_points (B, M, 3) metres; symmetric (B,) bool;
    valid (B,) bool (padding rows of a batch are left out). With ``diameter`` (B,) each
    sample's error is divided by its object's diameter (objects weigh equally).
    Returns (loss (), per-sample errors (B,)).
    """
    err = add_or_adds_jnp(R, t, R_gt, t_gt, model_points, symmetric)
    valid = jnp.ones(err.shape, bool) if valid is None else valid
    e = err if diameter is None else err / diameter
    return masked_mean(e, valid), err
