"""Category-level pose and size of every mask of a folder of RGB-D frames
(:mod:`ssconv_jax.data.io.frames`; a mask's ``<obj_id>`` is the NOCS class id), no ground truth
needed, in one compiled batch shape.

``predict_many_category(run, frames=DIR, out_dir=OUT)`` writes into ``out_dir``::

    poses.json                    {"summary", "rows": one per mask: frame, im_id, class_id,
                                  class_name, instance, mask, predicted, R, t_m, size_m (box
                                  extents, metres), n_points_in, n_points_dropped, time_s}
    predictions/results_frames_<folder>_<frame>.npz
                                  per image the NOCS result dict (the keys of NOCS's
                                  ``results_*.pkl``: pred_class_ids, pred_scores (1: the
                                  masks are given), pred_RTs = [s R | t] with s = |size|,
                                  pred_scales = size / s; gt_* empty: a frames folder has no
                                  ground truth), the form of ``evaluate``'s predictions
    viz_dir/<frame>.png           with ``viz_dir``: per image every estimate's box, axes and
                                  class (:func:`ssconv_jax.data.synth.overlay.overlay_box`)

The batches (one compiled shape, per-detection seeds) are
:func:`ssconv_jax.pipelines.batch_predict.predict_in_batches`.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.io.frames import FRAME_MASK, Detection, frame_detections
from ssconv_jax.data.readers.bop import read_image
from ssconv_jax.data.readers.nocs import NOCS_CLASSES
from ssconv_jax.data.readers.nocs_results import write_result_npz
from ssconv_jax.data.synth.overlay import overlay_box
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.pipelines.batch_predict import predict_in_batches
from ssconv_jax.pipelines.category_run import PREDICTIONS_DIR, load_category_model
from ssconv_jax.pipelines.category_task import MODEL_KEYS, compose_srt
from ssconv_jax.pipelines.driver import Report
from ssconv_jax.pipelines.scaffold import eval_apply, trained_objects

__all__ = ["POSES_FILE", "frame_results", "predict_category_detections", "predict_many_category",
           "write_box_overlays"]

POSES_FILE = "poses.json"
#: the split part of the result file names (``results_<split>_<scene>_<frame>.npz``)
FRAMES_SPLIT = "frames"


def class_name(class_id: int) -> str:
    """The NOCS name of a class id (``"class <id>"`` outside NOCS's six)."""
    return NOCS_CLASSES[class_id] if 0 < class_id < len(NOCS_CLASSES) else f"class {class_id}"


def _frame_name(d: Detection) -> str:
    """The digits of a detection's file names (``000042``), from its mask's name."""
    return FRAME_MASK.match(os.path.basename(d.mask_path))["frame"]


def predict_category_detections(model, variables, detections, *, batch_size: int = 16,
                                n_iter: int | None = None, seed: int = 0,
                                progress: bool = True) -> dict:
    """Pose and size of ``detections`` (:class:`~ssconv_jax.data.io.frames.Detection`, obj_id
    = class id) by the CategoryPoseNet of ``model`` (its config) with ``variables``,
    ``batch_size`` at a time in one fixed shape. Returns {"rows": one dict per detection (the
    module docstring's fields; a lost one has ``predicted`` False and no pose), "compilations":
    how many times the network's apply compiled during the call, "first_batch_s",
    "predict_s"}."""
    def fill(out, j):
        return {"R": out["R"][j].astype(np.float64), "t_m": out["t"][j].astype(np.float64),
                "size_m": out["s"][j].astype(np.float64)}

    return predict_in_batches(detections, [_row(d) for d in detections],
                              eval_apply(CategoryPoseNet, model, n_iter), variables, MODEL_KEYS,
                              ("R", "t", "s"), model.object_ids, model.encoder.n_points, fill,
                              batch_size=batch_size, seed=seed, progress=progress,
                              units_hint="depth_scale of camera.json?")


def _row(d: Detection) -> dict:
    return {"frame": _frame_name(d), "im_id": int(d.im_id), "class_id": int(d.obj_id),
            "class_name": class_name(int(d.obj_id)), "instance": int(d.gt_id),
            "mask": os.path.basename(d.mask_path), "predicted": False,
            "n_points_in": 0 if d.lost else int(len(d.points))}


def frame_results(detections, rows) -> dict[str, dict]:
    """{frame name: the NOCS result dict of its predicted rows} (module docstring), frames in
    the detections' order; a frame whose every mask was lost has empty pred_* arrays."""
    out: dict[str, dict] = {}
    for d, r in zip(detections, rows, strict=True):
        res = out.setdefault(r["frame"], {"image_path": d.rgb_path or os.path.dirname(d.mask_path),
                                          "items": []})
        if r["predicted"]:
            res["items"].append(r)
    results = {}
    for frame, res in out.items():
        items = res["items"]
        sizes = np.asarray([r["size_m"] for r in items], np.float64).reshape(-1, 3)
        diag = np.linalg.norm(sizes, axis=-1)
        RTs = (compose_srt(np.stack([r["R"] for r in items]), np.stack([r["t_m"] for r in items]),
                           diag) if items else np.zeros((0, 4, 4)))
        results[frame] = {
            "image_path": np.asarray(res["image_path"]),
            "gt_class_ids": np.zeros(0, np.int64), "gt_RTs": np.zeros((0, 4, 4)),
            "gt_scales": np.zeros((0, 3)), "gt_handle_visibility": np.zeros(0, np.int64),
            "pred_class_ids": np.asarray([r["class_id"] for r in items], np.int64),
            "pred_scores": np.ones(len(items)), "pred_RTs": RTs,
            "pred_scales": sizes / np.maximum(diag, 1e-12)[:, None]}
    return results


def write_box_overlays(viz_dir, detections, rows, progress: bool = True) -> list[Path]:
    """One PNG per frame, ``<frame>.png``, with every estimate's box, axes and class name drawn
    on its colour image (a grey canvas without one). Returns the written paths."""
    viz_dir = Path(viz_dir)
    viz_dir.mkdir(parents=True, exist_ok=True)
    frames: dict[str, list[int]] = {}
    for i, r in enumerate(rows):
        frames.setdefault(r["frame"], []).append(i)
    written = []
    for frame, ids in tqdm(frames.items(), desc="overlays", unit="image", disable=not progress,
                           leave=False):
        first = detections[ids[0]]
        image = (read_image(first.rgb_path, "rgb") if first.rgb_path is not None
                 else np.full(first.image_size + (3,), 128, np.uint8))
        for i in ids:
            r = rows[i]
            if r["predicted"]:
                image = overlay_box(image, r["R"], r["t_m"], r["size_m"], detections[i].K,
                                    label=r["class_name"])
        path = viz_dir / f"{frame}.png"
        Image.fromarray(image).save(path)
        written.append(path)
    return written


def predict_many_category(run_dir, *, dataset=None, split: str | None = None, frames=None,
                          out_dir, objects=None, batch_size: int = 16, n_iter: int | None = None,
                          which: str = "best", viz_dir=None, models=None, progress: bool = True,
                          overwrite: bool = False, seed: int = 0) -> Report:
    """Pose and size of every mask of the frames folder ``frames`` (module docstring), written
    into ``out_dir``; ``run_dir`` is a category run folder (or its exported file). ``objects``:
    the classes to pose (default: every class the run knows; masks of other classes are
    skipped and counted). Files already there are replaced only with ``overwrite`` (else
    FileExistsError before anything runs). ``dataset`` / ``split`` / ``models`` are the
    instance task's (a NOCS split is scored by ``evaluate``; boxes need no mesh): ValueError.
    Returns a Report (text: counts, files, timing; summary; result: rows)."""
    for name, value, why in (("dataset", dataset, "a NOCS split is posed and scored by "
                                                  "`ssconv-jax evaluate`; give frames"),
                             ("split", split, "a frames folder has no splits"),
                             ("models", models, "category overlays draw boxes, no mesh")):
        if value is not None:
            raise ValueError(f"{name}: not used by a category run ({why})")
    if frames is None:
        raise ValueError("frames: give the folder of RGB-D frames and masks")
    model, variables, _ = load_category_model(run_dir, which)
    want = trained_objects(objects, model.object_ids, run_dir)
    out_dir = Path(out_dir)
    existing = [p for p in (out_dir / POSES_FILE, out_dir / PREDICTIONS_DIR) if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} exists; pass overwrite=True (--overwrite) or another "
                              "out_dir (--out)")
    t0 = time.perf_counter()
    found = frame_detections(frames)
    dets = [d for d in found if d.obj_id in want]
    skipped = sorted({d.obj_id for d in found} - set(want))
    if not dets:
        raise ValueError(f"frames: no mask of the classes {list(want)} in {frames} (masks "
                         f"mask/<frame>_<class_id>.png; found classes {skipped})")
    res = predict_category_detections(model, variables, dets, batch_size=batch_size,
                                      n_iter=n_iter, seed=seed, progress=progress)
    rows = res["rows"]
    out_dir.mkdir(parents=True, exist_ok=True)
    pred_dir = out_dir / PREDICTIONS_DIR
    if pred_dir.exists():  # overwrite: an earlier call's files go whole
        for old in pred_dir.glob("results_*.npz"):
            old.unlink()
    folder = re.sub(r"[^\w.-]", "_", Path(frames).resolve().name)
    for frame, result in frame_results(dets, rows).items():
        write_result_npz(pred_dir / f"results_{FRAMES_SPLIT}_{folder}_{frame}.npz", result)
    n_lost = sum(not r["predicted"] for r in rows)
    summary = {"source": os.fspath(frames), "n_objects": len(rows),
               "n_images": len({r["frame"] for r in rows}), "n_lost": n_lost,
               "n_skipped": len(found) - len(dets), "skipped_classes": skipped,
               "batch_size": int(batch_size), "compilations": res["compilations"],
               "first_batch_s": res["first_batch_s"], "predict_s": res["predict_s"],
               "predictions": os.fspath(pred_dir), "checkpoint": os.fspath(run_dir)}
    overlays = []
    if viz_dir is not None:
        overlays = write_box_overlays(viz_dir, dets, rows, progress)
        summary["overlays"] = os.fspath(viz_dir)
    summary["wall_s"] = time.perf_counter() - t0
    write_json(out_dir / POSES_FILE, {"summary": summary, "rows": rows}, indent=1)
    lost = f" ({n_lost} lost: no valid depth under the mask)" if n_lost else ""
    skip = (f"; skipped {summary['n_skipped']} masks of classes {skipped} the run does not know"
            if skipped else "")
    lines = [f"posed {len(rows) - n_lost} of {len(rows)} objects in {summary['n_images']} images"
             f"{lost}{skip}: {res['predict_s']:.1f} s in batches of {batch_size} (first batch "
             f"incl. compilation {res['first_batch_s'] or 0:.1f} s; {res['compilations']} "
             "compilation(s))",
             f"NOCS result dicts: {pred_dir}", f"poses: {out_dir / POSES_FILE}"]
    if viz_dir is not None:
        lines.append(f"overlays: {len(overlays)} images in {viz_dir}")
    return Report("\n".join(lines), summary, rows)
