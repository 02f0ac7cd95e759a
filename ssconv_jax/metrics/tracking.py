"""Category-level tracking metrics over tracked NOCS objects, under two protocols.

``protocol="exact"`` (ours, the default): per frame the 3D IoU
(:func:`~ssconv_jax.metrics.iou3d.class_iou`, symmetric classes included, the predicted box size
scored) and the pose errors (:func:`~ssconv_jax.metrics.nocs_map.pose_errors`, degrees and
centimetres) of the tracked sRT; thresholds inclusive (``<=``); the initialisation frame is not
scored; per class the frames of all its sequences pooled, then the mean over classes.

``protocol="6pack"``: the rules of 6-PACK's ``benchmark.py`` (``j96w/6-PACK``), so that a table
is comparable with 6-PACK's and with the published tracking numbers. Each rule and the function
of ``benchmark.py`` it follows (re-implemented, not copied):

1. IoU: the legacy NOCS "3D IoU" with its axis bug (``compute_3d_iou_new`` bounds each corner
   over its coordinates, ``amax(..., axis=0)`` of a (3, 8) array), i.e.
   :func:`~ssconv_jax.metrics.iou3d.iou_3d_nocs_legacy`, corners in the NOCS order of
   :func:`~ssconv_jax.metrics.iou3d.box_corners` (benchmark.py takes them from the model's
   ``scales/<model>.txt``, whose order we cannot see).
2. Box size: ``main`` passes the one ground-truth model box (``bbox``) as the box of *both*
   poses; the predicted size is never scored. Here: both boxes are ``gt_scales``, and the
   predicted pose's scale factor is replaced by the ground truth's (6-PACK's tracker outputs a
   rigid pose, so both boxes have the ground truth's metric size).
3. Symmetry: ``main`` calls ``compute_3d_iou_new`` and ``compute_RT_degree_cm_symmetry`` with
   ``handle_visibility = 1``: bottle, bowl and can are symmetric (IoU maximised over 20 rotations
   of the ground truth about y; rotation error between the y axes), the mug **never** is,
   whatever ``handle_visible`` says.
4. Rotation error (``compute_RT_degree_cm_symmetry``): the 3x3 divided by the cube root of its
   determinant, ``arccos`` of the trace formula (or of the y-axis cosine) **without clipping**,
   so a value rounded above 1 gives NaN; a pose whose last row is not (0, 0, 0, 1) gets the
   failure value 10000 (deg and mm).
5. Translation error: in millimetres (``main`` scales the ground truth by 1000), reported in cm
   (``main`` prints ``trans_err / 10``).
6. Thresholds (``main``): 5deg5cm counts ``r_err < 5 and t_mm < 50`` (strict; a NaN angle
   fails); IoU25 counts ``IoU > 0.25``; both over **every** scored frame (``cls_num``).
7. Means (``main``): r_err over frames with ``IoU > 0.25 and r_err < 360`` (NaN and the failure
   value left out), t_err over frames with ``IoU > 0.25``; NaN if none (``np.mean`` of nothing).
8. First frame (``eval.py`` writes a pose file for the initialisation frame, ``benchmark.py``
   scores every frame of the object's ``list.txt``): the initial estimate (ground truth plus
   noise) is scored as frame 0 of its sequence, when the sequence carries it (key ``init``).
9. Per class the frames of all its videos pooled (``cls_num``, ``cls_in_5_5``, ...); the mean
   over classes is a plain mean (``main`` sums each class's value / 6), so a class whose r_err
   is NaN makes the mean NaN. ``main`` always averages the 6 NOCS classes; here the classes
   scored.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ssconv_jax.common.jsonio import dumps, jsonable, write_json
from ssconv_jax.data.readers.nocs import NOCS_CLASSES, is_nocs_symmetric
from ssconv_jax.metrics.iou3d import IOU_METHODS, class_iou
from ssconv_jax.metrics.nocs_map import class_mean, pose_errors

__all__ = ["PROTOCOLS", "TRACKING_KEYS", "TrackingEval", "protocols_table", "sequence_errors",
           "sixpack_frame_errors", "tracking_metrics"]

TRACKING_KEYS = ("5deg5cm", "IoU25", "r_err", "t_err")
#: "exact": ours; "6pack": 6-PACK's benchmark.py (see the module docstring)
PROTOCOLS = ("exact", "6pack")
#: benchmark.py's value for a pose it cannot score (degrees and millimetres)
SIXPACK_FAIL = 10000.0


def _fmt(v) -> str:
    return "-" if not np.isfinite(v) else f"{v:.1f}"


@dataclass
class TrackingEval:
    """Tracking metrics per class (frames of all its sequences pooled) and their mean over
    classes. Each entry: {"5deg5cm": % of frames within 5 deg and 5 cm, "IoU25": % of frames
    with IoU > 0.25, "r_err": mean deg and "t_err": mean cm over frames with IoU > 0.25 (NaN if
    none), "n_frames", "n_sequences"}; thresholds and means as the ``protocol`` says (module
    docstring). ``per_frame``: per sequence the arrays iou, r_err, t_err (F,)."""

    per_class: dict
    mean: dict
    per_frame: list = field(repr=False)
    iou_method: str = "exact"
    protocol: str = "exact"

    def table(self) -> str:
        lines = ["| class | sequences | frames | 5deg5cm (%) | IoU25 (%) | r_err (deg) | t_err (cm) |",
                 "|---|---:|---:|---:|---:|---:|---:|"]
        for name, v in self.per_class.items():
            lines.append(f"| {name} | {v['n_sequences']} | {v['n_frames']} | "
                         + " | ".join(_fmt(v[k]) for k in TRACKING_KEYS) + " |")
        m = self.mean
        lines.append(f"| **mean** | {m['n_sequences']} | {m['n_frames']} | "
                     + " | ".join(f"**{_fmt(m[k])}**" for k in TRACKING_KEYS) + " |")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """JSON-ready dict (:func:`~ssconv_jax.common.jsonio.jsonable`: NaN as None); per-frame
        arrays left out."""
        return jsonable({"protocol": self.protocol, "iou_method": self.iou_method,
                         "per_class": self.per_class, "mean": self.mean})

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """JSON text of :meth:`to_dict` (NaN written as null); also written to ``path`` when
        given."""
        doc = self.to_dict()
        if path is not None:
            write_json(path, doc, indent=1)
        return dumps(doc, indent=1)


def protocols_table(evals: Mapping[str, TrackingEval]) -> str:
    """One markdown table of several evaluations of the same tracks side by side: per class
    and metric one column per protocol (``evals``: protocol name -> TrackingEval, in column
    order). The frame count is the first evaluation's (6pack also scores the first frames)."""
    names = list(evals)
    first = evals[names[0]]
    head = " | ".join(f"{k} {p}" for k in TRACKING_KEYS for p in names)
    lines = [f"| class | sequences | frames | {head} |",
             "|---|---:|---:|" + "---:|" * (len(TRACKING_KEYS) * len(names))]
    rows = [(name, {p: evals[p].per_class.get(name) for p in names}) for name in first.per_class]
    rows.append(("**mean**", {p: evals[p].mean for p in names}))
    for name, by in rows:
        ref = by[names[0]]
        cells = [_fmt(by[p][k]) if by[p] is not None else "-" for k in TRACKING_KEYS for p in names]
        lines.append(f"| {name} | {ref['n_sequences']} | {ref['n_frames']} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- per frame
def sixpack_frame_errors(pred_RT, gt_RT, gt_scales, class_id: int) -> tuple[float, float, float]:
    """(iou, r_err deg, t_err mm) of one frame by 6-PACK's benchmark.py rules 1-5 (module
    docstring). pred_RT, gt_RT: (4, 4) sRTs in metres; gt_scales: (3,) the box of both poses.
    r_err is NaN where benchmark.py's unclipped ``arccos`` is."""
    pred = np.asarray(pred_RT, np.float64)
    gt = np.asarray(gt_RT, np.float64)
    bottom = np.array([0.0, 0.0, 0.0, 1.0])
    if not (np.array_equal(pred[3], gt[3]) and np.array_equal(pred[3], bottom)):
        r_err = t_mm = SIXPACK_FAIL  # compute_RT_degree_cm_symmetry's failure value
    else:
        R1 = pred[:3, :3] / np.cbrt(np.linalg.det(pred[:3, :3]))
        R2 = gt[:3, :3] / np.cbrt(np.linalg.det(gt[:3, :3]))
        with np.errstate(invalid="ignore"):  # NaN on purpose: the benchmark does not clip
            if is_nocs_symmetric(class_id, True):  # handle_visibility = 1: never the mug
                y1, y2 = R1[:, 1], R2[:, 1]
                cos = y1 @ y2 / (np.linalg.norm(y1) * np.linalg.norm(y2))
            else:
                cos = (np.trace(R1 @ R2.T) - 1.0) / 2.0
            r_err = float(np.degrees(np.arccos(cos)))
        # benchmark.py compares poses in millimetres (the ground truth scaled by 1000)
        t_mm = float(np.linalg.norm(1000.0 * pred[:3, 3] - 1000.0 * gt[:3, 3]))
    # the predicted pose keeps its rotation and translation but gets the ground truth's size
    s_gt = np.cbrt(np.linalg.det(gt[:3, :3]))
    s_pred = np.cbrt(np.linalg.det(pred[:3, :3]))
    boxed = pred.copy()
    boxed[:3, :3] = pred[:3, :3] * (s_gt / s_pred)
    iou = class_iou(gt, gt_scales, boxed, gt_scales, class_id, True, "legacy")
    return float(iou), r_err, t_mm


def _check_sequence(seq: Mapping, index: int):
    for key in ("class_id", "pred_RTs", "pred_scales", "gt_RTs", "gt_scales"):
        if key not in seq:
            raise ValueError(f"sequences[{index}]: missing key {key!r}")
    pred_RTs = np.asarray(seq["pred_RTs"], np.float64)
    gt_RTs = np.asarray(seq["gt_RTs"], np.float64)
    F = len(gt_RTs)
    if F == 0 or pred_RTs.shape != (F, 4, 4) or gt_RTs.shape != (F, 4, 4):
        raise ValueError(f"sequences[{index}]: pred_RTs {pred_RTs.shape} and gt_RTs "
                         f"{gt_RTs.shape} must both be (F, 4, 4) with F > 0")
    return int(seq["class_id"]), pred_RTs, gt_RTs, F


def sequence_errors(seq: Mapping, iou_method: str = "exact", index: int = 0,
                    protocol: str = "exact") -> dict:
    """Per-frame iou, r_err (deg), t_err (cm) of one tracked sequence (see
    :func:`tracking_metrics` for the fields). "6pack": the ``init`` frame first, when given."""
    cid, pred_RTs, gt_RTs, F = _check_sequence(seq, index)
    pred_scales = np.broadcast_to(np.asarray(seq["pred_scales"], np.float64), (F, 3))
    gt_scales = np.broadcast_to(np.asarray(seq["gt_scales"], np.float64), (F, 3))
    if protocol == "6pack":
        frames = list(zip(pred_RTs, gt_RTs, gt_scales, strict=True))
        if seq.get("init") is not None:  # eval.py writes, and benchmark.py scores, frame 0
            init = seq["init"]
            frames.insert(0, (init["pred_RT"], init["gt_RT"], init["gt_scales"]))
        errs = np.array([sixpack_frame_errors(p, g, s, cid) for p, g, s in frames])
        return {"class_id": cid, "iou": errs[:, 0], "r_err": errs[:, 1],
                "t_err": errs[:, 2] / 10.0}
    hv = np.broadcast_to(np.asarray(seq.get("handle_visible", True), bool), (F,))
    iou, r_err, t_err = np.zeros(F), np.zeros(F), np.zeros(F)
    for f in range(F):
        iou[f] = class_iou(gt_RTs[f], gt_scales[f], pred_RTs[f], pred_scales[f], cid,
                           bool(hv[f]), iou_method)
        r_err[f], t_err[f] = pose_errors(pred_RTs[f], gt_RTs[f], cid, bool(hv[f]))
    return {"class_id": cid, "iou": iou, "r_err": r_err, "t_err": t_err}


# ----------------------------------------------------------------------------- summaries
def _track_summary(iou, r_err, t_err, n_seq) -> dict:
    good = iou > 0.25
    return {"5deg5cm": 100.0 * float(np.mean((r_err <= 5.0) & (t_err <= 5.0))),
            "IoU25": 100.0 * float(np.mean(good)),
            "r_err": float(r_err[good].mean()) if good.any() else float("nan"),
            "t_err": float(t_err[good].mean()) if good.any() else float("nan"),
            "n_frames": int(len(iou)), "n_sequences": int(n_seq)}


def _sixpack_summary(iou, r_err, t_err, n_seq) -> dict:
    """benchmark.py's per-class values (rules 6, 7). t_err in cm; the 5 cm test is done on
    the millimetres (``t_mm < 50``) as benchmark.py does."""
    good = iou > 0.25
    with np.errstate(invalid="ignore"):  # NaN angles compare False: they fail, as there
        hit = (r_err < 5.0) & (t_err * 10.0 < 50.0)
        rot_ok = good & (r_err < 360.0)
    return {"5deg5cm": 100.0 * float(np.mean(hit)), "IoU25": 100.0 * float(np.mean(good)),
            "r_err": float(r_err[rot_ok].mean()) if rot_ok.any() else float("nan"),
            "t_err": float(t_err[good].mean()) if good.any() else float("nan"),
            "n_frames": int(len(iou)), "n_sequences": int(n_seq)}


def tracking_metrics(sequences: Sequence[Mapping], iou_method: str | None = None,
                     class_names: Sequence[str] = NOCS_CLASSES,
                     protocol: str = "exact") -> TrackingEval:
    """Tracking metrics of tracked sequences under ``protocol`` (module docstring).

    Args:
        sequences: per tracked object a dict: class_id (int), pred_RTs (F, 4, 4),
            pred_scales (F, 3) or (3,), gt_RTs (F, 4, 4), gt_scales (F, 3) or (3,),
            handle_visible (F,) or a bool (optional, default True; "6pack" ignores it), init
            (optional: the initialisation frame, {"pred_RT": (4, 4) initial estimate, "gt_RT":
            (4, 4), "gt_scales": (3,)}; scored by "6pack" only). The F frames are the tracked
            ones (after the initialisation frame).
        iou_method: "exact" protocol: see :func:`~ssconv_jax.metrics.iou3d.class_iou` (default
            "exact"); "6pack": "legacy" only (its default).
        protocol: "exact" (ours) or "6pack" (benchmark.py's rules).

    Returns: :class:`TrackingEval`: per class the frames of its sequences pooled, then the
    mean over classes ("exact": unweighted over the classes where a value exists; "6pack": a
    plain mean, NaN if any class's is).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {PROTOCOLS}, got {protocol!r}")
    if protocol == "6pack":
        if iou_method not in (None, "legacy"):
            raise ValueError(f"iou_method: the 6pack protocol uses the legacy IoU, got "
                             f"{iou_method!r}")
        iou_method = "legacy"
    iou_method = iou_method or "exact"
    if iou_method not in IOU_METHODS:
        raise ValueError(f"iou_method: expected one of {IOU_METHODS}, got {iou_method!r}")
    if not sequences:
        raise ValueError("sequences: empty")
    per_frame = [sequence_errors(s, iou_method, k, protocol) for k, s in enumerate(sequences)]
    summary = _sixpack_summary if protocol == "6pack" else _track_summary
    per_class = {}
    for cid in sorted({e["class_id"] for e in per_frame}):
        es = [e for e in per_frame if e["class_id"] == cid]
        name = class_names[cid] if 0 <= cid < len(class_names) else str(cid)
        per_class[name] = summary(*(np.concatenate([e[k] for e in es])
                                    for k in ("iou", "r_err", "t_err")), len(es))
    if protocol == "6pack":
        mean = {k: float(np.mean([v[k] for v in per_class.values()])) for k in TRACKING_KEYS}
    else:
        mean = {k: class_mean([v[k] for v in per_class.values()]) for k in TRACKING_KEYS}
    mean["n_frames"] = int(sum(v["n_frames"] for v in per_class.values()))
    mean["n_sequences"] = len(per_frame)
    return TrackingEval(per_class=per_class, mean=mean, per_frame=per_frame,
                        iou_method=iou_method, protocol=protocol)
