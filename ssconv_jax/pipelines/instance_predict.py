"""Instance-level pose of many segmented objects: a BOP split or a folder of RGB-D frames with
masks (:mod:`ssconv_jax.data.io.frames`), no ground truth needed, in one compiled batch shape.

``predict_many_instance(run, dataset=..., split=...)`` / ``(run, frames=DIR)`` writes into
``out_dir``::

    <method>_<dataset>-<split>.csv   BOP results file (bop_toolkit's name rule:
                                     :func:`~ssconv_jax.metrics.instance_eval.bop_csv_name`;
                                     frames: dataset = the folder's name, split "frames")
    poses.json                       {"summary", "rows": one per detection: scene_id, im_id,
                                     obj_id, gt_id, predicted, R, t_m, R1, t1_m, n_points_in,
                                     n_points_dropped, time_s, [R_gt, t_gt_m], and with ICP
                                     (the run's ``refine``): R_net, t_net_m (the pose
                                     before ICP: the network's, or with the run's ``views``
                                     their consensus) and icp_accepted}
    viz_dir/<scene>_<im>.png         with ``viz_dir``: per image, every object drawn
                                     (:func:`ssconv_jax.data.synth.overlay.overlay_pose`)

The batches (one compiled shape, per-detection seeds) are
:func:`ssconv_jax.pipelines.batch_predict.predict_in_batches`.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.batching import choose_indices
from ssconv_jax.data.io.frames import Detection, frame_detections
from ssconv_jax.data.readers.bop import BopDataset, dataset_name, read_image
from ssconv_jax.data.sample import EmptySampleError
from ssconv_jax.data.synth.overlay import overlay_pose, read_mesh_m
from ssconv_jax.metrics.instance_eval import bop_csv_name
from ssconv_jax.metrics.pose import write_bop_csv
from ssconv_jax.pipelines.batch_predict import detection_batch, predict_in_batches
from ssconv_jax.pipelines.driver import Report
from ssconv_jax.pipelines.instance_run import (
    BOP_METHOD,
    load_instance_model,
    run_refinement,
    run_views,
)
from ssconv_jax.pipelines.instance_task import MODEL_KEYS, instance_apply
from ssconv_jax.pipelines.pose_refine import IcpRefine, refiner
from ssconv_jax.pipelines.pose_views import ViewConsensus
from ssconv_jax.pipelines.scaffold import trained_objects

__all__ = ["POSES_FILE", "bop_detections", "predict_detections", "predict_many_instance",
           "write_overlays"]

POSES_FILE = "poses.json"
#: the split name of a frames folder in the BOP file name (``<method>_<folder>-frames.csv``)
FRAMES_SPLIT = "frames"


def bop_detections(root, split: str, objects=None, mask: str = "visib",
                   progress: bool = True) -> list[Detection]:
    """The annotated objects of a BOP split as Detections: object ids and masks from
    ``scene_gt.json`` / ``mask_visib`` (or ``mask``); the ground-truth pose is kept for the
    overlays and the JSON only. A mask that selects no valid depth is a lost Detection."""
    ds = BopDataset(root, split, obj_ids=objects, mask=mask)
    out = []
    for i in tqdm(range(len(ds)), desc=f"reading {split}", unit="object", disable=not progress,
                  leave=False):
        a = ds.index[i]
        K, _ = ds.camera(a.scene_id, a.im_id)
        rgb_path = ds.image_paths(a.scene_id, a.im_id)["rgb"]
        try:
            s = ds[i]
            points, rgb = s.points, s.rgb
        except EmptySampleError:
            points = rgb = None
        out.append(Detection(a.scene_id, a.im_id, a.obj_id, a.gt_id, points, rgb, np.asarray(K),
                             None, rgb_path, ds.mask_path(a.scene_id, a.im_id, a.gt_id),
                             np.asarray(a.R), np.asarray(a.t)))
    return out


def predict_detections(config, variables, detections, *, batch_size: int = 16,
                       n_iter: int | None = None, seed: int = 0, progress: bool = True,
                       views: ViewConsensus | None = None) -> dict:
    """Poses of ``detections`` by the network of ``config`` (an InstanceRunConfig) with
    ``variables``, ``batch_size`` at a time in one fixed shape (with ``views``: the view
    consensus of :mod:`ssconv_jax.pipelines.pose_views`). Returns {"rows": one dict per
    detection (module docstring; a lost one has ``predicted`` False and no pose), "compilations":
    how many times the network's apply compiled during the call, "first_batch_s",
    "predict_s"}."""
    model = config.model

    def fill(out, j):
        return {"R": out["R"][j], "t_m": out["t"][j], "R1": out["R1"][j], "t1_m": out["t1"][j]}

    return predict_in_batches(detections, [_row(d) for d in detections],
                              instance_apply(model, n_iter, views),
                              variables, MODEL_KEYS, ("R", "t", "R1", "t1"), model.object_ids,
                              model.encoder.n_points, fill, batch_size=batch_size, seed=seed,
                              progress=progress, units_hint="clouds in millimetres? depth_scale?")


def refine_rows(refine: IcpRefine, detections, rows, models_dir, n_points: int, *,
                batch_size: int = 16, seed: int = 0) -> int:
    """ICP of the predicted rows' poses (``R``, ``t_m``, replaced in place; the network's kept as
    ``R_net``, ``t_net_m``; ``icp_accepted``) against the vertices of ``models_dir``'s meshes
    (obj_<id:06d>.ply, mm). Each detection's points are the ones the network saw (the same
    per-detection seeds); each object's model points are drawn once (SeedSequence([seed, id])).
    Returns how many refinements were kept (the rest turned too far and were undone)."""
    todo = [i for i, r in enumerate(rows) if r["predicted"]]
    models = {}
    for oid in sorted({rows[i]["obj_id"] for i in todo}):
        path = os.path.join(models_dir, f"obj_{oid:06d}.ply")
        if not os.path.isfile(path):
            raise ValueError(f"models: {path} is missing (ICP needs the mesh of object {oid}; "
                             "give --models, or --refine none)")
        v = read_mesh_m(path)[0].astype(np.float32)
        idx, _ = choose_indices(len(v), refine.model_points,
                                np.random.default_rng(np.random.SeedSequence([seed, oid])))
        models[oid] = v[idx]
    icp, kept = refiner(refine), 0
    for start in range(0, len(todo), batch_size):
        ids = todo[start:start + batch_size]
        batch = detection_batch([detections[i] for i in ids], np.zeros(len(ids), np.int32), ids,
                                n_points, batch_size, seed)
        pad = [ids[0]] * (batch_size - len(ids))
        model = np.stack([models[rows[i]["obj_id"]] for i in ids + pad])
        R0 = np.stack([rows[i]["R"] for i in ids + pad]).astype(np.float32)
        t0 = np.stack([rows[i]["t_m"] for i in ids + pad]).astype(np.float32)
        R, t, _, ok = (np.asarray(a) for a in icp(batch["points"], batch["valid_points"], model,
                                                  np.ones(model.shape[:2], bool), R0, t0))
        for j, i in enumerate(ids):
            rows[i].update(R_net=rows[i]["R"], t_net_m=rows[i]["t_m"], R=R[j], t_m=t[j],
                           icp_accepted=bool(ok[j]))
            kept += bool(ok[j])
    return kept


def _row(d: Detection) -> dict:
    row = {"scene_id": int(d.scene_id), "im_id": int(d.im_id), "obj_id": int(d.obj_id),
           "gt_id": int(d.gt_id), "predicted": False,
           "n_points_in": 0 if d.lost else int(len(d.points))}
    if d.R_gt is not None:
        row.update(R_gt=np.asarray(d.R_gt), t_gt_m=np.asarray(d.t_gt))
    return row


def write_overlays(viz_dir, detections, rows, models_dir, progress: bool = True) -> list[Path]:
    """One PNG per image, ``<scene:06d>_<im:06d>.png``, with every predicted object of it drawn
    (estimate shaded, its axes, the ground-truth outline where known) with the meshes
    ``models_dir/obj_<id:06d>.ply`` (mm). Returns the written paths."""
    viz_dir = Path(viz_dir)
    viz_dir.mkdir(parents=True, exist_ok=True)
    meshes: dict[int, tuple] = {}
    images: dict[tuple[int, int], list[int]] = {}
    for i, d in enumerate(detections):
        images.setdefault((d.scene_id, d.im_id), []).append(i)
    written = []
    for (scene_id, im_id), ids in tqdm(sorted(images.items()), desc="overlays", unit="image",
                                       disable=not progress, leave=False):
        first = detections[ids[0]]
        if first.rgb_path is not None:
            image = read_image(first.rgb_path, "rgb")
        else:  # no colour image (frames without rgb/): a grey canvas of the frame's size
            h, w = first.image_size
            image = np.full((h, w, 3), 128, np.uint8)
        for i in ids:
            d, r = detections[i], rows[i]
            if not r["predicted"]:
                continue
            if d.obj_id not in meshes:
                meshes[d.obj_id] = read_mesh_m(os.path.join(models_dir, f"obj_{d.obj_id:06d}.ply"))
            image, _ = overlay_pose(image, meshes[d.obj_id], r["R"], r["t_m"], d.K, d.R_gt, d.t_gt)
        path = viz_dir / f"{scene_id:06d}_{im_id:06d}.png"
        Image.fromarray(image).save(path)
        written.append(path)
    return written


def predict_many_instance(run_dir, *, dataset=None, split: str | None = None, frames=None,
                          out_dir, objects=None, batch_size: int = 16, n_iter: int | None = None,
                          which: str = "best", viz_dir=None, models=None, progress: bool = True,
                          overwrite: bool = False, method: str = BOP_METHOD,
                          refine: bool | None = None, views: bool | None = None) -> Report:
    """Poses of every object of a BOP split (``dataset`` root + ``split``, default the run's
    test split) or of a frames folder (``frames``), written into ``out_dir`` (module docstring);
    ``run_dir`` is a run folder or its exported file. Files already there are replaced only with
    ``overwrite`` (else FileExistsError before anything runs). ``viz_dir``: overlay PNGs, drawn
    with the meshes of ``models`` (a BOP ``models/`` folder; default: the dataset's, else the
    run's dataset's). ``refine``: ICP of the network's poses against those meshes (None: as the
    run's config says; True / False: on / off; see
    :func:`~ssconv_jax.pipelines.instance_run.run_refinement`); ``views`` likewise for the view
    consensus (:func:`~ssconv_jax.pipelines.instance_run.run_views`). Returns a Report (text: counts,
    files, timing; summary; result: rows)."""
    if (dataset is None) == (frames is None):
        raise ValueError("give dataset (a BOP root, with split) or frames (a folder), not both")
    _, variables, config = load_instance_model(run_dir, which)
    want = trained_objects(objects, config.model.object_ids, run_dir)
    if frames is not None:
        name, split = Path(frames).name, FRAMES_SPLIT
    else:
        split = split or config.test_split
        name = dataset_name(dataset)
    out_dir = Path(out_dir)
    csv_name = bop_csv_name(method, name, split)
    existing = [out_dir / f for f in (csv_name, POSES_FILE) if (out_dir / f).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} exists; pass overwrite=True (--overwrite) or another "
                              "out_dir (--out)")
    icp, consensus = run_refinement(config, refine), run_views(config, views)
    models_dir = _models_dir(models, dataset, config) if viz_dir is not None or icp else None
    t0 = time.perf_counter()
    dets = (frame_detections(frames, want) if frames is not None
            else bop_detections(dataset, split, want, config.mask, progress))
    if not dets:
        raise ValueError(f"{'frames' if frames is not None else 'dataset'}: no object of "
                         f"{list(want)} to pose in {frames or dataset}")
    res = predict_detections(config, variables, dets, batch_size=batch_size, n_iter=n_iter,
                             progress=progress, views=consensus)
    rows = res["rows"]
    kept = (refine_rows(icp, dets, rows, models_dir, config.model.encoder.n_points,
                        batch_size=batch_size) if icp else None)
    out_dir.mkdir(parents=True, exist_ok=True)
    per_image: dict[tuple, float] = {}
    for r in rows:
        if r["predicted"]:
            key = (r["scene_id"], r["im_id"])
            per_image[key] = per_image.get(key, 0.0) + r["time_s"]
    # lost detections get no line: BOP counts a missing estimate as wrong
    write_bop_csv(out_dir / csv_name, [
        {"scene_id": r["scene_id"], "im_id": r["im_id"], "obj_id": r["obj_id"], "score": 1.0,
         "R": r["R"], "t": r["t_m"], "time": per_image[(r["scene_id"], r["im_id"])]}
        for r in rows if r["predicted"]])
    n_lost = sum(not r["predicted"] for r in rows)
    summary = {"source": os.fspath(frames or dataset), "split": split, "n_objects": len(rows),
               "n_images": len({(r["scene_id"], r["im_id"]) for r in rows}), "n_lost": n_lost,
               "batch_size": int(batch_size), "compilations": res["compilations"],
               "first_batch_s": res["first_batch_s"], "predict_s": res["predict_s"],
               "bop_csv": os.fspath(out_dir / csv_name), "checkpoint": os.fspath(run_dir),
               "refine": icp.to_dict() if icp else None, "icp_accepted": kept,
               "views": consensus.to_dict() if consensus else None}
    overlays = []
    if viz_dir is not None:
        overlays = write_overlays(viz_dir, dets, rows, models_dir, progress)
        summary["overlays"] = os.fspath(viz_dir)
    summary["wall_s"] = time.perf_counter() - t0
    write_json(out_dir / POSES_FILE, {"summary": summary, "rows": rows}, indent=1)
    lost = f" ({n_lost} lost: no valid depth under the mask, not in the CSV)" if n_lost else ""
    lines = [f"posed {len(rows) - n_lost} of {len(rows)} objects in {summary['n_images']} images"
             f"{lost}: {res['predict_s']:.1f} s in batches of {batch_size} (first batch incl. "
             f"compilation {res['first_batch_s'] or 0:.1f} s; {res['compilations']} compilation(s))",
             f"BOP results file: {out_dir / csv_name}", f"poses: {out_dir / POSES_FILE}"]
    if icp:
        lines.append(f"poses refined by ICP against {models_dir}: {kept} of "
                     f"{len(rows) - n_lost} kept (the rest turned more than "
                     f"{icp.max_rotation_deg:g} deg and were undone); the network's poses are "
                     "R_net / t_net_m in poses.json")
    if viz_dir is not None:
        lines.append(f"overlays: {len(overlays)} images in {viz_dir}")
    return Report("\n".join(lines), summary, rows)


def _models_dir(models, dataset, config) -> str:
    """Where the meshes (overlays, ICP) are: ``models``, else ``<dataset>/models``, else the
    run's dataset's; ValueError naming --models when there is none."""
    if models is not None:
        if not os.path.isdir(models):
            raise ValueError(f"models: {models} is not a folder")
        return os.fspath(models)
    for root in (dataset, config.dataset):
        if root is not None and os.path.isdir(os.path.join(root, "models")):
            return os.path.join(root, "models")
    raise ValueError("models: overlays and ICP (the run's refine) need the object meshes "
                     "(obj_<id:06d>.ply in mm) and neither the data nor the run's dataset has a "
                     "models/ folder; give it (--models), or --refine none")
