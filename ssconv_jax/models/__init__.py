"""Pose networks: backbones (Plain12, Plain24, Plain24Lite), per-point heads, InstancePoseNet,
CategoryPoseNet (pose + size + NOCS) and the one-stage tracking config."""

from ssconv_jax.models.backbones import BACKBONES, Backbone, BackboneSpec, backbone_spec
from ssconv_jax.models.category import (
    NOCS_CLASS_IDS,
    CategoryPoseConfig,
    CategoryPoseNet,
    TrackingPoseConfig,
    tracking_config,
)
from ssconv_jax.models.heads import HEADS, EquivariantPoseHead, MLPPoseHead, pose_from_votes
from ssconv_jax.models.instance import InstancePoseConfig, InstancePoseNet

__all__ = ["BACKBONES", "Backbone", "BackboneSpec", "CategoryPoseConfig", "CategoryPoseNet",
           "EquivariantPoseHead", "HEADS", "InstancePoseConfig", "InstancePoseNet", "MLPPoseHead",
           "NOCS_CLASS_IDS", "TrackingPoseConfig", "backbone_spec", "pose_from_votes",
           "tracking_config"]
