"""Category-level tracking metrics (6-PACK protocol) over tracked NOCS objects.

Per frame the 3D IoU (:func:`~ssconv_jax.metrics.iou3d.class_iou`, symmetric classes included)
and the pose errors (:func:`~ssconv_jax.metrics.nocs_map.pose_errors`, degrees and centimetres)
of the tracked sRT; per class the frames of all its sequences pooled, then the mean over classes.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ssconv_jax.common.jsonio import dumps, jsonable, write_json
from ssconv_jax.data.readers.nocs import NOCS_CLASSES
from ssconv_jax.metrics.iou3d import IOU_METHODS, class_iou
from ssconv_jax.metrics.nocs_map import class_mean, pose_errors

__all__ = ["TRACKING_KEYS", "TrackingEval", "sequence_errors", "tracking_metrics"]

TRACKING_KEYS = ("5deg5cm", "IoU25", "r_err", "t_err")


@dataclass
class TrackingEval:
    """Tracking metrics per class (frames of all its sequences pooled) and their mean over
    classes. Each entry: {"5deg5cm": % of frames with r_err <= 5 deg and t_err <= 5 cm,
    "IoU25": % of frames with IoU > 0.25, "r_err": mean deg and "t_err": mean cm over frames
    with IoU > 0.25 (NaN if none), "n_frames", "n_sequences"}. ``per_frame``: per sequence the
    arrays iou, r_err, t_err (F,)."""

    per_class: dict
    mean: dict
    per_frame: list = field(repr=False)
    iou_method: str = "exact"

    def table(self) -> str:
        lines = ["| class | sequences | frames | 5deg5cm (%) | IoU25 (%) | r_err (deg) | t_err (cm) |",
                 "|---|---:|---:|---:|---:|---:|---:|"]

        def fmt(v):
            return "-" if not np.isfinite(v) else f"{v:.1f}"

        for name, v in self.per_class.items():
            lines.append(f"| {name} | {v['n_sequences']} | {v['n_frames']} | "
                         + " | ".join(fmt(v[k]) for k in TRACKING_KEYS) + " |")
        m = self.mean
        lines.append(f"| **mean** | {m['n_sequences']} | {m['n_frames']} | "
                     + " | ".join(f"**{fmt(m[k])}**" for k in TRACKING_KEYS) + " |")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """JSON-ready dict (:func:`~ssconv_jax.common.jsonio.jsonable`: NaN as None); per-frame
        arrays left out."""
        return jsonable({"iou_method": self.iou_method, "per_class": self.per_class,
                         "mean": self.mean})

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """JSON text of :meth:`to_dict` (NaN written as null); also written to ``path`` when
        given."""
        doc = self.to_dict()
        if path is not None:
            write_json(path, doc, indent=1)
        return dumps(doc, indent=1)


def sequence_errors(seq: Mapping, iou_method: str = "exact", index: int = 0) -> dict:
    """Per-frame iou, r_err (deg), t_err (cm) of one tracked sequence (see
    :func:`tracking_metrics` for the fields)."""
    for key in ("class_id", "pred_RTs", "pred_scales", "gt_RTs", "gt_scales"):
        if key not in seq:
            raise ValueError(f"sequences[{index}]: missing key {key!r}")
    cid = int(seq["class_id"])
    pred_RTs = np.asarray(seq["pred_RTs"], np.float64)
    gt_RTs = np.asarray(seq["gt_RTs"], np.float64)
    F = len(gt_RTs)
    pred_scales = np.broadcast_to(np.asarray(seq["pred_scales"], np.float64), (F, 3))
    gt_scales = np.broadcast_to(np.asarray(seq["gt_scales"], np.float64), (F, 3))
    hv = np.broadcast_to(np.asarray(seq.get("handle_visible", True), bool), (F,))
    if F == 0 or pred_RTs.shape != (F, 4, 4) or gt_RTs.shape != (F, 4, 4):
        raise ValueError(f"sequences[{index}]: pred_RTs {pred_RTs.shape} and gt_RTs "
                         f"{gt_RTs.shape} must both be (F, 4, 4) with F > 0")
    iou, r_err, t_err = np.zeros(F), np.zeros(F), np.zeros(F)
    for f in range(F):
        iou[f] = class_iou(gt_RTs[f], gt_scales[f], pred_RTs[f], pred_scales[f], cid,
                           bool(hv[f]), iou_method)
        r_err[f], t_err[f] = pose_errors(pred_RTs[f], gt_RTs[f], cid, bool(hv[f]))
    return {"class_id": cid, "iou": iou, "r_err": r_err, "t_err": t_err}


def _track_summary(iou, r_err, t_err, n_seq) -> dict:
    good = iou > 0.25
    return {"5deg5cm": 100.0 * float(np.mean((r_err <= 5.0) & (t_err <= 5.0))),
            "IoU25": 100.0 * float(np.mean(good)),
            "r_err": float(r_err[good].mean()) if good.any() else float("nan"),
            "t_err": float(t_err[good].mean()) if good.any() else float("nan"),
            "n_frames": int(len(iou)), "n_sequences": int(n_seq)}


def tracking_metrics(sequences: Sequence[Mapping], iou_method: str = "exact",
                     class_names: Sequence[str] = NOCS_CLASSES) -> TrackingEval:
    """6-PACK tracking metrics.

    Args:
        sequences: per tracked object a dict: class_id (int), pred_RTs (F, 4, 4),
            pred_scales (F, 3) or (3,), gt_RTs (F, 4, 4), gt_scales (F, 3) or (3,),
            handle_visible (F,) or a bool (optional, default True). Every frame given is scored
            (drop the initialisation frame yourself if it should not count).
        iou_method: see :func:`~ssconv_jax.metrics.iou3d.class_iou`.

    Returns: :class:`TrackingEval`: per class the frames of its sequences pooled, then the
    unweighted mean over classes (the mean of r_err / t_err over classes where they exist).
    """
    if iou_method not in IOU_METHODS:
        raise ValueError(f"iou_method: expected one of {IOU_METHODS}, got {iou_method!r}")
    if not sequences:
        raise ValueError("sequences: empty")
    per_frame = [sequence_errors(s, iou_method, k) for k, s in enumerate(sequences)]
    per_class = {}
    for cid in sorted({e["class_id"] for e in per_frame}):
        es = [e for e in per_frame if e["class_id"] == cid]
        name = class_names[cid] if 0 <= cid < len(class_names) else str(cid)
        per_class[name] = _track_summary(*(np.concatenate([e[k] for e in es])
                                           for k in ("iou", "r_err", "t_err")), len(es))
    mean = {k: class_mean([v[k] for v in per_class.values()]) for k in TRACKING_KEYS}
    mean["n_frames"] = int(sum(v["n_frames"] for v in per_class.values()))
    mean["n_sequences"] = len(per_frame)
    return TrackingEval(per_class=per_class, mean=mean, per_frame=per_frame, iou_method=iou_method)
