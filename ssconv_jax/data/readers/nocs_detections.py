"""Observed clouds of Mask R-CNN detections on a NOCS split (the published tables' protocol:
the detector's masks, classes and scores instead of the ground-truth masks).

Each detection's cloud is its mask's pixels with depth, back-projected with the frame's
intrinsics; a detection with fewer than :data:`MIN_DETECTION_PIXELS` such pixels is dropped,
as the original SS-Conv's test loader drops it (it then has no prediction, so its ground truth,
if any, is a miss). Detection files are pickles (:mod:`~ssconv_jax.data.readers.nocs_pickles`):
``allow_pickle`` must be given.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from ssconv_jax.data.batching import choose_indices
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.nocs import NocsDataset
from ssconv_jax.data.readers.nocs_pickles import read_detections, result_files

__all__ = ["MIN_DETECTION_PIXELS", "DetectedObject", "detected_objects"]

MIN_DETECTION_PIXELS = 16


@dataclass
class DetectedObject:
    """One kept detection: points (M, 3) camera metres, colors (M, 3) in [0, 1], class_id,
    score, prefix (its frame), index (its position in the detection file)."""

    points: np.ndarray
    colors: np.ndarray
    class_id: int
    score: float
    prefix: str
    index: int


def detected_objects(root, subset: str, folder, allow_pickle: bool = False, classes=None,
                     max_points: int = 2048, seed: int = 0):
    """The kept detections of the frames of ``subset`` that have a file in ``folder``.

    Returns (objects, frames, info): the DetectedObject list; every frame prefix of the subset
    (frames without a detection file have no detections); info counts: files, detections,
    kept, dropped_few_pixels, dropped_class (not in ``classes``), frames_without_file.
    """
    ds = NocsDataset(root, subset)
    files = result_files(folder)
    by_key = {_key(p): i for i, p in enumerate(ds.index)}
    unknown = sorted(set(files) - set(by_key))
    if unknown:
        raise DatasetFormatError(files[unknown[0]], f"no frame {unknown[0][1]:04d} of scene "
                                                    f"{unknown[0][0]} in {ds.dir}")
    want = None if classes is None else {int(c) for c in classes}
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    info = Counter(files=len(files))
    out = []
    for key, path in sorted(files.items(), key=lambda kv: by_key[kv[0]]):
        frame = ds[by_key[key]]
        det = read_detections(path, allow_pickle)
        if det["masks"].shape[:2] != frame.mask.shape:
            raise DatasetFormatError(path, f"masks are {det['masks'].shape[:2]}, the frame "
                                           f"{frame.mask.shape}")
        K = frame.K
        for j, cid in enumerate(det["class_ids"].tolist()):
            info["detections"] += 1
            if want is not None and cid not in want:
                info["dropped_class"] += 1
                continue
            rows, cols = np.nonzero(det["masks"][..., j] & (frame.depth_m > 0))
            if len(rows) < MIN_DETECTION_PIXELS:
                info["dropped_few_pixels"] += 1
                continue
            if len(rows) > max_points:
                idx, _ = choose_indices(len(rows), max_points, rng)
                rows, cols = rows[idx], cols[idx]
            z = frame.depth_m[rows, cols].astype(np.float64)
            pts = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], 1)
            out.append(DetectedObject(pts.astype(np.float32),
                                      frame.color[rows, cols].astype(np.float32) / 255.0,
                                      int(cid), float(det["scores"][j]), frame.prefix, j))
            info["kept"] += 1
    info["frames_without_file"] = len(ds) - len(files)
    return out, list(ds.index), dict(info)


def _key(prefix: str) -> tuple[str, int]:
    parts = prefix.replace("\\", "/").split("/")
    return parts[-2], int(parts[-1])
