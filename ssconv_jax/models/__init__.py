"""Pose networks: backbones (Plain12, Plain24, Plain24Lite), per-point heads, InstancePoseNet."""

from ssconv_jax.models.backbones import BACKBONES, Backbone, BackboneSpec, backbone_spec
from ssconv_jax.models.heads import HEADS, EquivariantPoseHead, MLPPoseHead, pose_from_votes
from ssconv_jax.models.instance import InstancePoseConfig, InstancePoseNet

__all__ = ["BACKBONES", "Backbone", "BackboneSpec", "EquivariantPoseHead", "HEADS",
           "InstancePoseConfig", "InstancePoseNet", "MLPPoseHead", "backbone_spec",
           "pose_from_votes"]
