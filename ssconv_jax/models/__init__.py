"""Networks: SSConvNet, backbones (Plain12, Plain24, Plain24Lite), Feature-Steering, the
comparison baselines, per-point heads, InstancePoseNet,
CategoryPoseNet (pose + size + NOCS) and the one-stage tracking config."""

from ssconv_jax.models.backbones import BACKBONES, Backbone, BackboneSpec, backbone_spec
from ssconv_jax.models.category import (
    CategoryPoseConfig,
    CategoryPoseNet,
    TrackingPoseConfig,
    tracking_config,
)
from ssconv_jax.models.heads import HEADS, EquivariantPoseHead, MLPPoseHead, pose_from_votes
from ssconv_jax.models.instance import InstancePoseConfig, InstancePoseNet
from ssconv_jax.models.ssconv_net import SSConvNet
from ssconv_jax.models.steering import FeatureSteering, steer

__all__ = ["BACKBONES", "Backbone", "BackboneSpec", "CategoryPoseConfig", "CategoryPoseNet",
           "EquivariantPoseHead", "FeatureSteering", "HEADS", "InstancePoseConfig", "InstancePoseNet", "MLPPoseHead",
           "SSConvNet", "TrackingPoseConfig", "backbone_spec", "pose_from_votes",
           "steer", "tracking_config"]
