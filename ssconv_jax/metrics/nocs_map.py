"""NOCS category-level evaluation: sRT pose errors, matching, VOC AP, mAP tables and plots.

Conventions (notes/DATASETS.md): poses are sRTs and boxes ``scales`` as in
:mod:`ssconv_jax.metrics.iou3d`; errors are in degrees and centimetres. Symmetric classes
(:func:`~ssconv_jax.data.readers.nocs.is_nocs_symmetric`): the IoU is maximised over rotations of
the ground truth about y (:func:`~ssconv_jax.metrics.iou3d.class_iou`) and the rotation error is
the angle between the y axes.

Matching (NOCS): per image and class, predictions in order of descending score (ties keep their
input order: a stable sort; the reference's ``argsort()[::-1]`` puts the *later* of tied
predictions first), each matched to the unmatched ground truth of highest IoU if that IoU is at
or above the threshold. AP: the predictions of all images pooled and sorted by score (stable:
image order, then input order), all-points VOC AP with the monotone precision envelope; mAP is
the mean over classes that have ground truth (a class without any is NaN and left out).
n-deg m-cm: scored only on the pairs matched at IoU 0.1 (see :func:`evaluate_nocs`); errors at or
below the thresholds pass.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ssconv_jax.common.jsonio import dumps, jsonable, write_json
from ssconv_jax.data.readers.nocs import NOCS_CLASSES, is_nocs_symmetric
from ssconv_jax.metrics.iou3d import IOU_METHODS, check_srt, class_iou
from ssconv_jax.metrics.pose import rotation_error_deg, translation_error

__all__ = ["CM_GRID", "DEG_GRID", "IOU_GRID", "IOU_KEYS", "NocsEval", "POSE_KEYS", "POSE_MATCH_IOU",
           "RESULT_KEYS", "class_mean", "compare_table", "compute_ap", "evaluate_nocs",
           "image_arrays", "match_by_score", "pose_errors", "rotation_of", "score_order"]

IOU_KEYS = {"IoU25": 0.25, "IoU50": 0.5, "IoU75": 0.75}
POSE_KEYS = {"5deg2cm": (5.0, 2.0), "5deg5cm": (5.0, 5.0), "10deg2cm": (10.0, 2.0),
             "10deg5cm": (10.0, 5.0)}
#: IoU at which predictions are paired with ground truth for the n-deg m-cm metrics
POSE_MATCH_IOU = 0.1
#: threshold grids of the curves (as in the NOCS figures)
IOU_GRID = np.round(np.linspace(0.0, 1.0, 101), 2)
DEG_GRID = np.arange(0.0, 61.0)
CM_GRID = np.round(np.linspace(0.0, 10.0, 51), 2)


# ---------------------------------------------------------------------------------------------
# pose errors


def rotation_of(RT) -> np.ndarray:
    """The rotation of an sRT: its 3x3 with each column divided by the column's norm."""
    A = check_srt(RT, "RT")[:3, :3]
    norms = np.linalg.norm(A, axis=0)
    if np.any(norms <= 0):
        raise ValueError("RT: a column of the 3x3 is zero (no rotation to extract)")
    return A / norms


def pose_errors(RT_pred, RT_gt, class_id: int, handle_visible: bool = True) -> tuple[float, float]:
    """(r_err degrees, t_err centimetres) of an estimate.

    r_err: :func:`~ssconv_jax.metrics.pose.rotation_error_deg` of the rotations (scale removed,
    :func:`rotation_of`), symmetric (the angle between the rotated y axes) for the classes of
    :func:`~ssconv_jax.data.readers.nocs.is_nocs_symmetric`. t_err: ||t_pred - t_gt|| in cm.
    """
    r_err = rotation_error_deg(rotation_of(RT_pred), rotation_of(RT_gt),
                               is_nocs_symmetric(class_id, handle_visible))
    t_err = 100.0 * translation_error(np.asarray(RT_pred, np.float64)[:3, 3],
                                      np.asarray(RT_gt, np.float64)[:3, 3])
    return float(r_err), float(t_err)


