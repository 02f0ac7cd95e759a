"""Flax (linen) layers: thin parameter holders over the pure functions of :mod:`ssconv_jax.core`.

Networks built from them (SSConvNet, backbones, Feature-Steering, pose nets) are in
:mod:`ssconv_jax.models`.
"""

from ssconv_jax.nn.block import SSConvBlock
from ssconv_jax.nn.conv import SSConv, kernel_of
from ssconv_jax.nn.dropout import FieldDropout
from ssconv_jax.nn.norm import SteerableBatchNorm
from ssconv_jax.nn.pool import AvgPool

__all__ = ["AvgPool", "FieldDropout", "SSConv", "SSConvBlock", "SteerableBatchNorm", "kernel_of"]
