"""Instance-level 6D pose metrics (BOP / DenseFusion protocol) and result tables.

Conventions: a pose maps model points to the camera, ``x_cam = R @ p + t``; lengths in metres
unless a name says otherwise. Numpy functions accept one pose (R (3, 3), t (3,)) or a batch with
leading axes (R (..., 3, 3), t (..., 3)). ``add_jnp`` / ``adds_jnp`` are batched, differentiable
jax versions for losses.

* ADD: mean over model points of ||(R p + t) - (R* p + t*)||.
* ADD-S: mean over the ground-truth-posed points of the distance to the nearest estimated-posed
  point (symmetric objects).
* A pose is correct when its error is **strictly** below ``k * diameter`` (k = 0.1).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from ssconv_jax.data.readers.linemod_meta import LINEMOD_NAMES


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``R @ p + t`` for points (..., M, 3) with R (..., 3, 3), t (..., 3)."""
    points = np.asarray(points)
    return np.einsum("...ij,...mj->...mi", R, points) + np.asarray(t)[..., None, :]


def add_error(R_est, t_est, R_gt, t_gt, model_points) -> np.ndarray:
    """ADD (metres): mean distance between corresponding model points under the two poses.

    Shapes: R (..., 3, 3), t (..., 3), model_points (M, 3) or (..., M, 3). Returns (...).
    """
    a = transform_points(model_points, np.asarray(R_est, np.float64), np.asarray(t_est, float))
    b = transform_points(model_points, np.asarray(R_gt, np.float64), np.asarray(t_gt, float))
    return np.linalg.norm(a - b, axis=-1).mean(axis=-1)


def adds_error(R_est, t_est, R_gt, t_gt, model_points) -> np.ndarray:
    """ADD-S (metres): mean over GT-posed points of the nearest estimated-posed point distance.

    Same shapes as :func:`add_error`; nearest neighbours by a k-d tree per pose.
    """
    est = transform_points(model_points, np.asarray(R_est, np.float64), np.asarray(t_est, float))
    gt = transform_points(model_points, np.asarray(R_gt, np.float64), np.asarray(t_gt, float))
    lead = np.broadcast_shapes(est.shape[:-2], gt.shape[:-2])
    est = np.broadcast_to(est, lead + est.shape[-2:]).reshape(-1, *est.shape[-2:])
    gt = np.broadcast_to(gt, lead + gt.shape[-2:]).reshape(-1, *gt.shape[-2:])
    out = np.array([cKDTree(e).query(g, k=1)[0].mean() for e, g in zip(est, gt, strict=True)])
    return out.reshape(lead)


def add_or_adds(R_est, t_est, R_gt, t_gt, model_points, symmetric) -> np.ndarray:
    """ADD for asymmetric, ADD-S for symmetric objects. ``symmetric`` bool or (...) bool."""
    sym = np.asarray(symmetric, dtype=bool)
    add = add_error(R_est, t_est, R_gt, t_gt, model_points)
    if not sym.any():
        return add
    adds = adds_error(R_est, t_est, R_gt, t_gt, model_points)
    return np.where(sym, adds, add)


def rotation_error_deg(R_est, R_gt, symmetric=False) -> np.ndarray:
    """Rotation error in degrees, with the continuous-symmetry rule.

    Args:
        R_est, R_gt: (..., 3, 3) rotations (broadcast against each other).
        symmetric: bool or (...) bool: True for an object with a continuous symmetry about its
            model y axis (NOCS convention: bottle, bowl, can; mug without visible handle).

    Returns: (...) float64: the geodesic angle arccos((tr(R R*^T) - 1) / 2), or where
    ``symmetric`` the angle between the rotated y axes ``R[:, 1]`` and ``R*[:, 1]`` (a rotation
    about y is no error). Cosines are clamped to [-1, 1].
    """
    R_est, R_gt = np.asarray(R_est, np.float64), np.asarray(R_gt, np.float64)
    tr = np.einsum("...ij,...ij->...", R_est, R_gt)
    full = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    sym = np.asarray(symmetric, dtype=bool)
    if not sym.any():
        return full
    y_est, y_gt = R_est[..., :, 1], R_gt[..., :, 1]
    cos_y = np.sum(y_est * y_gt, -1) / (np.linalg.norm(y_est, axis=-1) * np.linalg.norm(y_gt, axis=-1))
    return np.where(sym, np.degrees(np.arccos(np.clip(cos_y, -1.0, 1.0))), full)