# ---------------------------------------------------------------------------------------------
# matching and AP


def score_order(scores) -> np.ndarray:
    """Indices of ``scores`` in descending order; equal scores keep their input order."""
    return np.argsort(-np.asarray(scores, np.float64), kind="stable")


def match_by_score(overlaps, scores, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Greedy NOCS matching of one image and class.

    Args:
        overlaps: (m, n) IoU of prediction i with ground truth j.
        scores: (m,) prediction scores.
        threshold: minimum IoU of a match (inclusive).

    Returns: pred_match (m,) index of the matched ground truth or -1; gt_match (n,) index of
    the matched prediction or -1. Predictions go by :func:`score_order`; each takes the
    unmatched ground truth of highest IoU (ties: the lower index) if that IoU >= threshold.
    """
    overlaps = np.asarray(overlaps, np.float64)
    m, n = overlaps.shape
    pred_match = np.full(m, -1, np.int64)
    gt_match = np.full(n, -1, np.int64)
    for i in score_order(scores):
        free = np.flatnonzero(gt_match < 0)
        if len(free) == 0:
            break
        j = free[np.argmax(overlaps[i, free])]
        if overlaps[i, j] >= threshold:
            pred_match[i], gt_match[j] = j, i
    return pred_match, gt_match


def compute_ap(scores, is_tp, n_gt: int) -> float:
    """All-points VOC average precision with the monotone precision envelope.

    Args:
        scores: (m,) prediction scores (any images pooled); sorted here by :func:`score_order`.
        is_tp: (m,) bool, whether each prediction is a true positive.
        n_gt: number of ground-truth objects (recall denominator).

    Returns: AP in [0, 1]; NaN when ``n_gt == 0`` (undefined: leave the class out of the mAP).
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    is_tp = np.asarray(is_tp, bool).reshape(-1)
    if scores.shape != is_tp.shape:
        raise ValueError(f"is_tp: shape {is_tp.shape} differs from scores {scores.shape}")
    if n_gt < 0 or int(is_tp.sum()) > n_gt:
        raise ValueError(f"n_gt: {n_gt} is below the number of true positives {int(is_tp.sum())}")
    if n_gt == 0:
        return float("nan")
    tp = is_tp[score_order(scores)]
    cum = np.cumsum(tp)
    precision = np.concatenate([[0.0], cum / np.arange(1, len(tp) + 1), [0.0]])
    recall = np.concatenate([[0.0], cum / n_gt, [1.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # envelope
    steps = np.flatnonzero(recall[1:] != recall[:-1]) + 1
    return float(np.sum((recall[steps] - recall[steps - 1]) * precision[steps]))


# ---------------------------------------------------------------------------------------------
# NOCS evaluation

RESULT_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility", "pred_class_ids",
               "pred_RTs", "pred_scales", "pred_scores")


def image_arrays(res: Mapping, where: str = "result") -> dict:
    """One per-image result dict (:data:`RESULT_KEYS`) as checked float64 / int64 / bool arrays
    (gt_handle_visibility optional: all True); ValueError ``<where>: ...`` on missing keys or
    inconsistent lengths."""
    k = where
    missing = [key for key in RESULT_KEYS if key not in res and key != "gt_handle_visibility"]
    if missing:
        raise ValueError(f"{k}: missing keys {missing}")
    out = {}
    for side in ("gt", "pred"):
        ids = np.asarray(res[f"{side}_class_ids"]).reshape(-1).astype(np.int64)
        n = len(ids)
        RTs = np.asarray(res[f"{side}_RTs"], np.float64).reshape(-1, 4, 4) if n else np.zeros((0, 4, 4))
        scales = np.asarray(res[f"{side}_scales"], np.float64).reshape(-1, 3) if n else np.zeros((0, 3))
        if len(RTs) != n or len(scales) != n:
            raise ValueError(f"{k}: {side}_RTs / {side}_scales have {len(RTs)} / "
                             f"{len(scales)} entries for {n} {side}_class_ids")
        out[f"{side}_class_ids"], out[f"{side}_RTs"], out[f"{side}_scales"] = ids, RTs, scales
    n_gt, n_pred = len(out["gt_class_ids"]), len(out["pred_class_ids"])
    hv = res.get("gt_handle_visibility")
    hv = np.ones(n_gt, bool) if hv is None else np.asarray(hv).reshape(-1).astype(bool)
    scores = np.asarray(res["pred_scores"], np.float64).reshape(-1)
    if len(hv) != n_gt:
        raise ValueError(f"{k}: gt_handle_visibility has {len(hv)} entries for {n_gt} gts")
    if len(scores) != n_pred:
        raise ValueError(f"{k}: pred_scores has {len(scores)} entries for {n_pred} preds")
    out["gt_handle_visibility"], out["pred_scores"] = hv, scores
    return out


@dataclass
class NocsEval:
    """Per-class AP (fractions; NaN for classes without ground truth) and their means.

    Attributes:
        class_ids: the evaluated class ids; class_names: their names.
        ap: {key: (C,) AP} for the keys of IOU_KEYS and POSE_KEYS; mAP: {key: mean over classes
            with ground truth}.
        n_gt, n_pred: (C,) counts; n_pose_pairs: (C,) pairs matched at IoU 0.1.
        curves: AP vs threshold: "iou" (C, len(IOU_GRID)), "deg" (C, len(DEG_GRID)) without a
            translation limit, "cm" (C, len(CM_GRID)) without a rotation limit; grids alongside.
        iou_method, pose_on_matches: the settings used.
    """

    class_ids: tuple
    class_names: tuple
    ap: dict
    mAP: dict
    n_gt: np.ndarray
    n_pred: np.ndarray
    n_pose_pairs: np.ndarray
    curves: dict = field(repr=False)
    iou_method: str = "exact"
    pose_on_matches: bool = True

    def table(self) -> str:
        """Markdown: one row per class and a mean row, AP in percent."""
        keys = list(IOU_KEYS) + list(POSE_KEYS)
        lines = [f"| class | n_gt | {' | '.join(keys)} |", "|---|---:|" + "---:|" * len(keys)]

        def fmt(v):
            return "-" if not np.isfinite(v) else f"{100 * v:.1f}"

        for c, name in enumerate(self.class_names):
            vals = " | ".join(fmt(self.ap[k][c]) for k in keys)
            lines.append(f"| {name} | {int(self.n_gt[c])} | {vals} |")
        vals = " | ".join(f"**{fmt(self.mAP[k])}**" for k in keys)
        lines.append(f"| **mean** | {int(self.n_gt.sum())} | {vals} |")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """JSON-ready dict (:func:`~ssconv_jax.common.jsonio.jsonable`: NaN as None)."""
        return jsonable({
            "iou_method": self.iou_method, "pose_on_matches": self.pose_on_matches,
            "classes": list(self.class_names),
            "n_gt": self.n_gt, "n_pred": self.n_pred, "n_pose_pairs": self.n_pose_pairs,
            "mAP": self.mAP,
            "ap": {n: {k: v[c] for k, v in self.ap.items()} for c, n in enumerate(self.class_names)},
            "curves": self.curves,
        })

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """JSON text (NaN written as null); also written to ``path`` when given."""
        doc = self.to_dict()
        if path is not None:
            write_json(path, doc, indent=1)
        return dumps(doc, indent=1)

    def plot(self, png_path: str | os.PathLike) -> Path:
        """AP vs 3D IoU, vs rotation (deg) and vs translation (cm) thresholds, per class and mean
        (the NOCS figures), saved as PNG (matplotlib's Agg canvas; pyplot's backend untouched)."""

        fig = Figure(figsize=(12, 3.6), layout="constrained")
        FigureCanvasAgg(fig)
        panels = (("iou", "3D IoU threshold"), ("deg", "rotation threshold (deg)"),
                  ("cm", "translation threshold (cm)"))
        for p, (key, label) in enumerate(panels):
            ax = fig.add_subplot(1, 3, p + 1)
            grid, curves = self.curves[f"{key}_grid"], self.curves[key]
            for c, name in enumerate(self.class_names):
                if self.n_gt[c] > 0:
                    ax.plot(grid, 100 * curves[c], lw=1.2, label=name)
            with np.errstate(all="ignore"):
                if np.any(self.n_gt > 0):
                    ax.plot(grid, 100 * np.nanmean(curves[self.n_gt > 0], axis=0), "k--", lw=1.6,
                            label="mean")
            ax.set_xlabel(label)
            ax.set_ylabel("AP (%)")
            ax.set_ylim(0, 101)
            ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.savefig(png_path, dpi=100)
        return Path(png_path)


def compare_table(evals: Mapping[str, NocsEval]) -> str:
    """Markdown: the mAP (%) of several evaluations of the same predictions side by side
    (``evals``: column name -> NocsEval, e.g. {"exact IoU": ..., "legacy IoU": ...}); one row
    per metric of IOU_KEYS and POSE_KEYS."""
    names = list(evals)
    lines = [f"| mAP (%) | {' | '.join(names)} |", "|---|" + "---:|" * len(names)]
    for key in list(IOU_KEYS) + list(POSE_KEYS):
        vals = [evals[n].mAP[key] for n in names]
        lines.append(f"| {key} | " + " | ".join("-" if not np.isfinite(v) else f"{100 * v:.1f}"
                                               for v in vals) + " |")
    return "\n".join(lines)


def class_mean(values) -> float:
    """Mean of the finite entries of ``values`` (a per-class metric; NaN marks a class where it
    is undefined, e.g. the AP of a class without ground truth); NaN when none is finite."""
    values = np.asarray(values, np.float64)
    ok = np.isfinite(values)
    return float(values[ok].mean()) if ok.any() else float("nan")


def evaluate_nocs(results: Sequence[Mapping], iou_method: str = "exact",
                  class_ids: Sequence[int] | None = None, class_names: Sequence[str] = NOCS_CLASSES,
                  pose_on_matches: bool = True) -> NocsEval:
    """NOCS category-level evaluation of a list of per-image results.

    Args:
        results: per image a dict with the published pickle fields gt_class_ids (n,),
            gt_RTs (n, 4, 4), gt_scales (n, 3), gt_handle_visibility (n,) (optional: all True),
            pred_class_ids (m,), pred_RTs (m, 4, 4), pred_scales (m, 3), pred_scores (m,).
        iou_method: "exact", "aabb" or "legacy" (see the module docstring).
        class_ids: classes to evaluate (default 1..len(class_names)-1); class_names: names by id.
        pose_on_matches: True (the protocol of the published tables): n-deg m-cm AP counts only
            the prediction / ground-truth pairs matched at IoU 0.1, with the number of such
            pairs as the recall denominator (a pair passes when both errors are at or below the
            thresholds). False: every prediction counts (unmatched ones as false positives) and
            every ground truth is in the denominator.

    Returns: :class:`NocsEval`. Symmetric classes follow
    :func:`~ssconv_jax.metrics.iou3d.class_iou` / :func:`pose_errors`
    with each ground truth's handle visibility.
    """
    if iou_method not in IOU_METHODS:
        raise ValueError(f"iou_method: expected one of {IOU_METHODS}, got {iou_method!r}")
    if class_ids is None:
        class_ids = tuple(range(1, len(class_names)))
    class_ids = tuple(int(c) for c in class_ids)
    iou_thr = np.concatenate([IOU_GRID, list(IOU_KEYS.values()), [POSE_MATCH_IOU]])
    C, T = len(class_ids), len(iou_thr)
    scores = [[] for _ in range(C)]  # per class: pooled prediction scores
    tps = [[] for _ in range(C)]  # per class: (m_img, T) bool per image
    pair_scores = [[] for _ in range(C)]
    pair_errs = [[] for _ in range(C)]  # (r_err, t_err) of IoU-0.1 pairs
    pose_scores = [[] for _ in range(C)]
    pose_errs = [[] for _ in range(C)]  # every prediction; inf when unmatched at IoU 0.1
    n_gt, n_pred = np.zeros(C, np.int64), np.zeros(C, np.int64)
    for k, res in enumerate(results):
        r = image_arrays(res, f"results[{k}]")
        for c, cid in enumerate(class_ids):
            g = np.flatnonzero(r["gt_class_ids"] == cid)
            p = np.flatnonzero(r["pred_class_ids"] == cid)
            n_gt[c] += len(g)
            n_pred[c] += len(p)
            if len(p) == 0:
                continue
            s = r["pred_scores"][p]
            overlaps = np.zeros((len(p), len(g)))
            for a, i in enumerate(p):
                for b, j in enumerate(g):
                    overlaps[a, b] = class_iou(r["gt_RTs"][j], r["gt_scales"][j], r["pred_RTs"][i],
                                               r["pred_scales"][i], cid,
                                               bool(r["gt_handle_visibility"][j]), iou_method)
            tp = np.zeros((len(p), T), bool)
            for ti, thr in enumerate(iou_thr):
                tp[:, ti] = match_by_score(overlaps, s, thr)[0] >= 0
            scores[c].append(s)
            tps[c].append(tp)
            pm, _ = match_by_score(overlaps, s, POSE_MATCH_IOU)
            errs = np.full((len(p), 2), np.inf)
            for a, b in enumerate(pm):
                if b >= 0:
                    errs[a] = pose_errors(r["pred_RTs"][p[a]], r["gt_RTs"][g[b]], cid,
                                          bool(r["gt_handle_visibility"][g[b]]))
            matched = pm >= 0
            pair_scores[c].append(s[matched])
            pair_errs[c].append(errs[matched])
            pose_scores[c].append(s)
            pose_errs[c].append(errs)

    def cat(lst, shape):
        return np.concatenate(lst, axis=0) if lst else np.zeros(shape)

    ap_iou = np.full((C, T), np.nan)
    n_pairs = np.zeros(C, np.int64)
    ap_pose = {key: np.full(C, np.nan) for key in POSE_KEYS}
    curve_deg = np.full((C, len(DEG_GRID)), np.nan)
    curve_cm = np.full((C, len(CM_GRID)), np.nan)
    for c in range(C):
        sc, tp = cat(scores[c], (0,)), cat(tps[c], (0, T))
        for ti in range(T):
            ap_iou[c, ti] = compute_ap(sc, tp[:, ti], int(n_gt[c]))
        if pose_on_matches:
            ps, pe = cat(pair_scores[c], (0,)), cat(pair_errs[c], (0, 2))
            n_pairs[c] = len(ps)
            denom = len(ps)
        else:
            ps, pe = cat(pose_scores[c], (0,)), cat(pose_errs[c], (0, 2))
            n_pairs[c] = int(np.isfinite(pe[:, 0]).sum())
            denom = int(n_gt[c])

        def pose_ap(deg, cm, ps=ps, pe=pe, denom=denom):
            return compute_ap(ps, (pe[:, 0] <= deg) & (pe[:, 1] <= cm), denom)

        for key, (deg, cm) in POSE_KEYS.items():
            ap_pose[key][c] = pose_ap(deg, cm)
        curve_deg[c] = [pose_ap(d, np.inf) for d in DEG_GRID]
        curve_cm[c] = [pose_ap(np.inf, cm) for cm in CM_GRID]
    ap = {key: ap_iou[:, len(IOU_GRID) + q] for q, key in enumerate(IOU_KEYS)}
    ap.update(ap_pose)
    names = tuple(class_names[c] if 0 <= c < len(class_names) else str(c) for c in class_ids)
    curves = {"iou_grid": IOU_GRID.copy(), "iou": ap_iou[:, :len(IOU_GRID)],
              "deg_grid": DEG_GRID.copy(), "deg": curve_deg,
              "cm_grid": CM_GRID.copy(), "cm": curve_cm}
    return NocsEval(class_ids=class_ids, class_names=names, ap=ap,
                    mAP={key: class_mean(v) for key, v in ap.items()}, n_gt=n_gt, n_pred=n_pred,
                    n_pose_pairs=n_pairs, curves=curves, iou_method=iou_method,
                    pose_on_matches=pose_on_matches)
