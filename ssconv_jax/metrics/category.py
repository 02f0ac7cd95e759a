"""Category-level 6D pose and size metrics (NOCS protocol) and tracking metrics (6-PACK protocol).

Conventions (notes/DATASETS.md): a pose is an sRT (4, 4): upper 3x3 = s R, last column t in
metres, camera point = sRT @ (x, 1) for x in the object's NOCS-centred frame; ``scales`` (3,) are
the box extents in that frame, so the box is ``[-scales/2, scales/2]`` mapped by the sRT. Errors
are in degrees and centimetres. Pure numpy (scipy for the convex hull).

3D IoU, three ways:

* :func:`iou_3d` — **exact** IoU of the two oriented boxes (volume of the convex intersection).
* :func:`iou_3d_aabb` — the protocol as described: axis-aligned bounds of the transformed corners
  (min / max **per coordinate**), then box IoU. Equals the exact value for axis-aligned boxes,
  over-counts volume for rotated ones.
* :func:`iou_3d_nocs_legacy` — what the NOCS reference code computes: it takes min / max over
  the wrong array axis (per corner, over x, y, z), then multiplies 8 "extents". The value is not
  a volume ratio (a 10 cm cube 60 cm in front of the camera, shifted 2 cm sideways: 0.939
  instead of 0.667; it even depends on where the boxes are). **Only for comparison with published
  tables**; never use it to judge a model.

Symmetric classes (bottle, bowl, can; mug when its handle is not visible): the IoU is the max
over 20 rotations of the *first* box (pass the ground truth first) about its own y axis, and the
rotation error is the angle between the y axes.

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

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.spatial import ConvexHull, QhullError

from ssconv_jax.data.readers.nocs import NOCS_CLASSES, NOCS_MUG, NOCS_SYMMETRIC

IOU_METHODS = ("exact", "aabb", "legacy")
N_SYMMETRY_ROTATIONS = 20
IOU_KEYS = {"IoU25": 0.25, "IoU50": 0.5, "IoU75": 0.75}
POSE_KEYS = {"5deg2cm": (5.0, 2.0), "5deg5cm": (5.0, 5.0), "10deg2cm": (10.0, 2.0),
             "10deg5cm": (10.0, 5.0)}
POSE_MATCH_IOU = 0.1
#: threshold grids of the curves (as in the NOCS figures)
IOU_GRID = np.round(np.linspace(0.0, 1.0, 101), 2)
DEG_GRID = np.arange(0.0, 61.0)
CM_GRID = np.round(np.linspace(0.0, 10.0, 51), 2)

# corners in the reference order (x, y, z signs: ++ +, ++ -, -+ +, -+ -, +- +, +- -, -- +, -- -)
_CORNER_SIGNS = np.array([[1, 1, 1], [1, 1, -1], [-1, 1, 1], [-1, 1, -1],
                          [1, -1, 1], [1, -1, -1], [-1, -1, 1], [-1, -1, -1]], np.float64)
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                   if np.count_nonzero(_CORNER_SIGNS[i] != _CORNER_SIGNS[j]) == 1])


# ---------------------------------------------------------------------------------------------
# boxes and IoU


def _check_pose(RT, name: str) -> np.ndarray:
    RT = np.asarray(RT, np.float64)
    if RT.shape != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) sRT, got shape {RT.shape}")
    if not np.all(np.isfinite(RT)):
        raise ValueError(f"{name}: contains NaN or inf")
    return RT


def _check_scales(scales, name: str) -> np.ndarray:
    scales = np.asarray(scales, np.float64)
    if scales.shape != (3,):
        raise ValueError(f"{name}: expected (3,) box extents, got shape {scales.shape}")
    if not np.all(np.isfinite(scales)) or np.any(scales < 0):
        raise ValueError(f"{name}: extents must be finite and >= 0, got {scales}")
    return scales


def box_corners(scales) -> np.ndarray:
    """(8, 3) corners ``+-scales/2`` of a box, in the NOCS reference order (x, y, z signs
    ``+++, ++-, -++, -+-, +-+, +--, --+, ---``)."""
    return _CORNER_SIGNS * (_check_scales(scales, "scales") / 2.0)


def transform_box(RT, scales) -> np.ndarray:
    """(8, 3) camera-frame corners of the box ``scales`` posed by ``RT``."""
    RT = _check_pose(RT, "RT")
    return box_corners(scales) @ RT[:3, :3].T + RT[:3, 3]


def _aabb_iou(lo1, hi1, lo2, hi2) -> float:
    inter = np.clip(np.minimum(hi1, hi2) - np.maximum(lo1, lo2), 0.0, None).prod()
    union = (hi1 - lo1).prod() + (hi2 - lo2).prod() - inter
    return float(inter / union) if union > 0 else 0.0


def iou_3d_aabb(RT_1, scales_1, RT_2, scales_2) -> float:
    """IoU of the axis-aligned bounds (per coordinate) of the two posed boxes' corners."""
    c1, c2 = transform_box(RT_1, scales_1), transform_box(RT_2, scales_2)
    return _aabb_iou(c1.min(0), c1.max(0), c2.min(0), c2.max(0))


