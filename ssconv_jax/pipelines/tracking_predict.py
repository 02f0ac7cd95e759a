"""Track one object through a user's RGB-D sequence (a frames folder,
:mod:`ssconv_jax.data.io.frames`) from its pose in the first frame, with a tracking run.

The initial pose file (``predict --init pose.json``)::

    {"R": [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]],  # model-to-camera rotation
     "t_m": [x, y, z],                    # box centre, camera frame, metres (or t_mm / the BOP
                                          # keys cam_R_m2c, cam_t_m2c in mm, as pose JSONs)
     "size_m": [w, h, d],                 # box extents along the object's x, y, z axes, metres
     "class_id": 6,                       # NOCS class id; optional when the run has one class
     "instance": 0}                       # optional: which mask/<frame>_<class_id>_<k>.png

It is the pose at the first frame (in number order); the tracking starts at the second. Each
later frame is cropped around the previous estimate by the evaluation's own rule
(:func:`~ssconv_jax.pipelines.tracking_task.track_crop`: the depth pixels inside the previous
box enlarged by the run's ``enlarge``; with a mask ``mask/<frame>_<class_id>[_<k>].png`` for
that frame, only the mask's pixels), the network predicts the relative pose and size and the
estimate is composed (:func:`~ssconv_jax.pipelines.tracking_task.compose_relative`); a crop
with too few points keeps the estimate. Points of frame f are drawn with
:func:`~ssconv_jax.pipelines.tracking_task.frame_rng` (seed, f), and the network runs in the
evaluation's batch shape (``track_batch`` rows, padded), so a sequence tracked here from the
evaluation's initial estimate gives the evaluation's poses.

``track_frames_folder(run, frames=DIR, init=pose.json, out_dir=OUT)`` writes ``OUT/track.json``
({"summary", "frames": per frame: frame, im_id, status ("init" | "tracked" | "kept"), masked,
R, t_m, size_m, time_s}) and, with ``viz_dir``, ``viz_dir/<frame>.png`` (the box, axes and class
on the colour image, :func:`ssconv_jax.data.synth.overlay.overlay_box`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.io.frames import read_frames_folder
from ssconv_jax.data.io.inputs import read_mask, read_pose_json
from ssconv_jax.data.sample import check_frame_sizes, read_png
from ssconv_jax.data.synth.overlay import overlay_box
from ssconv_jax.pipelines.category_predict import class_name
from ssconv_jax.pipelines.category_task import make_category_predictor
from ssconv_jax.pipelines.driver import Report
from ssconv_jax.pipelines.scaffold import collate_examples
from ssconv_jax.pipelines.tracking_run import load_tracking_model
from ssconv_jax.pipelines.tracking_task import compose_relative, frame_rng, track_crop

__all__ = ["TRACK_FILE", "read_init_pose", "track_frames", "track_frames_folder"]

TRACK_FILE = "track.json"
#: how far from a rotation the initial R may be (max |R^T R - I|; JSON rounding), and how
#: much a crop must hold to update the estimate (the evaluation's default)
ROTATION_TOL = 1e-3
MIN_POINTS = 8


def read_init_pose(path, object_ids) -> dict:
    """The initial pose file (module docstring) as {"R" (3, 3), "t" (3,) metres, "size" (3,)
    metres, "class_id", "instance"}; R is projected onto the nearest rotation. The class must
    be one of the run's ``object_ids`` (it may be left out when there is one).
    DatasetFormatError naming the file and the key."""
    path = os.fspath(path)
    doc = read_pose_json(path)
    R = doc["R"]
    if np.max(np.abs(R.T @ R - np.eye(3))) > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise DatasetFormatError(path, "R: not a rotation matrix (orthonormal, det +1)")
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    if "size_m" not in doc:
        raise DatasetFormatError(path, "size_m: the box extents [w, h, d] in metres are missing")
    try:
        size = np.asarray(doc["size_m"], np.float64)
    except (TypeError, ValueError):
        raise DatasetFormatError(path, "size_m: not a list of numbers") from None
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise DatasetFormatError(path, f"size_m: expected 3 positive numbers (metres), got "
                                       f"{doc['size_m']!r}")
    known = tuple(int(o) for o in object_ids)
    cid = doc.get("class_id")
    if cid is None:
        if len(known) != 1:
            raise DatasetFormatError(path, f"class_id: missing; the run tracks the classes {known}")
        cid = known[0]
    if isinstance(cid, bool) or not isinstance(cid, int) or cid not in known:
        raise DatasetFormatError(path, f"class_id: {cid!r} is not a class of the run {known}")
    inst = doc.get("instance", 0)
    if isinstance(inst, bool) or not isinstance(inst, int) or inst < 0:
        raise DatasetFormatError(path, f"instance: expected an integer >= 0, got {inst!r}")
    return {"R": R, "t": doc["t"], "size": size, "class_id": cid, "instance": inst}


def track_frames(predict, layout, init: dict, object_ids, n_points: int, batch_size: int,
                 enlarge: float = 1.3, seed: int = 0, min_points: int = MIN_POINTS,
                 progress: bool = True) -> dict:
    """Track ``init``'s object (:func:`read_init_pose`) through ``layout`` (a
    :class:`~ssconv_jax.data.io.frames.FramesFolder`), the network ``predict(batch) ->
    dict(R, t, s)`` called on ``batch_size`` rows (one object, padded). Returns {"rows": per
    frame (module docstring), "seconds": time of frames 2.. (crop + network + compose; the
    first network call compiles), "timed_frames"}."""
    R, t, size = init["R"], init["t"], init["size"]
    key = (init["class_id"], init["instance"])
    scale_m = np.float32(layout.depth_scale * 1e-3)  # metres per depth unit
    first = layout.frames[0]
    rows = [_row(first, "init", first.masks.get(key) is not None, R, t, size, 0.0)]
    seconds, timed, calls = 0.0, 0, 0
    for f in tqdm(range(1, len(layout.frames)), desc="tracking", unit="frame",
                  disable=not progress):
        fp = layout.frames[f]
        depth, color, mask = _read_frame(fp, key, layout.size)
        depth_m = depth.astype(np.float32) * scale_m
        t0 = time.perf_counter()
        crop = track_crop(depth_m, color, layout.K, R, t, size, n_points, frame_rng(seed, f),
                          enlarge, min_points, mask)
        if crop is not None:
            ex = {"points": crop[0], "rgb": crop[1], "obj_id": np.int32(init["class_id"]),
                  "valid": np.bool_(True)}
            pad = [dict(ex, valid=np.bool_(False)) for _ in range(batch_size - 1)]
            out = predict(collate_examples([ex, *pad], object_ids))
            R, t, size = compose_relative(R, t, size, out["R"][0], out["t"][0], out["s"][0])
        dt = time.perf_counter() - t0
        if calls or crop is None:  # the first network call compiles: not timed
            seconds, timed = seconds + dt, timed + 1
        calls += crop is not None
        rows.append(_row(fp, "tracked" if crop is not None else "kept", mask is not None, R, t,
                         size, dt))
    return {"rows": rows, "seconds": seconds, "timed_frames": timed}


def _row(fp, status: str, masked: bool, R, t, size, dt: float) -> dict:
    return {"frame": fp.name, "im_id": fp.im_id, "status": status, "masked": bool(masked),
            "R": np.asarray(R, np.float64), "t_m": np.asarray(t, np.float64),
            "size_m": np.asarray(size, np.float64), "time_s": dt}


def _read_frame(fp, key, size):
    """(depth (H, W) uint16, colour (H, W, 3) uint8 or None, mask (H, W) bool or None) of one
    frame; sizes checked against each other and camera.json's (height, width)."""
    depth = read_png(fp.depth, "depth")
    color = read_png(fp.rgb, "rgb") if fp.rgb is not None else None
    mask_path = fp.masks.get(key)
    mask = read_mask(mask_path) if mask_path is not None else None
    if all(isinstance(v, int) for v in size) and tuple(size) != depth.shape:
        raise DatasetFormatError(fp.depth, f"depth image size {depth.shape} differs from "
                                           f"camera.json's (height, width) {tuple(size)}")
    sizes = {"depth": (fp.depth, depth.shape)}
    if color is not None:
        sizes["rgb"] = (fp.rgb, color.shape[:2])
    if mask is not None:
        sizes["mask"] = (mask_path, mask.shape)
    check_frame_sizes(sizes)
    return depth, color, mask