def translation_error(t_est, t_gt) -> np.ndarray:
    """Euclidean distance ||t - t*|| (same unit as the inputs)."""
    return np.linalg.norm(np.asarray(t_est, np.float64) - np.asarray(t_gt, np.float64), axis=-1)


def correct(errors, diameters, k: float = 0.1) -> np.ndarray:
    """Bool array: error < k * diameter (strict)."""
    return np.asarray(errors) < k * np.asarray(diameters)


def accuracy(errors, diameters, k: float = 0.1) -> float:
    """Fraction of poses with error < k * diameter (strict), in [0, 1]."""
    ok = correct(errors, diameters, k)
    if ok.size == 0:
        raise ValueError("errors: empty")
    return float(ok.mean())


# ------------------------------------------------------------------------------------------------
# jax versions (batched, differentiable) for losses


def add_jnp(R_est, t_est, R_gt, t_gt, model_points):
    """ADD with jax: R (B, 3, 3), t (B, 3), model_points (B, M, 3) -> (B,)."""

    diff = jnp.einsum("bij,bmj->bmi", R_est - R_gt, model_points) + (t_est - t_gt)[:, None, :]
    return jnp.sqrt(jnp.sum(diff * diff, axis=-1) + 1e-12).mean(axis=-1)


def adds_jnp(R_est, t_est, R_gt, t_gt, model_points):
    """ADD-S with jax by brute-force nearest neighbours (B, M, M distances): -> (B,)."""

    est = jnp.einsum("bij,bmj->bmi", R_est, model_points) + t_est[:, None, :]
    gt = jnp.einsum("bij,bmj->bmi", R_gt, model_points) + t_gt[:, None, :]
    d2 = (
        jnp.sum(gt * gt, -1)[:, :, None]
        + jnp.sum(est * est, -1)[:, None, :]
        - 2.0 * jnp.einsum("bmi,bni->bmn", gt, est)
    )
    return jnp.sqrt(jnp.maximum(d2.min(axis=-1), 0.0) + 1e-12).mean(axis=-1)