def iou_3d_nocs_legacy(RT_1, scales_1, RT_2, scales_2) -> float:
    """The NOCS reference implementation's "3D IoU", bug included, **for comparison with
    published tables only**.

    It bounds each corner over its own three coordinates (``max(x_i, y_i, z_i)``, ``min(...)``
    for corner i) instead of each coordinate over the 8 corners, intersects these 8 "intervals"
    of the two boxes corner by corner (in the order of :func:`box_corners`) and multiplies them.
    The result is not a volume ratio (it depends on where the boxes are in the camera frame) and
    is usually higher than the true IoU.
    """
    c1, c2 = transform_box(RT_1, scales_1), transform_box(RT_2, scales_2)
    hi1, lo1 = c1.max(1), c1.min(1)  # (8,): the axis bug
    hi2, lo2 = c2.max(1), c2.min(1)
    overlap = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    inter = 0.0 if overlap.min() < 0 else float(np.prod(overlap))
    union = float(np.prod(hi1 - lo1) + np.prod(hi2 - lo2) - inter)
    return inter / union if union > 0 else 0.0


def _box_frame(RT, scales):
    """Affine map of the unit cube [-1, 1]^3 onto the box: x = M u + t, and its |det|."""
    M = RT[:3, :3] * (scales / 2.0)[None, :]
    return M, RT[:3, 3], abs(float(np.linalg.det(M)))


def _points_inside(u: np.ndarray, tol: float) -> np.ndarray:
    return np.all(np.abs(u) <= 1.0 + tol, axis=-1)


def _edge_face_points(corners_u: np.ndarray, tol: float) -> np.ndarray:
    """Points where the edges of a box (corners given in the other box's unit-cube frame) cross
    the unit cube's faces and lie inside the cube."""
    a = corners_u[_EDGES[:, 0]][:, None, :]  # (12, 1, 3)
    d = corners_u[_EDGES[:, 1]][:, None, :] - a
    axis = np.repeat(np.arange(3), 2)  # the 6 faces: x = -1, x = 1, y = -1, ...
    side = np.tile([-1.0, 1.0], 3)
    a_k, d_k = a[:, :, axis], d[:, :, axis]  # (12, 1, 6)
    ok = np.abs(d_k) > 1e-15
    s = np.where(ok, (side - a_k) / np.where(ok, d_k, 1.0), -1.0)[:, 0, :]  # (12, 6)
    ok = ok[:, 0, :] & (s >= -tol) & (s <= 1.0 + tol)
    p = a + np.clip(s, 0.0, 1.0)[..., None] * d  # (12, 6, 3)
    p = p[ok]
    return p[_points_inside(p, tol)]


def _hull_volume(points: np.ndarray) -> float:

    if len(points) < 4:
        return 0.0
    try:
        return float(ConvexHull(points).volume)
    except QhullError:  # flat (touching boxes) or nearly so
        sv = np.linalg.svd(points - points.mean(0), compute_uv=False)
        if sv[0] == 0 or sv[2] <= 1e-10 * sv[0]:
            return 0.0
        return float(ConvexHull(points, qhull_options="QJ").volume)


