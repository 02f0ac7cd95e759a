"""Networks: SSConvNet, backbones (Plain12, Plain24, Plain24Lite, any spec), the comparison
baselines (models/baselines.py), the shared point encoder (voxelise -> backbone ->
Tensor-to-Point), Feature-Steering, per-point vote heads, and the pose networks with their
composed configs: InstancePoseNet, CategoryPoseNet (pose + size + NOCS) and the one-stage
tracking config."""

from ssconv_jax.models.backbones import BACKBONES, Backbone, BackboneSpec, backbone_spec
from ssconv_jax.models.baselines import VARIANTS, make_backbone
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.models.configs import (
    CategoryPoseConfig,
    EncoderConfig,
    HeadConfig,
    InstancePoseConfig,
    SteeringConfig,
    tracking_config,
)
from ssconv_jax.models.encoder import EncodedCloud, PointEncoder, centroid
from ssconv_jax.models.heads import HEADS, EquivariantPoseHead, MLPPoseHead, pose_from_votes
from ssconv_jax.models.instance import InstancePoseNet
from ssconv_jax.models.ssconv_net import SSConvNet
from ssconv_jax.models.steering import FeatureSteering, steer, steering_of

__all__ = ["BACKBONES", "Backbone", "BackboneSpec", "CategoryPoseConfig", "CategoryPoseNet",
           "EncodedCloud", "EncoderConfig", "EquivariantPoseHead", "FeatureSteering", "HEADS",
           "HeadConfig", "InstancePoseConfig", "InstancePoseNet", "MLPPoseHead", "PointEncoder",
           "SSConvNet", "SteeringConfig", "VARIANTS", "backbone_spec", "centroid", "make_backbone",
           "pose_from_votes", "steer", "steering_of", "tracking_config"]
