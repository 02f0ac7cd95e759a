"""Metrics: instance-level ADD(-S), BOP CSV and the evaluation loop of any pose predictor
(:mod:`~ssconv_jax.metrics.pose`, :mod:`~ssconv_jax.metrics.instance_eval`); category level,
NOCS protocol: 3D IoU exact and legacy (:mod:`~ssconv_jax.metrics.iou3d`), matching, AP and mAP
(:mod:`~ssconv_jax.metrics.nocs_map`); tracking, 6-PACK protocol
(:mod:`~ssconv_jax.metrics.tracking`). Pure numpy, except the ``*_jnp`` loss versions."""

from ssconv_jax.metrics.instance_eval import EvalResult, evaluate_predictor
from ssconv_jax.metrics.iou3d import class_iou, iou_3d, iou_3d_aabb, iou_3d_nocs_legacy
from ssconv_jax.metrics.nocs_map import NocsEval, compute_ap, evaluate_nocs, match_by_score, pose_errors
from ssconv_jax.metrics.pose import (
    add_error,
    add_or_adds,
    adds_error,
    per_object_accuracy,
    read_bop_csv,
    rotation_error_deg,
    translation_error,
    write_bop_csv,
)
from ssconv_jax.metrics.tracking import TrackingEval, tracking_metrics

__all__ = ["EvalResult", "NocsEval", "TrackingEval", "add_error", "add_or_adds", "adds_error",
           "class_iou", "compute_ap", "evaluate_nocs", "evaluate_predictor", "iou_3d", "iou_3d_aabb",
           "iou_3d_nocs_legacy", "match_by_score", "per_object_accuracy", "pose_errors",
           "read_bop_csv", "rotation_error_deg", "tracking_metrics", "translation_error",
           "write_bop_csv"]
