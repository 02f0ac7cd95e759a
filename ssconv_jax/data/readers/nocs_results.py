"""NOCS-format result files: per image the NOCS result dict (what NOCS's, SPD's and
DualPoseNet's evaluations read), and per tracked object a sequence of poses.

We write ``.npz`` (``numpy.savez``, loaded with ``allow_pickle=False``: nothing in it can
execute); published results of other methods are pickles, read only with ``allow_pickle=True``.

Image results (keys as NOCS's ``results_*.pkl``): gt_class_ids (n,), gt_RTs (n, 4, 4),
gt_scales (n, 3), gt_handle_visibility (n,), pred_class_ids (m,), pred_scores (m,),
pred_RTs (m, 4, 4), pred_scales (m, 3), optional gt_bboxes / pred_bboxes (., 4) and
image_path. Tracking sequences: class_id (), pred_RTs (F, 4, 4), pred_scales (F, 3),
gt_RTs (F, 4, 4), gt_scales (F, 3), optional handle_visible (F,) and the initialisation frame
init_pred_RT (4, 4), init_gt_RT (4, 4), init_gt_scales (3,) (what
:func:`~ssconv_jax.metrics.tracking.tracking_metrics` takes).
"""

from __future__ import annotations

import glob
import os
import zipfile

import numpy as np

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.nocs_pickles import load_pickle

__all__ = ["IMAGE_KEYS", "TRACK_KEYS", "kind_of", "read_result_file", "read_result_folder",
           "write_result_npz"]

IMAGE_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "pred_class_ids", "pred_scores", "pred_RTs",
              "pred_scales")
TRACK_KEYS = ("class_id", "pred_RTs", "pred_scales", "gt_RTs", "gt_scales")
_INIT = ("init_pred_RT", "init_gt_RT", "init_gt_scales")


def write_result_npz(path, result: dict) -> str:
    """Write one result dict as ``.npz`` (string fields as unicode arrays, no pickles)."""
    path = os.fspath(path)
    arrays = {k: np.asarray(v) for k, v in result.items() if v is not None}
    bad = [k for k, v in arrays.items() if v.dtype == object]
    if bad:
        raise ValueError(f"result: fields {bad} are not numeric or text arrays")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    np.savez(path, **arrays)
    return path


def kind_of(d) -> str:
    """"image" (a NOCS per-image result dict) or "track" (a tracked sequence)."""
    keys = set(d)
    if set(IMAGE_KEYS) <= keys:
        return "image"
    if set(TRACK_KEYS) <= keys:
        return "track"
    raise ValueError(f"missing keys: an image result needs {list(IMAGE_KEYS)}, a tracked "
                     f"sequence {list(TRACK_KEYS)}; got {sorted(keys)}")


def read_result_file(path, allow_pickle: bool = False) -> dict:
    """One ``.npz`` or (``allow_pickle``) ``.pkl`` result as a dict of arrays, with its kind
    checked (:func:`kind_of`); a tracked sequence's init_* fields become ``init``."""
    path = os.fspath(path)
    if path.endswith(".npz"):
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise DatasetFormatError(path, f"cannot read npz: {exc}") from None
    elif path.endswith(".pkl"):
        d = load_pickle(path, allow_pickle)
    else:
        raise DatasetFormatError(path, "expected a .npz or .pkl result file")
    try:
        kind = kind_of(d)
    except ValueError as exc:
        raise DatasetFormatError(path, str(exc)) from None
    if kind == "track":
        if all(k in d for k in _INIT):
            d["init"] = {"pred_RT": d.pop("init_pred_RT"), "gt_RT": d.pop("init_gt_RT"),
                         "gt_scales": d.pop("init_gt_scales")}
        d["class_id"] = int(np.asarray(d["class_id"]).reshape(()))
    d["kind"], d["file"] = kind, path
    return d


def read_result_folder(folder, allow_pickle: bool = False) -> tuple[str, list[dict]]:
    """(kind, results) of every ``*.npz`` (and, with ``allow_pickle``, ``*.pkl``) file of
    ``folder`` in name order; all files must be of one kind. Pickles present without
    ``allow_pickle`` are an error (rather than silently left out)."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise DatasetFormatError(folder, "folder not found")
    npz = sorted(glob.glob(os.path.join(glob.escape(folder), "*.npz")))
    pkl = sorted(glob.glob(os.path.join(glob.escape(folder), "*.pkl")))
    if pkl and not allow_pickle:
        raise ValueError(f"allow_pickle: {folder} holds {len(pkl)} .pkl files (e.g. "
                         f"{os.path.basename(pkl[0])}); Python pickles run arbitrary code when "
                         "read: pass --allow-pickle (allow_pickle=True) only if you trust them")
    paths = sorted(npz + pkl)
    if not paths:
        raise DatasetFormatError(folder, "no result files (*.npz, *.pkl)")
    results = [read_result_file(p, allow_pickle) for p in paths]
    kinds = {r["kind"] for r in results}
    if len(kinds) > 1:
        first = {k: next(r["file"] for r in results if r["kind"] == k) for k in kinds}
        raise DatasetFormatError(folder, f"mixes image results and tracked sequences ({first})")
    return kinds.pop(), results
