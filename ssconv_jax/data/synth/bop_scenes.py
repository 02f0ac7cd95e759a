"""Synthetic RGB-D frames of the procedural objects (or of a user's own BOP models), written in
the BOP (LineMOD) layout.

One scene folder per object (as in BOP ``lm``): scene ``obj_id`` of a split holds the frames
annotated with that object; other library objects and random boxes/cylinders appear as
unannotated distractors and occluders in front of a textured background plane.

Every frame draws its randomness from ``SeedSequence([seed, split, obj_id, im_id])``, so a dataset
is reproducible per seed, independent of the number of worker processes, and the train and test
splits never share a stream (their poses are different draws).
"""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
from tqdm import tqdm

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.synth import render as rd
from ssconv_jax.data.synth.meshes import (
    SYNTH_OBJECT_IDS,
    get_object,
    object_library,
    write_models,
)
from ssconv_jax.data.synth.poses import random_rotation, sample_pose
from ssconv_jax.data.synth.scene_parts import check_same_camera, lerp_weights, random_primitive, save_png
from ssconv_jax.data.synth.seeding import SPLIT_CODE, SPLITS
from ssconv_jax.data.synth.user_models import load_user_models, write_user_models


@dataclass(frozen=True)
class SynthConfig:
    """What a synthetic frame may contain. Distances in metres, angles in degrees."""

    distance: tuple = (0.6, 1.2)
    elevation_deg: tuple = (-90.0, 90.0)
    inplane_deg: tuple = (-180.0, 180.0)
    max_distractors: int = 2
    p_occluder: float = 0.5
    min_visib_fract: float = 0.3
    background: bool = True
    depth: rd.DepthDegradation = field(default_factory=rd.DepthDegradation)
    jitter_lighting: bool = True

    @staticmethod
    def clean() -> SynthConfig:
        """No clutter, no depth degradation, fixed lighting (for geometry checks)."""
        return SynthConfig(max_distractors=0, p_occluder=0.0, background=False,
                           depth=rd.DepthDegradation.clean(), jitter_lighting=False)


@dataclass
class SynthFrame:
    """One rendered frame.

    Attributes:
        rgb: (H, W, 3) uint8. depth: (H, W) uint16, value * depth_scale = mm (0 = missing).
        depth_clean: (H, W) float64 metres before degradation (0 = no surface).
        obj_ids: annotated object ids; R: list of (3, 3); t: list of (3,) metres (model to camera).
        masks, masks_visib: lists of (H, W) bool (full silhouette, visible part).
    """

    rgb: np.ndarray
    depth: np.ndarray
    depth_clean: np.ndarray
    obj_ids: list
    R: list
    t: list
    masks: list
    masks_visib: list