def rotation_error_deg_jnp(R_est, R_gt, symmetric=False):
    """:func:`rotation_error_deg` with jax (jit-able, for training-time metrics): R (..., 3, 3),
    ``symmetric`` bool or (...) bool -> (...) degrees. Not meant to be differentiated (arccos at
    the clamped ends has no finite gradient)."""
    tr = jnp.sum(R_est * R_gt, axis=(-2, -1))
    full = jnp.degrees(jnp.arccos(jnp.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    y_est, y_gt = R_est[..., :, 1], R_gt[..., :, 1]
    cos_y = jnp.sum(y_est * y_gt, -1) / (jnp.linalg.norm(y_est, axis=-1) * jnp.linalg.norm(y_gt, axis=-1))
    return jnp.where(symmetric, jnp.degrees(jnp.arccos(jnp.clip(cos_y, -1.0, 1.0))), full)


def add_or_adds_jnp(R_est, t_est, R_gt, t_gt, model_points, symmetric):
    """Per-sample ADD or ADD-S (``symmetric`` (B,) bool) with jax -> (B,)."""

    return jnp.where(symmetric, adds_jnp(R_est, t_est, R_gt, t_gt, model_points),
                     add_jnp(R_est, t_est, R_gt, t_gt, model_points))


# ------------------------------------------------------------------------------------------------
# tables


def per_object_accuracy(obj_ids, errors, diameters, k: float = 0.1) -> dict:
    """Accuracy at k * diameter per object and their mean.

    Args:
        obj_ids: (S,) object id of each evaluated pose; errors: (S,) ADD(-S) in metres;
            diameters: (S,) metres.

    Returns:
        {"per_object": {obj_id: {"accuracy": float in [0, 1], "count": int,
         "mean_error": float}}, "mean": mean of the per-object accuracies, "overall": accuracy
         over all poses, "k": k}.
    """
    obj_ids = np.asarray(obj_ids).astype(int)
    errors = np.asarray(errors, dtype=np.float64)
    diameters = np.asarray(diameters, dtype=np.float64)
    if not (obj_ids.shape == errors.shape == diameters.shape) or obj_ids.ndim != 1:
        raise ValueError(f"obj_ids, errors, diameters: need equal 1-D shapes, got "
                         f"{obj_ids.shape}, {errors.shape}, {diameters.shape}")
    if len(obj_ids) == 0:
        raise ValueError("errors: empty")
    per = {}
    for o in sorted(set(obj_ids.tolist())):
        sel = obj_ids == o
        per[o] = {"accuracy": accuracy(errors[sel], diameters[sel], k),
                  "count": int(sel.sum()), "mean_error": float(errors[sel].mean())}
    return {"per_object": per, "mean": float(np.mean([v["accuracy"] for v in per.values()])),
            "overall": accuracy(errors, diameters, k), "k": k}


def format_accuracy_table(results: Mapping, names: Mapping[int, str] | None = None,
                          metric: str = "ADD(-S)") -> str:
    """A Markdown table of :func:`per_object_accuracy` results (percentages), LineMOD names by
    default (pass the synthetic names for synthetic data)."""
    names = LINEMOD_NAMES if names is None else names
    k = results.get("k", 0.1)
    lines = [f"| id | object | n | {metric} < {k:g} d (%) | mean error (mm) |",
             "|---:|---|---:|---:|---:|"]
    for o, v in sorted(results["per_object"].items()):
        lines.append(f"| {o} | {names.get(int(o), str(o))} | {v['count']} | "
                     f"{100 * v['accuracy']:.1f} | {1000 * v['mean_error']:.1f} |")
    lines.append(f"| | **mean** | | **{100 * results['mean']:.1f}** | |")
    return "\n".join(lines)


BOP_CSV_COLUMNS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def write_bop_csv(path: str | os.PathLike, rows: Sequence[Mapping]) -> None:
    """Write pose estimates as a BOP results CSV.

    Each row: scene_id, im_id, obj_id (int), score (float), R (3, 3) or 9 numbers (row-major),
    t (3,) **metres** (written in mm), time (seconds for the image, -1 if unknown). The file has
    the header ``scene_id,im_id,obj_id,score,R,t,time``; R and t are space-separated numbers.
    Lines end in ``\\n`` as bop_toolkit writes them (csv's default would be CRLF).
    """
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(BOP_CSV_COLUMNS)
        for i, r in enumerate(rows):
            missing = [c for c in BOP_CSV_COLUMNS if c not in r and c != "time"]
            if missing:
                raise ValueError(f"rows[{i}]: missing {missing}")
            R = np.asarray(r["R"], dtype=np.float64).reshape(-1)
            t = np.asarray(r["t"], dtype=np.float64).reshape(-1) * 1000.0
            if R.size != 9 or t.size != 3:
                raise ValueError(f"rows[{i}]: R needs 9 numbers and t 3, got {R.size}, {t.size}")
            w.writerow([int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]),
                        repr(float(r["score"])), " ".join(repr(float(x)) for x in R),
                        " ".join(repr(float(x)) for x in t), repr(float(r.get("time", -1.0)))])


def read_bop_csv(path: str | os.PathLike) -> list[dict]:
    """Read a BOP results CSV back: R (3, 3), t (3,) metres."""
    out = []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != BOP_CSV_COLUMNS:
            raise ValueError(f"{os.fspath(path)}: header {reader.fieldnames} is not "
                             f"{','.join(BOP_CSV_COLUMNS)}")
        for r in reader:
            out.append({"scene_id": int(r["scene_id"]), "im_id": int(r["im_id"]),
                        "obj_id": int(r["obj_id"]), "score": float(r["score"]),
                        "R": np.array(r["R"].split(), dtype=np.float64).reshape(3, 3),
                        "t": np.array(r["t"].split(), dtype=np.float64) / 1000.0,
                        "time": float(r["time"])})
    return out
