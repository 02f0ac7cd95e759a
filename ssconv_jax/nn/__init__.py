"""Flax (linen) modules: thin parameter holders over the pure functions of ssconv_jax."""

from ssconv_jax.nn.block import SSConvBlock
from ssconv_jax.nn.conv import SSConv, kernel_of
from ssconv_jax.nn.dropout import FieldDropout
from ssconv_jax.nn.net import SSConvNet
from ssconv_jax.nn.norm import SteerableBatchNorm
from ssconv_jax.nn.pool import AvgPool
from ssconv_jax.nn.steering import FeatureSteering, steer

__all__ = [
    "AvgPool",
    "FeatureSteering",
    "FieldDropout",
    "SSConv",
    "SSConvBlock",
    "SSConvNet",
    "SteerableBatchNorm",
    "kernel_of",
    "steer",
]