def frame_rng(seed: int, split: str, obj_id: int, im_id: int) -> np.random.Generator:
    """The generator of one frame (independent streams per split, object and image)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_CODE[split],
                                                         int(obj_id), int(im_id)]))


def _radius(geom: rd.Geometry) -> float:
    return float(np.linalg.norm(geom.vertices, axis=1).max())


def _lateral(rng: np.random.Generator, axis: np.ndarray) -> np.ndarray:
    """A random unit vector perpendicular to ``axis``."""
    a = axis / np.linalg.norm(axis)
    v = rng.standard_normal(3)
    v -= a * np.dot(a, v)
    return v / np.linalg.norm(v)


def _clutter(rng, obj_id, t, radius, config: SynthConfig) -> list[rd.Instance]:
    out = []
    others = [i for i in SYNTH_OBJECT_IDS if i != obj_id]
    for _ in range(int(rng.integers(0, config.max_distractors + 1))):
        if rng.random() < 0.6:
            geom = rd.Geometry.from_object(get_object(int(rng.choice(others))))
        else:
            geom = random_primitive(rng)
        r = _radius(geom)
        c = t + _lateral(rng, t) * (radius + r) * rng.uniform(1.05, 1.6)
        c = c + t / np.linalg.norm(t) * rng.uniform(-0.1, 0.1)
        out.append(rd.Instance(geom, random_rotation(rng), c))
    if rng.random() < config.p_occluder:
        geom = random_primitive(rng)
        r = _radius(geom)
        gap = rng.uniform(0.02, 0.15)
        depth = np.linalg.norm(t) - radius - r - gap
        if depth > 0.2:
            target = t + _lateral(rng, t) * radius * rng.uniform(0.3, 1.0)
            out.append(rd.Instance(geom, random_rotation(rng),
                                   target / np.linalg.norm(target) * depth))
    return out


def _background(rng, camera: rd.Camera, t, radius) -> rd.BackgroundPlane:
    view = t / np.linalg.norm(t)
    tilt = _lateral(rng, view) * np.tan(np.deg2rad(rng.uniform(0.0, 35.0)))
    normal = -(view + tilt)
    normal /= np.linalg.norm(normal)
    point = t + view * (radius + rng.uniform(0.02, 0.3))
    coarse = rng.uniform(0.15, 0.85, size=(4, 5, 3)) * rng.uniform(0.5, 1.0, size=3)
    rows = lerp_weights(camera.height, 4) @ coarse.astype(np.float32).reshape(4, 15)
    tex = (rows.reshape(-1, 5, 3).transpose(0, 2, 1) @ lerp_weights(camera.width, 5).T)
    tex = tex.transpose(0, 2, 1)
    tex += (rng.random(tex.shape, dtype=np.float32) - np.float32(0.5)) * np.float32(0.08)
    return rd.BackgroundPlane(point, normal, np.clip(tex, 0, 1))


def render_frame(
    obj_id: int,
    camera: rd.Camera,
    rng: np.random.Generator,
    config: SynthConfig = SynthConfig(),
    backend: str = "auto",
    model=None,
) -> SynthFrame:
    """Render one frame annotated with object ``obj_id`` (see :class:`SynthFrame`): the library
    object, or ``model`` (an :class:`~ssconv_jax.data.synth.meshes.ObjectModel`, e.g. a user's
    mesh) when given; library objects and primitives are the clutter either way."""
    model = get_object(obj_id) if model is None else model
    geom = rd.Geometry.from_object(model)
    radius = _radius(geom)
    R, t = sample_pose(rng, camera.K, camera.width, camera.height, radius,
                       distance=config.distance, elevation_deg=config.elevation_deg,
                       inplane_deg=config.inplane_deg)
    target = rd.Instance(geom, R, t)
    background = _background(rng, camera, t, radius) if config.background else None
    for attempt in range(3):
        clutter = _clutter(rng, obj_id, t, radius, config) if attempt < 2 else []
        ren = rd.render_instances([target] + clutter, camera, background, backend)
        full = ren.full_mask(0)
        visib = ren.visible_mask(0)
        if full.sum() > 0 and visib.sum() >= config.min_visib_fract * full.sum():
            break
    lighting = rd.Lighting.random(rng) if config.jitter_lighting else rd.Lighting()
    rgb = rd.shade(ren, lighting, rng if config.jitter_lighting else None)
    depth_m = rd.degrade_depth(ren.depth, ren.cos_incidence, rng, config.depth)
    depth = rd.quantize_depth(depth_m, camera.depth_scale)
    return SynthFrame(rgb, depth, ren.depth, [int(obj_id)], [R], [t], [full], [visib])


# ------------------------------------------------------------------------------------------------
# BOP writing


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1)]


def gt_info(mask: np.ndarray, mask_visib: np.ndarray, depth: np.ndarray) -> dict:
    """The BOP ``scene_gt_info.json`` entry of one annotation."""
    n_all = int(mask.sum())
    n_visib = int(mask_visib.sum())
    return {
        "bbox_obj": _bbox(mask),
        "bbox_visib": _bbox(mask_visib),
        "px_count_all": n_all,
        "px_count_valid": int((mask & (depth > 0)).sum()),
        "px_count_visib": n_visib,
        "visib_fract": float(n_visib / n_all) if n_all else 0.0,
    }


def write_frame(scene_dir: str, im_id: int, frame: SynthFrame, camera: rd.Camera,
                pool: ThreadPoolExecutor | None = None) -> tuple:
    """Write one frame's images; return its (scene_camera, scene_gt, scene_gt_info) entries.

    With a thread ``pool`` the PNG encoding (which releases the GIL) runs in the background and
    a fourth element, the list of futures, is returned; the caller must wait for them.
    """
    futures = []

    def save(path, array):
        if pool is None:
            save_png(path, array)
        else:
            futures.append(pool.submit(save_png, path, array))

    save(os.path.join(scene_dir, "rgb", f"{im_id:06d}.png"), frame.rgb)
    save(os.path.join(scene_dir, "depth", f"{im_id:06d}.png"), frame.depth)
    gts, infos = [], []
    for gt_id, (obj_id, R, t, m, mv) in enumerate(
        zip(frame.obj_ids, frame.R, frame.t, frame.masks, frame.masks_visib, strict=True)
    ):
        save(os.path.join(scene_dir, "mask", f"{im_id:06d}_{gt_id:06d}.png"),
             m.astype(np.uint8) * 255)
        save(os.path.join(scene_dir, "mask_visib", f"{im_id:06d}_{gt_id:06d}.png"),
             mv.astype(np.uint8) * 255)
        gts.append({"cam_R_m2c": [float(x) for x in np.asarray(R).ravel()],
                    "cam_t_m2c": [float(x) for x in np.asarray(t).ravel() * 1000.0],
                    "obj_id": int(obj_id)})
        infos.append(gt_info(m, mv, frame.depth))
    cam = {"cam_K": [float(x) for x in camera.K.ravel()], "depth_scale": camera.depth_scale}
    if pool is not None:
        return cam, gts, infos, futures
    return cam, gts, infos


def _scene_job(args) -> dict:
    out_dir, split, obj_id, im_ids, camera, seed, config, backend, model = args
    scene_dir = os.path.join(out_dir, split, f"{obj_id:06d}")
    cams, gts, infos = {}, {}, {}
    pending = []
    with ThreadPoolExecutor(max_workers=2) as pool:  # PNG encoding overlaps rendering
        for im_id in im_ids:
            frame = render_frame(obj_id, camera, frame_rng(seed, split, obj_id, im_id), config,
                                 backend, model)
            key = str(im_id)
            cams[key], gts[key], infos[key], futures = write_frame(scene_dir, im_id, frame,
                                                                   camera, pool)
            pending.extend(futures)
            while len(pending) > 16:  # bound the frames held in memory
                pending.pop(0).result()
        for f in pending:
            f.result()
    return {"split": split, "obj_id": obj_id, "camera": cams, "gt": gts, "gt_info": infos}


def generate_bop_dataset(
    out_dir: str | os.PathLike,
    n_train: int,
    n_test: int,
    objects=None,
    seed: int = 0,
    image_size: tuple[int, int] = (640, 480),
    config: SynthConfig | None = None,
    camera: rd.Camera | None = None,
    depth_scale: float = 1.0,
    backend: str = "auto",
    workers: int = 1,
    progress: bool = True,
    models_dir: str | os.PathLike | None = None,
) -> dict:
    """Render and write a synthetic dataset in the BOP layout.

    Args:
        out_dir: dataset root (created). A root that already holds a dataset is added to: the
            frames of the objects written now replace theirs, ``models_info.json`` keeps the
            other objects' entries; an object id that already stands for another model, or a
            ``camera.json`` of another camera, is refused before anything is written.
        n_train, n_test: frames **per object** in the ``train`` and ``test`` splits.
        objects: object ids of :mod:`ssconv_jax.data.synth.meshes` (default: all), or with
            ``models_dir`` of its models (default: all of its models_info.json).
        seed: dataset seed; the same seed gives byte-identical annotations and images.
        image_size: (width, height); LineMOD intrinsics are scaled to it unless ``camera`` given.
        config: frame content (clutter, degradations, pose ranges), default :class:`SynthConfig`.
        depth_scale: mm per depth unit (LineMOD: 1.0).
        workers: processes rendering scenes in parallel (results do not depend on it).
        models_dir: a BOP ``models/`` folder of the user's own objects (models_info.json and
            obj_XXXXXX.ply in mm: :mod:`ssconv_jax.data.synth.user_models`) to render instead of
            the library; its PLY files and entries (symmetries included) are copied into the
            dataset's ``models/``.

    Returns:
        A summary dict: root, objects, frames per split, seconds, frames_per_second.
    """

    if n_train < 0 or n_test < 0:
        raise ValueError(f"n_train/n_test: must be >= 0, got {n_train}, {n_test}")
    user = None
    if models_dir is not None:
        user = load_user_models(models_dir, objects)  # validates the ids and every file
        models = user.models
        obj_ids = tuple(models)
    else:
        obj_ids = SYNTH_OBJECT_IDS if objects is None else tuple(int(o) for o in objects)
        models = object_library(obj_ids)  # validates the ids
    config = SynthConfig() if config is None else config
    if camera is None:
        camera = rd.Camera.linemod(int(image_size[0]), int(image_size[1]), depth_scale)
    else:
        camera = replace(camera, depth_scale=float(depth_scale))
    out_dir = os.fspath(out_dir)
    camera_json = {"cx": float(camera.K[0, 2]), "cy": float(camera.K[1, 2]),
                   "depth_scale": camera.depth_scale, "fx": float(camera.K[0, 0]),
                   "fy": float(camera.K[1, 1]), "height": camera.height, "width": camera.width}
    check_same_camera(os.path.join(out_dir, "camera.json"), camera_json)
    # merged with the models already there
    if user is not None:
        write_user_models(os.path.join(out_dir, "models"), user)
    else:
        write_models(os.path.join(out_dir, "models"), models)
    write_json(os.path.join(out_dir, "camera.json"), camera_json, indent=1)

    counts = {"train": int(n_train), "test": int(n_test)}
    jobs = []
    chunk = 10  # frames per job: keeps the progress bar moving and the workers balanced
    for split in SPLITS:
        for obj_id in obj_ids:
            if counts[split] == 0:
                continue
            scene_dir = os.path.join(out_dir, split, f"{obj_id:06d}")
            for sub in ("rgb", "depth", "mask", "mask_visib"):
                os.makedirs(os.path.join(scene_dir, sub), exist_ok=True)
            for start in range(0, counts[split], chunk):
                ids = list(range(start, min(start + chunk, counts[split])))
                # library objects are rebuilt (cached) in the worker; a user's mesh travels along
                jobs.append((out_dir, split, obj_id, ids, camera, seed, config, backend,
                             None if user is None else models[obj_id]))

    scenes: dict = {}
    total = sum(len(j[3]) for j in jobs)
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc="synth", unit="frame", disable=not progress)

    def collect(res):
        key = (res["split"], res["obj_id"])
        acc = scenes.setdefault(key, {"camera": {}, "gt": {}, "gt_info": {}})
        for k in acc:
            acc[k].update(res[k])
        bar.update(len(res["gt"]))

    if workers <= 1:
        for job in jobs:
            collect(_scene_job(job))
    else:
        # spawn, not fork: forking a process that runs jax (multithreaded) can deadlock
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=int(workers), mp_context=ctx) as pool:
            for res in pool.map(_scene_job, jobs):
                collect(res)
    bar.close()
    for (split, obj_id), acc in scenes.items():
        scene_dir = os.path.join(out_dir, split, f"{obj_id:06d}")

        def ordered(d):
            return {k: d[k] for k in sorted(d, key=int)}

        write_json(os.path.join(scene_dir, "scene_camera.json"), ordered(acc["camera"]), indent=1)
        write_json(os.path.join(scene_dir, "scene_gt.json"), ordered(acc["gt"]), indent=1)
        write_json(os.path.join(scene_dir, "scene_gt_info.json"), ordered(acc["gt_info"]), indent=1)
    seconds = time.perf_counter() - t0
    return {"root": out_dir, "objects": list(obj_ids), "frames": {s: counts[s] * len(obj_ids)
            for s in SPLITS}, "seconds": seconds,
            "frames_per_second": total / seconds if seconds > 0 else float("inf")}