def _write_overlays(viz_dir, layout, rows, class_id: int, progress: bool) -> int:
    viz_dir = Path(viz_dir)
    viz_dir.mkdir(parents=True, exist_ok=True)
    label = class_name(class_id)
    for fp, r in tqdm(list(zip(layout.frames, rows, strict=True)), desc="overlays", unit="image",
                      disable=not progress, leave=False):
        if fp.rgb is not None:
            image = read_png(fp.rgb, "rgb")
        else:  # no colour image: a grey canvas of the depth image's size
            image = np.full(read_png(fp.depth, "depth").shape + (3,), 128, np.uint8)
        image = overlay_box(image, r["R"], r["t_m"], r["size_m"], layout.K, label=label)
        Image.fromarray(image).save(viz_dir / f"{fp.name}.png")
    return len(rows)


def track_frames_folder(run_dir, *, frames, init, out_dir, which: str = "latest", viz_dir=None,
                        progress: bool = True, overwrite: bool = False, seed: int = 0) -> Report:
    """Track the object of the initial pose file ``init`` through the frames folder ``frames``
    with the tracking run ``run_dir`` (a run folder or its exported file); writes
    ``out_dir/track.json`` and, with ``viz_dir``, overlays (module docstring). A track.json
    already there is replaced only with ``overwrite`` (else FileExistsError before anything
    runs). Returns a Report (text: frames, FPS, files; summary; result: the rows)."""
    model, variables, config = load_tracking_model(run_dir, which)
    out_dir = Path(out_dir)
    if (out_dir / TRACK_FILE).exists() and not overwrite:
        raise FileExistsError(f"{out_dir / TRACK_FILE} exists; pass overwrite=True (--overwrite) "
                              "or another out_dir (--out)")
    start = read_init_pose(init, model.object_ids)
    layout = read_frames_folder(frames)
    if len(layout.frames) < 2:
        raise ValueError(f"frames: {frames} holds {len(layout.frames)} frame; tracking needs the "
                         "initial frame and at least one more")
    t0 = time.perf_counter()
    predict = make_category_predictor(model, variables)
    res = track_frames(predict, layout, start, model.object_ids, model.encoder.n_points,
                       config.track_batch, config.enlarge, seed, progress=progress)
    rows = res["rows"]
    fps = res["timed_frames"] / res["seconds"] if res["timed_frames"] and res["seconds"] > 0 else None
    kept = sum(r["status"] == "kept" for r in rows)
    summary = {"source": os.fspath(frames), "init": os.fspath(init),
               "class_id": start["class_id"], "class_name": class_name(start["class_id"]),
               "instance": start["instance"], "n_frames": len(rows), "n_kept": kept,
               "n_masked": sum(r["masked"] for r in rows[1:]), "fps": fps,
               "timed_frames": res["timed_frames"], "enlarge": config.enlarge,
               "checkpoint": os.fspath(run_dir)}
    if viz_dir is not None:
        _write_overlays(viz_dir, layout, rows, start["class_id"], progress)
        summary["overlays"] = os.fspath(viz_dir)
    summary["wall_s"] = time.perf_counter() - t0
    write_json(out_dir / TRACK_FILE, {"summary": summary, "frames": rows}, indent=1)
    speed = (f"{fps:.1f} frames/s (crop + network + compose; the first network call, which "
             "compiles, not timed)" if fps is not None else "no timed frame (the first network "
                                                            "call compiles)")
    lines = [f"tracked a {summary['class_name']} through {len(rows) - 1} frames after the initial "
             f"one ({kept} kept the previous estimate: too few points in the crop; "
             f"{summary['n_masked']} with a mask): {speed}", f"poses: {out_dir / TRACK_FILE}"]
    if viz_dir is not None:
        lines.append(f"overlays: {len(rows)} images in {viz_dir}")
    return Report("\n".join(lines), summary, rows)