def iou_3d(RT_1, scales_1, RT_2, scales_2) -> float:
    """Exact IoU of the two oriented boxes: the volume of their convex intersection over the
    union's volume.

    The intersection's vertices are the corners of either box inside the other and the points
    where an edge of one crosses a face of the other; its volume is their convex hull's. Works in
    the second box's unit-cube frame (IoU is invariant under affine maps), so it also holds for
    sRTs whose 3x3 is any invertible matrix. Identical, nested, touching (IoU 0) and disjoint
    boxes are handled; a box of zero volume has IoU 0.
    """
    RT_1, RT_2 = _check_pose(RT_1, "RT_1"), _check_pose(RT_2, "RT_2")
    scales_1, scales_2 = _check_scales(scales_1, "scales_1"), _check_scales(scales_2, "scales_2")
    M1, t1, v1 = _box_frame(RT_1, scales_1)
    M2, t2, v2 = _box_frame(RT_2, scales_2)
    if v1 <= 1e-300 or v2 <= 1e-300:
        return 0.0
    c1 = transform_box(RT_1, scales_1)
    c2 = transform_box(RT_2, scales_2)
    if np.any(c1.min(0) > c2.max(0)) or np.any(c2.min(0) > c1.max(0)):
        return 0.0  # disjoint bounds
    tol = 1e-9
    # everything in box 2's frame, where box 2 is the cube [-1, 1]^3 of volume 8
    inv2 = np.linalg.inv(M2)
    c1_in_2 = (c1 - t2) @ inv2.T
    c2_in_1 = (c2 - t1) @ np.linalg.inv(M1).T
    cube = _CORNER_SIGNS
    pts = [c1_in_2[_points_inside(c1_in_2, tol)],
           cube[_points_inside(c2_in_1, tol)],
           _edge_face_points(c1_in_2, tol)]
    # edges of box 2 crossing the faces of box 1: found in box 1's frame, mapped to box 2's
    q = _edge_face_points(c2_in_1, tol)
    pts.append(((q @ M1.T + t1) - t2) @ inv2.T)
    inter = _hull_volume(np.concatenate(pts, axis=0)) * (v2 / 8.0)
    inter = min(inter, v1, v2)
    union = v1 + v2 - inter
    return float(inter / union) if union > 0 else 0.0


_IOU_FUNCTIONS = {"exact": iou_3d, "aabb": iou_3d_aabb, "legacy": iou_3d_nocs_legacy}


def is_symmetric(class_id: int, handle_visible: bool = True) -> bool:
    """Whether ``class_id`` is scored as symmetric about y: bottle, bowl, can, and the mug when
    its handle is not visible."""
    return int(class_id) in NOCS_SYMMETRIC or (int(class_id) == NOCS_MUG and not handle_visible)


def rotation_y(theta: float) -> np.ndarray:
    """(4, 4) rotation by ``theta`` radians about the y axis."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


def class_iou(RT_1, scales_1, RT_2, scales_2, class_id: int, handle_visible: bool = True,
              method: str = "exact") -> float:
    """3D IoU with the symmetric-class rule: for symmetric classes (:func:`is_symmetric`) the
    max over the first box rotated about its own y axis by 2 pi k / 20, k = 0..19.

    Args: pass the ground truth as (RT_1, scales_1). method: "exact" (:func:`iou_3d`), "aabb"
    (:func:`iou_3d_aabb`) or "legacy" (:func:`iou_3d_nocs_legacy`, published-table comparison).
    """
    if method not in _IOU_FUNCTIONS:
        raise ValueError(f"method: expected one of {IOU_METHODS}, got {method!r}")
    fn = _IOU_FUNCTIONS[method]
    if not is_symmetric(class_id, handle_visible):
        return fn(RT_1, scales_1, RT_2, scales_2)
    RT_1 = _check_pose(RT_1, "RT_1")
    return max(fn(RT_1 @ rotation_y(2.0 * np.pi * k / N_SYMMETRY_ROTATIONS), scales_1, RT_2,
                  scales_2) for k in range(N_SYMMETRY_ROTATIONS))


# ---------------------------------------------------------------------------------------------
# pose errors


def rotation_of(RT) -> np.ndarray:
    """The rotation of an sRT: its 3x3 with each column divided by the column's norm."""
    A = _check_pose(RT, "RT")[:3, :3]
    norms = np.linalg.norm(A, axis=0)
    if np.any(norms <= 0):
        raise ValueError("RT: a column of the 3x3 is zero (no rotation to extract)")
    return A / norms


