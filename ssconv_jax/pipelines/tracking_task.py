"""Category-level pose tracking (the 6-PACK protocol) with a one-stage CategoryPoseNet.

Per frame and tracked object, given the previous estimate (R, t, size):

1. crop: back-project the depth pixels (no mask) that fall inside the previous box, enlarged to
   a cube of ``enlarge`` x its longest side, centred at t and aligned with R;
2. normalise: q = R^T (p - t) / sigma, sigma = |size| (the box diagonal);
3. the tracking net predicts the relative pose and size (R_d, t_d, s_d) in those units;
4. compose: R <- R R_d, t <- t + sigma R t_d, size <- sigma s_d.

Training draws the "previous" estimate by perturbing the ground truth (rotation, translation,
per-axis size), crops around it exactly as at test time and supervises the relative pose.
Symmetric objects' ground truth is taken about its y axis as close as possible to the previous
estimate (:func:`closest_symmetric_rotation`), the label that keeps a track continuous.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from ssconv_jax.data.batching import choose_indices
from ssconv_jax.data.readers.nocs import NocsDataset, is_nocs_symmetric
from ssconv_jax.pipelines.category_task import compose_srt, decompose_srt
from ssconv_jax.pipelines.scaffold import StepBatches, collate_examples

__all__ = ["TrackingBatches", "TrackingSample", "box_crop", "closest_symmetric_rotation",
           "compose_relative", "crop_region_points", "frame_rng", "load_tracking_samples", "normalise",
           "track_crop", "track_dataset", "track_sequence", "tracking_example"]


def closest_symmetric_rotation(R_ref, R) -> np.ndarray:
    """R R_y(theta) (rotation about the object's y axis) closest to ``R_ref``: theta maximises
    trace(R_ref^T R R_y(theta)) = c (M00 + M22) + s (M20 - M02) + M11, M = R_ref^T R."""
    M = np.asarray(R_ref, np.float64).T @ np.asarray(R, np.float64)
    th = np.arctan2(M[2, 0] - M[0, 2], M[0, 0] + M[2, 2])
    c, s = np.cos(th), np.sin(th)
    Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.asarray(R, np.float64) @ Ry


def _cube_corners(R, t, half: float) -> np.ndarray:
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    return (signs * half) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)


def crop_region_points(depth_m, color, K, R, t, half: float, stride: int = 2):
    """Back-project the pixels of the image region that the cube (centre t, axes R, half side
    ``half`` metres) projects to, every ``stride``-th row and column (the network samples a few
    hundred points of them anyway). Returns (points (M, 3) float32, colors (M, 3) float32 in
    [0, 1]); cube corners behind the camera make the region the whole image."""
    H, W = depth_m.shape
    corners = _cube_corners(R, t, half)
    if np.all(corners[:, 2] > 1e-3):
        uv = corners[:, :2] / corners[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        x0, y0 = np.clip(np.floor(uv.min(0)).astype(int), 0, [W, H])
        x1, y1 = np.clip(np.ceil(uv.max(0)).astype(int) + 1, 0, [W, H])
    else:
        x0, y0, x1, y1 = 0, 0, W, H
    sub = depth_m[y0:y1:stride, x0:x1:stride]
    rows, cols = np.nonzero(sub > 0)
    z = sub[rows, cols]
    rows, cols = rows * stride + y0, cols * stride + x0
    K = np.asarray(K, np.float32)
    pts = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], 1)
    return pts.astype(np.float32), color[rows, cols].astype(np.float32) / 255.0


def box_crop(points, R, t, size, enlarge: float = 1.3):
    """Mask of ``points`` (M, 3) inside the cube centred at t, aligned with R, of side
    ``enlarge`` x max(size)."""
    q = (points - np.asarray(t, np.float32)) @ np.asarray(R, np.float32)
    return np.all(np.abs(q) <= np.float32(0.5 * enlarge * float(np.max(size))), axis=1)


def normalise(points, R, t, sigma):
    """q = R^T (p - t) / sigma, row form (M, 3)."""
    return ((np.asarray(points, np.float64) - t) @ np.asarray(R, np.float64) / sigma).astype(np.float32)


@dataclass
class TrackingSample:
    """An annotated instance with the depth around it (no mask): points (M, 3), colors (M, 3)
    of every pixel in the region of its box enlarged by ``margin``; R, t, size (metres) the
    ground truth (R not canonicalised); obj_id: the NOCS class id; symmetric."""

    points: np.ndarray
    colors: np.ndarray
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    symmetric: bool


def load_tracking_samples(root, subset: str, margin: float = 2.2, max_points: int = 6000,
                          min_pixels: int = 32, seed: int = 0, progress: bool = True):
    """:class:`TrackingSample` of every annotated instance with at least ``min_pixels`` visible
    pixels in a NOCS subset (our ``_gt.json``). Keeps at most ``max_points`` region pixels."""


    ds = NocsDataset(root, subset)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 13]))
    out = []
    for i in tqdm(range(len(ds)), desc=f"reading {subset}", disable=not progress, leave=False):
        frame = ds[i]
        if frame.gt is None:
            raise ValueError(f"dataset: {frame.prefix} has no _gt.json (tracking needs poses)")
        gt = frame.gt
        for k, inst_id in enumerate(gt.inst_ids):
            if int(np.sum((frame.mask == inst_id) & (frame.depth_m > 0))) < min_pixels:
                continue
            R, t, s = decompose_srt(gt.RTs[k])
            size = s * np.asarray(gt.scales[k])
            half = 0.5 * margin * float(np.max(size))
            pts, cols = crop_region_points(frame.depth_m, frame.color, frame.K, R, t, half)
            keep = box_crop(pts, R, t, size, margin)
            pts, cols = pts[keep], cols[keep]
            if len(pts) > max_points:
                idx = rng.choice(len(pts), max_points, replace=False)
                pts, cols = pts[idx], cols[idx]
            cid = int(gt.class_ids[k])
            out.append(TrackingSample(pts, cols, cid, R, t, size,
                                      is_nocs_symmetric(cid, bool(gt.handle_visible[k]))))
    return out


def _random_rotation(rng, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0.0, max_deg))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx


def tracking_example(sample: TrackingSample, rng, n_points: int, rot_deg: float, trans_m: float,
                     size_log: float, enlarge: float = 1.3) -> dict:
    """One training example: a perturbed previous estimate, the crop around it, normalised
    points and the relative-pose labels (R_d, t_d, s_d)."""
    R_prev = _random_rotation(rng, rot_deg) @ sample.R
    t_prev = sample.t + rng.uniform(-trans_m, trans_m, 3)
    size_prev = sample.size * np.exp(rng.uniform(-size_log, size_log, 3))
    sigma = float(np.linalg.norm(size_prev))
    keep = box_crop(sample.points, R_prev, t_prev, size_prev, enlarge)
    pts, cols = sample.points[keep], sample.colors[keep]
    if len(pts) == 0:  # the perturbed box misses every point: fall back to the full region
        pts, cols = sample.points, sample.colors
    idx, _ = choose_indices(len(pts), n_points, rng)
    R_gt = closest_symmetric_rotation(R_prev, sample.R) if sample.symmetric else sample.R
    return {"points": normalise(pts[idx], R_prev, t_prev, sigma), "rgb": cols[idx],
            "nocs": np.zeros((n_points, 3), np.float32), "obj_id": np.int32(sample.obj_id),
            "R": (R_prev.T @ R_gt).astype(np.float32),
            "t": (R_prev.T @ (sample.t - t_prev) / sigma).astype(np.float32),
            "size": (sample.size / sigma).astype(np.float32),
            "symmetric": np.bool_(sample.symmetric), "valid": np.bool_(True)}


class TrackingBatches(StepBatches):
    """:class:`~ssconv_jax.pipelines.scaffold.StepBatches` of :func:`tracking_example`.

    rot_deg / trans_m / size_log: the perturbation of the previous estimate (uniform angle about
    a random axis up to rot_deg, +-trans_m per axis, per-axis size factor exp(+-size_log));
    enlarge: the crop cube's side / the longest box side.
    """

    def __init__(self, samples, object_ids, batch_size: int, n_points: int, seed: int = 0,
                 rot_deg: float = 15.0, trans_m: float = 0.03, size_log: float = 0.15,
                 enlarge: float = 1.3):
        super().__init__(samples, object_ids, batch_size, functools.partial(
            tracking_example, n_points=n_points, rot_deg=rot_deg, trans_m=trans_m,
            size_log=size_log, enlarge=enlarge), seed)


def frame_rng(seed: int, frame: int) -> np.random.Generator:
    """The generator that draws a tracked object's points in frame ``frame`` of a sequence:
    SeedSequence([seed, 19, frame]), fresh for every object, so that an object's track does not
    depend on the other objects tracked beside it (``predict --init`` reproduces the
    evaluation's track of one object)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 19, int(frame)]))


def track_crop(depth_m, color, K, R, t, size, n_points: int, rng, enlarge: float = 1.3,
               min_points: int = 8, mask=None):
    """The tracking net's input for one object in a new frame, given its previous estimate
    (R (3, 3), t (3,) metres, size (3,) metres): the depth pixels inside the previous box
    enlarged to a cube of ``enlarge`` x its longest side (steps 1-2 of the module docstring),
    ``n_points`` of them drawn with ``rng``, normalised. ``depth_m`` (H, W) metres (0 = none),
    ``color`` (H, W, 3) uint8 or None (grey points); ``mask`` (H, W) bool, optional: only its
    pixels count (a user's segmentation). Returns (points (n, 3), rgb (n, 3)) or None when the
    crop holds fewer than ``min_points`` points (the caller keeps the estimate)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    if mask is not None:
        depth_m = np.where(mask, depth_m, 0).astype(depth_m.dtype)
    if color is None:  # no colour image: every point mid-grey
        color = np.full(depth_m.shape + (3,), 128, np.uint8)
    half = 0.5 * enlarge * float(np.max(size))
    pts, cols = crop_region_points(depth_m, color, K, R, t, half)
    keep = box_crop(pts, R, t, size, enlarge)
    if int(keep.sum()) < min_points:
        return None
    pts, cols = pts[keep], cols[keep]
    idx, _ = choose_indices(len(pts), n_points, rng)
    return normalise(pts[idx], R, t, float(np.linalg.norm(size))), cols[idx]


def compose_relative(R, t, size, Rd, td, sd):
    """The new estimate from the previous one (R, t, size; metres) and the net's relative pose
    (Rd, td, sd, in units of the previous box diagonal sigma = |size|), step 4 of the module
    docstring: (R Rd, t + sigma R td, sigma sd)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    Rd, td, sd = (np.asarray(a, np.float64) for a in (Rd, td, sd))
    sigma = float(np.linalg.norm(size))
    return R @ Rd, t + sigma * R @ td, sigma * sd


def track_sequence(predict, frames, object_ids, n_points: int, batch_size: int,
                   init_noise_m: float = 0.02, enlarge: float = 1.3, seed: int = 0,
                   min_points: int = 8) -> dict:
    """Track every instance annotated in the first frame of ``frames`` (a FrameSequence).

    ``predict(batch) -> dict(R, t, s)`` is the tracking net (relative pose, normalised units);
    all objects of a frame go through it as one batch of ``batch_size`` rows (padded, so it
    compiles once). The initial estimate is the first frame's ground truth with uniform
    +-``init_noise_m`` per translation axis (drawn with SeedSequence([seed, 17])). Each frame
    f >= 1 crops every object with :func:`track_crop` (its points drawn with
    :func:`frame_rng` (seed, f)); when a crop holds fewer than ``min_points`` points the
    estimate is kept. Returns {"tracks": [per-instance dict with class_id, pred_RTs (F-1, 4, 4),
    pred_scales, gt_RTs, gt_scales, handle_visible, present (F-1,) bool, init {pred_RT, gt_RT,
    gt_scales}: the first frame's estimate and truth, which only the 6-PACK protocol scores],
    "seconds": time of frames 1.. (crop + network + compose, excluding the first network call),
    "frames": F - 1}.
    """

    rng = np.random.default_rng(np.random.SeedSequence([seed, 17]))  # the initial noise
    first = frames[0]
    if first.gt is None:
        raise ValueError(f"frames: {first.prefix} has no _gt.json to initialise the tracks")
    gt0 = first.gt
    state = []
    for k, inst_id in enumerate(gt0.inst_ids):
        R, t, s = decompose_srt(gt0.RTs[k])
        state.append({"inst_id": int(inst_id), "class_id": int(gt0.class_ids[k]), "R": R,
                      "t": t + rng.uniform(-init_noise_m, init_noise_m, 3),
                      "size": s * np.asarray(gt0.scales[k]), "rows": []})
        st = state[-1]
        st["init"] = {"pred_RT": compose_srt(st["R"], st["t"], np.linalg.norm(st["size"])),
                      "gt_RT": np.asarray(gt0.RTs[k]), "gt_scales": np.asarray(gt0.scales[k])}
    if len(state) > batch_size:
        raise ValueError(f"batch_size: {batch_size} rows cannot hold the {len(state)} objects of "
                         f"{first.prefix}")
    seconds, n_calls = 0.0, 0
    for f in range(1, len(frames)):
        frame = frames[f]
        t0 = time.perf_counter()
        ex, which = [], []
        for j, st in enumerate(state):
            crop = track_crop(frame.depth_m, frame.color, frame.K, st["R"], st["t"], st["size"],
                              n_points, frame_rng(seed, f), enlarge, min_points)
            if crop is None:
                continue
            ex.append({"points": crop[0], "rgb": crop[1], "obj_id": np.int32(st["class_id"]),
                       "valid": np.bool_(True)})
            which.append(j)
        if ex:
            pad = batch_size - len(ex)
            ex += [dict(ex[0], valid=np.bool_(False)) for _ in range(pad)]
            out = predict(collate_examples(ex, object_ids))
            for row, j in enumerate(which):
                st = state[j]
                st["R"], st["t"], st["size"] = compose_relative(
                    st["R"], st["t"], st["size"], *(out[k][row] for k in ("R", "t", "s")))
        dt = time.perf_counter() - t0
        if n_calls or not ex:
            seconds += dt
        n_calls += bool(ex)
        gt = frame.gt
        for st in state:
            k = None if gt is None else next(
                (i for i, g in enumerate(gt.inst_ids) if int(g) == st["inst_id"]), None)
            if k is None:
                st["rows"].append(None)
                continue
            st["rows"].append((compose_srt(st["R"], st["t"], np.linalg.norm(st["size"])),
                               st["size"] / np.linalg.norm(st["size"]), np.asarray(gt.RTs[k]),
                               np.asarray(gt.scales[k]), bool(gt.handle_visible[k])))
    tracks = []
    for st in state:
        rows = [r for r in st["rows"] if r is not None]
        if not rows:
            continue
        tracks.append({"class_id": st["class_id"], "inst_id": st["inst_id"], "scene": first.scene,
                       "pred_RTs": np.stack([r[0] for r in rows]),
                       "pred_scales": np.stack([r[1] for r in rows]),
                       "gt_RTs": np.stack([r[2] for r in rows]),
                       "gt_scales": np.stack([r[3] for r in rows]),
                       "handle_visible": np.asarray([r[4] for r in rows]), "init": st["init"]})
    return {"tracks": tracks, "seconds": seconds, "frames": len(frames) - 1 - (1 if n_calls else 0)}


def track_dataset(predict, dataset, object_ids, n_points: int, batch_size: int, seed: int = 0,
                  progress: bool = True, **kw) -> dict:
    """:func:`track_sequence` over every scene of a NocsDataset. Returns {"tracks": [...],
    "fps": timed frames per second (all objects of a frame together), "objects_per_second",
    "frames"}."""

    tracks, seconds, frames, objects = [], 0.0, 0, 0
    for i, scene in enumerate(tqdm(dataset.scenes(), desc="tracking", disable=not progress,
                                   leave=False)):
        res = track_sequence(predict, dataset.sequence(scene), object_ids, n_points, batch_size,
                             seed=seed + i, **kw)
        tracks += res["tracks"]
        seconds += res["seconds"]
        frames += res["frames"]
        objects += res["frames"] * len(res["tracks"])
    return {"tracks": tracks, "fps": frames / max(seconds, 1e-9),
            "objects_per_second": objects / max(seconds, 1e-9), "frames": frames, "seconds": seconds}
