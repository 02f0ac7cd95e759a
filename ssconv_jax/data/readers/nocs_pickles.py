"""Third-party NOCS pickles: the published ground truth (``gts/{real_test,val}/results_*.pkl``)
and Mask R-CNN detections (``segmentation_results`` / ``mrcnn_results``), opt-in only.

Unpickling runs code embedded in the file, so every reader here refuses unless called with
``allow_pickle=True`` (the CLI's ``--allow-pickle``). What we write is never a pickle.

File names: ``results_<split...>_<scene>_<frame>.pkl``, e.g. ``results_real_test_scene_1_0000.pkl``,
``results_test_scene_1_0000.pkl`` (NOCS / SPD / DualPoseNet write ``'_'.join`` of the last three
path parts) or ``results_val_00000_0000.pkl``: the scene and frame are the last two fields.

Detections, two spellings of the same Mask R-CNN output:

* DualPoseNet / the original SS-Conv (``segmentation_results``): ``pred_class_ids`` (n,) int,
  ``pred_scores`` (n,) float, ``pred_masks`` (H, W, n) bool, ``pred_bboxes`` (n, 4) [y1, x1, y2,
  x2], with the ground-truth fields ``gt_*`` and ``image_path`` beside them;
* SPD (``mrcnn_results``): ``class_ids``, ``scores``, ``masks`` (H, W, n), ``rois`` (n, 4).
"""

from __future__ import annotations

import glob
import os
import pickle
import re

import numpy as np

from ssconv_jax.data.io.errors import DatasetFormatError

__all__ = ["PICKLE_REFUSAL", "Detections", "frame_key", "load_pickle", "read_detections",
           "result_files"]

PICKLE_REFUSAL = ("is a Python pickle, and unpickling runs arbitrary code from the file; "
                  "pass allow_pickle=True (command line: --allow-pickle) only if you trust "
                  "its source")
_KEY_RE = re.compile(r"^results_(?:.*_)?(scene_\d+|\d{5})_(\d{4})\.pkl$")
_DETECTION_KEYS = {"pred_class_ids": "class_ids", "pred_scores": "scores", "pred_masks": "masks"}
_SPD_KEYS = {"class_ids": "class_ids", "scores": "scores", "masks": "masks"}


def load_pickle(path, allow_pickle: bool = False) -> dict:
    """One pickle holding a dict, only with ``allow_pickle=True``; errors name the file."""
    path = os.fspath(path)
    if allow_pickle is not True:
        raise ValueError(f"allow_pickle: {path} {PICKLE_REFUSAL}")
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "file not found")
    try:
        with open(path, "rb") as fh:
            d = pickle.load(fh)  # noqa: S301 - opt-in above
    except Exception as exc:  # unpickling raises anything
        raise DatasetFormatError(path, f"cannot unpickle: {exc}") from exc
    if not isinstance(d, dict):
        raise DatasetFormatError(path, f"expected a dict, got {type(d).__name__}")
    return d


def frame_key(path) -> tuple[str, int]:
    """(scene folder name, frame id) of a ``results_..._<scene>_<frame>.pkl`` file name."""
    m = _KEY_RE.match(os.path.basename(os.fspath(path)))
    if not m:
        raise DatasetFormatError(os.fspath(path), "file name is not results_..._<scene>_<4 "
                                                  "digits>.pkl (scene_<N> or 5 digits)")
    return m.group(1), int(m.group(2))


def result_files(folder) -> dict[tuple[str, int], str]:
    """``{(scene, frame): path}`` of the ``results_*.pkl`` files of ``folder`` (not opened)."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise DatasetFormatError(folder, "folder not found")
    paths = sorted(glob.glob(os.path.join(glob.escape(folder), "results_*.pkl")))
    if not paths:
        raise DatasetFormatError(folder, "no results_*.pkl files found")
    out = {}
    for p in paths:
        key = frame_key(p)
        if key in out:
            raise DatasetFormatError(p, f"a second file for scene {key[0]} frame {key[1]} "
                                        f"(first: {out[key]})")
        out[key] = p
    return out


class Detections(dict):
    """One image's detections: class_ids (n,) int64, scores (n,) float64, masks (H, W, n) bool,
    bboxes (n, 4) [y1, x1, y2, x2] or None; ``path``: the file."""


def read_detections(path, allow_pickle: bool = False) -> Detections:
    """One detection pickle in either spelling (module docstring), checked for shapes."""
    path = os.fspath(path)
    d = load_pickle(path, allow_pickle)
    names = _DETECTION_KEYS if "pred_masks" in d else _SPD_KEYS
    missing = [k for k in names if k not in d]
    if missing:
        raise DatasetFormatError(path, f"missing keys {missing} (expected {list(_DETECTION_KEYS)} "
                                       f"or {list(_SPD_KEYS)})")
    ids = np.asarray(d[[k for k, v in names.items() if v == "class_ids"][0]]).reshape(-1)
    scores = np.asarray(d[[k for k, v in names.items() if v == "scores"][0]], np.float64).reshape(-1)
    masks = np.asarray(d[[k for k, v in names.items() if v == "masks"][0]])
    n = len(ids)
    if masks.ndim == 2 and n == 1:
        masks = masks[..., None]
    if masks.ndim != 3 or masks.shape[2] != n or len(scores) != n:
        raise DatasetFormatError(path, f"expected masks (H, W, {n}) and {n} scores for {n} "
                                       f"class ids, got masks {masks.shape}, {len(scores)} scores")
    if n and not np.issubdtype(ids.dtype, np.integer):
        raise DatasetFormatError(path, f"class ids must be integers, got {ids.dtype}")
    box_key = "pred_bboxes" if "pred_masks" in d else "rois"
    boxes = d.get(box_key)
    boxes = None if boxes is None else np.asarray(boxes).reshape(-1, 4)
    return Detections(class_ids=ids.astype(np.int64), scores=scores, masks=masks.astype(bool),
                      bboxes=boxes, path=path)