def pose_errors(RT_pred, RT_gt, class_id: int, handle_visible: bool = True) -> tuple[float, float]:
    """(r_err degrees, t_err centimetres) of an estimate.

    r_err: the geodesic angle between the rotations (scale removed, :func:`rotation_of`); for
    symmetric classes (:func:`is_symmetric`) the angle between the rotated y axes.
    t_err: ||t_pred - t_gt|| in cm.
    """
    R1, R2 = rotation_of(RT_pred), rotation_of(RT_gt)
    if is_symmetric(class_id, handle_visible):
        cos = float(R1[:, 1] @ R2[:, 1] / (np.linalg.norm(R1[:, 1]) * np.linalg.norm(R2[:, 1])))
    else:
        cos = (float(np.trace(R1 @ R2.T)) - 1.0) / 2.0
    r_err = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    t_err = 100.0 * float(np.linalg.norm(np.asarray(RT_pred, np.float64)[:3, 3]
                                         - np.asarray(RT_gt, np.float64)[:3, 3]))
    return r_err, t_err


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


def _image_arrays(res: Mapping, k: int) -> dict:
    missing = [key for key in RESULT_KEYS if key not in res and key != "gt_handle_visibility"]
    if missing:
        raise ValueError(f"results[{k}]: missing keys {missing}")
    out = {}
    for side in ("gt", "pred"):
        ids = np.asarray(res[f"{side}_class_ids"]).reshape(-1).astype(np.int64)
        n = len(ids)
        RTs = np.asarray(res[f"{side}_RTs"], np.float64).reshape(-1, 4, 4) if n else np.zeros((0, 4, 4))
        scales = np.asarray(res[f"{side}_scales"], np.float64).reshape(-1, 3) if n else np.zeros((0, 3))
        if len(RTs) != n or len(scales) != n:
            raise ValueError(f"results[{k}]: {side}_RTs / {side}_scales have {len(RTs)} / "
                             f"{len(scales)} entries for {n} {side}_class_ids")
        out[f"{side}_class_ids"], out[f"{side}_RTs"], out[f"{side}_scales"] = ids, RTs, scales
    n_gt, n_pred = len(out["gt_class_ids"]), len(out["pred_class_ids"])
    hv = res.get("gt_handle_visibility")
    hv = np.ones(n_gt, bool) if hv is None else np.asarray(hv).reshape(-1).astype(bool)
    scores = np.asarray(res["pred_scores"], np.float64).reshape(-1)
    if len(hv) != n_gt:
        raise ValueError(f"results[{k}]: gt_handle_visibility has {len(hv)} entries for {n_gt} gts")
    if len(scores) != n_pred:
        raise ValueError(f"results[{k}]: pred_scores has {len(scores)} entries for {n_pred} preds")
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
        def clean(v):
            return None if not np.isfinite(v) else float(v)

        return {
            "iou_method": self.iou_method, "pose_on_matches": self.pose_on_matches,
            "classes": list(self.class_names),
            "n_gt": self.n_gt.tolist(), "n_pred": self.n_pred.tolist(),
            "n_pose_pairs": self.n_pose_pairs.tolist(),
            "mAP": {k: clean(v) for k, v in self.mAP.items()},
            "ap": {n: {k: clean(v[c]) for k, v in self.ap.items()}
                   for c, n in enumerate(self.class_names)},
            "curves": {k: (v.tolist() if k.endswith("_grid") else
                           [[clean(x) for x in row] for row in v]) for k, v in self.curves.items()},
        }

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """JSON text (NaN written as null); also written to ``path`` when given."""
        text = json.dumps(self.to_dict(), indent=1)
        if path is not None:
            Path(path).write_text(text)
        return text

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


def _nanmean(values) -> float:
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

    Returns: :class:`NocsEval`. Symmetric classes follow :func:`class_iou` / :func:`pose_errors`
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
        r = _image_arrays(res, k)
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
                    mAP={key: _nanmean(v) for key, v in ap.items()}, n_gt=n_gt, n_pred=n_pred,
                    n_pose_pairs=n_pairs, curves=curves, iou_method=iou_method,
                    pose_on_matches=pose_on_matches)


# ---------------------------------------------------------------------------------------------
# tracking (6-PACK protocol)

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
        def clean(d):
            return {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                    for k, v in d.items()}

        return {"iou_method": self.iou_method,
                "per_class": {k: clean(v) for k, v in self.per_class.items()},
                "mean": clean(self.mean)}

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=1)
        if path is not None:
            Path(path).write_text(text)
        return text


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
        iou_method: see :func:`class_iou`.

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
    mean = {k: _nanmean([v[k] for v in per_class.values()]) for k in TRACKING_KEYS}
    mean["n_frames"] = int(sum(v["n_frames"] for v in per_class.values()))
    mean["n_sequences"] = len(per_frame)
    return TrackingEval(per_class=per_class, mean=mean, per_frame=per_frame, iou_method=iou_method)
