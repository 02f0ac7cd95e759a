"""Synthetic category-level scenes and videos, written in the NOCS (REAL275) layout.

A scene is a table (an infinite plane, y = 0 of the world frame, y up) with 3-6 objects of the
NOCS categories (:mod:`ssconv_jax.data.synth.category_meshes`) standing upright with random yaw, not
intersecting, and a few class-0 distractors (boxes and cylinders). The camera moves smoothly
around and over them: an orbit about the scene centre with slowly varying elevation, distance,
look-at point and roll, about 1 degree and 1 cm between frames, so each scene folder is one video
(``real/{train,test}/scene_<N>/0000, 0001, ...``) usable for single-frame training and evaluation
and for tracking. Frames are ray-cast at the REAL275 intrinsics (scaled for other image sizes)
with the depth sensor model and shading of :mod:`ssconv_jax.data.synth.render`.

Per frame ``<4d>_{color,depth,mask,coord}.png``, ``<4d>_meta.txt`` and ``<4d>_gt.json`` (see
:mod:`ssconv_jax.data.readers.nocs` and notes/DATASETS.md). Only instances with at least one visible pixel
are listed in meta.txt / gt.json (so every meta id is in the mask and vice versa); instance ids are
fixed per scene, so they identify the same object along the video. The coord image is computed
from the clean (undegraded) rendered depth: back-projected, mapped into the object frame and
NOCS-normalised. ``handle_visible`` of a mug is True when its handle covers at least
``handle_min_fraction`` (default 1 %) of the mug's visible pixels.

Train and test scenes draw their models from disjoint pools of instances (``<class>_train_<k>``
and ``<class>_test_<k>``, written to ``obj_models/real_{train,test}/``), like REAL275's held-out
shapes. Randomness: a scene's layout, models, lighting and camera path come from one
``SeedSequence`` of (seed, split, scene), each frame's sensor noise from one of (seed, split,
scene, frame) (distinct stream tags), so the files depend only on the seed and the
configuration, not on the number of worker processes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from tqdm import tqdm

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.readers.nocs import (
    MASK_BACKGROUND,
    NOCS_CLASS_IDS,
    NOCS_CLASSES,
    NOCS_IMAGE_SIZE,
    NOCS_MUG,
    REAL_INTRINSICS,
    encode_coord,
)
from ssconv_jax.data.synth import render as rd
from ssconv_jax.data.synth.category_meshes import CategoryModel, category_model
from ssconv_jax.data.synth.poses import look_at_rotation, rotation_z
from ssconv_jax.data.synth.raycast import resolve_backend
from ssconv_jax.data.synth.scene_parts import (
    check_files_unchanged,
    earlier_runs,
    lerp_weights,
    random_primitive,
    save_png,
)
from ssconv_jax.data.synth.seeding import SPLIT_CODE, SPLITS

# stream tags right after the seed: SeedSequence ignores trailing zero words, so [s, 0, i] and
# [s, 0, i, 0] would be the same stream without them
_SCENE_STREAM, _FRAME_STREAM = 0x5CE4E, 0xF4A3E
_UP = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class NocsSynthConfig:
    """What a synthetic NOCS scene contains and how its camera moves (metres, degrees).

    Attributes:
        n_objects: (min, max) category objects per scene (distinct classes, at most 6).
        max_distractors: class-0 primitives per scene, 0..max_distractors.
        train_models, test_models: model instances per class in each split's pool.
        place_radius: objects are placed in a disc of this radius on the table (grown if needed).
        min_gap: minimum distance between the footprints (bounding circles) of two objects.
        distance: camera distance to the look-at point at the start of a video.
        elevation_deg: camera elevation above the table (the swing stays inside this range).
        orbit_deg_per_frame: azimuth speed (either direction).
        elevation_swing_deg, distance_swing, look_jitter, roll_deg: amplitudes of the slow
            sinusoids added to elevation, distance, look-at point and roll (periods of 40-120
            frames).
        max_range: table pixels farther than this get no depth (the real table ends somewhere).
        depth: the depth sensor model; jitter_lighting: random lighting per scene and sensor
            noise per frame (else fixed lighting, noise-free colour).
        handle_min_fraction: a mug's handle is visible when its pixels are at least this fraction
            of the mug's visible pixels.
    """

    n_objects: tuple = (3, 6)
    max_distractors: int = 2
    train_models: int = 6
    test_models: int = 3
    place_radius: float = 0.2
    min_gap: float = 0.01
    distance: tuple = (0.55, 0.85)
    elevation_deg: tuple = (20.0, 60.0)
    orbit_deg_per_frame: tuple = (0.5, 1.0)
    elevation_swing_deg: float = 6.0
    distance_swing: float = 0.04
    look_jitter: float = 0.015
    roll_deg: float = 3.0
    max_range: float = 2.5
    depth: rd.DepthDegradation = field(default_factory=rd.DepthDegradation)
    jitter_lighting: bool = True
    handle_min_fraction: float = 0.01

    @staticmethod
    def clean(**overrides) -> NocsSynthConfig:
        """No distractors, no depth degradation, fixed lighting (for geometry checks)."""
        base = dict(max_distractors=0, depth=rd.DepthDegradation.clean(), jitter_lighting=False)
        base.update(overrides)
        return NocsSynthConfig(**base)

    def check(self) -> None:
        """Raise ValueError naming the first bad field."""
        lo, hi = self.n_objects
        if not 1 <= lo <= hi <= len(NOCS_CLASS_IDS):
            raise ValueError(f"config.n_objects: expected 1 <= min <= max <= 6, got {self.n_objects}")
        for name in ("max_distractors", "train_models", "test_models"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < (0 if name == "max_distractors" else 1):
                raise ValueError(f"config.{name}: expected an integer >= "
                                 f"{0 if name == 'max_distractors' else 1}, got {v!r}")
        for name in ("distance", "elevation_deg", "orbit_deg_per_frame"):
            a, b = getattr(self, name)
            if not a <= b:
                raise ValueError(f"config.{name}: expected (min, max) with min <= max, got "
                                 f"{getattr(self, name)}")
        if not (0.0 < self.elevation_deg[0] and self.elevation_deg[1] < 90.0):
            raise ValueError(f"config.elevation_deg: must lie in (0, 90), got {self.elevation_deg}")
        if not self.distance[0] - self.distance_swing > 0.1:
            raise ValueError("config.distance: the camera must stay > 0.1 m from the look-at point")
        if not 0.0 <= self.handle_min_fraction <= 1.0:
            raise ValueError(f"config.handle_min_fraction: expected a fraction in [0, 1], got "
                             f"{self.handle_min_fraction}")
        if self.place_radius <= 0 or self.min_gap < 0 or self.max_range <= 0:
            raise ValueError("config.place_radius / max_range must be > 0 and min_gap >= 0")


def nocs_camera(width: int = NOCS_IMAGE_SIZE[0], height: int = NOCS_IMAGE_SIZE[1]) -> rd.Camera:
    """The REAL275 camera (depth in mm), its intrinsics scaled when the size is not 640 x 480."""
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image_size: expected positive (width, height), got ({width}, {height})")
    sx, sy = width / NOCS_IMAGE_SIZE[0], height / NOCS_IMAGE_SIZE[1]
    K = REAL_INTRINSICS * np.array([[sx], [sy], [1.0]])
    # pixel centres sit at integer coordinates: scale about the corner at (-0.5, -0.5)
    K[0, 2] = (REAL_INTRINSICS[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (REAL_INTRINSICS[1, 2] + 0.5) * sy - 0.5
    return rd.Camera(K, int(width), int(height), 1.0)


# ------------------------------------------------------------------------------------------------
# scenes


@dataclass
class SceneObject:
    """An object standing on the table: world point = ``R_w @ p + t_w`` for model points p
    (metres). ``model`` is None for class-0 distractors."""

    inst_id: int
    class_id: int
    name: str
    geometry: rd.Geometry
    R_w: np.ndarray
    t_w: np.ndarray
    model: CategoryModel | None = None


@dataclass
class CameraPath:
    """Smooth camera motion: orbit + sinusoids (see :meth:`pose`)."""

    centre: np.ndarray
    azimuth0: float
    azimuth_step: float
    elevation0: float
    distance0: float
    amplitudes: np.ndarray  # elevation (rad), distance (m), look-at x, y, z (m), roll (rad)
    periods: np.ndarray  # (6,) frames
    phases: np.ndarray  # (6,) rad

    def pose(self, frame: int):
        """World-to-camera rotation ``R`` (3, 3) (rows: camera axes in world coordinates) and
        camera centre ``c`` (3,) of ``frame``: camera point = R (world point - c)."""
        w = self.amplitudes * np.sin(2.0 * np.pi * frame / self.periods + self.phases)
        az = self.azimuth0 + self.azimuth_step * frame
        el = self.elevation0 + w[0]
        d = self.distance0 + w[1]
        target = self.centre + w[2:5]
        view = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        c = target + d * view
        R = rotation_z(w[5]) @ look_at_rotation(view, up=_UP)
        return R, c


@dataclass
class NocsScene:
    """One scene: its objects, the table's texture grid, lighting and camera path."""

    split: str
    index: int
    objects: list
    table: np.ndarray  # (n, n, 3) albedo grid over the table, cell size TABLE_CELL
    lighting: rd.Lighting
    path: CameraPath


TABLE_CELL = 0.15  # metres per cell of the table's colour grid


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@lru_cache(maxsize=64)
def _geometry(model: CategoryModel) -> rd.Geometry:
    return rd.Geometry(model.metric_vertices, model.faces, model.face_colors)


def _place(rng, radii, config: NocsSynthConfig) -> np.ndarray:
    """(n, 2) table positions (x, z) whose footprint circles (``radii``) keep ``min_gap``;
    larger objects first; the disc grows by 2 % after every 50 failed draws."""
    pos = np.zeros((len(radii), 2))
    done = []
    area = config.place_radius
    for i in np.argsort(-np.asarray(radii), kind="stable"):
        fails = 0
        while True:
            r = area * np.sqrt(rng.random())
            a = rng.uniform(0.0, 2.0 * np.pi)
            p = np.array([r * np.cos(a), r * np.sin(a)])
            if all(np.linalg.norm(p - pos[j]) >= radii[i] + radii[j] + config.min_gap
                   for j in done):
                break
            fails += 1
            if fails % 50 == 0:
                area *= 1.02
        pos[i] = p
        done.append(i)
    return pos


def make_scene(seed: int, split: str, index: int, config: NocsSynthConfig) -> NocsScene:
    """The deterministic scene ``index`` of ``split`` for ``seed``."""
    if split not in SPLIT_CODE:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SCENE_STREAM,
                                                        SPLIT_CODE[split], int(index)]))
    n_models = config.train_models if split == "train" else config.test_models
    n = int(rng.integers(config.n_objects[0], config.n_objects[1] + 1))
    classes = rng.permutation(np.asarray(NOCS_CLASS_IDS))[:n]
    items = []
    for c in classes:
        model = category_model(int(c), split, int(rng.integers(n_models)), int(seed))
        items.append((int(c), model.name, _geometry(model), model))
    for k in range(int(rng.integers(0, config.max_distractors + 1))):
        items.append((0, f"distractor_{k}", random_primitive(rng), None))
    yaws = rng.uniform(0.0, 2.0 * np.pi, size=len(items))
    radii = [float(np.linalg.norm(g.vertices[:, [0, 2]], axis=1).max()) for _, _, g, _ in items]
    pos = _place(rng, radii, config)
    objects = []
    for k, ((c, name, geom, model), yaw) in enumerate(zip(items, yaws, strict=True)):
        R = _rot_y(yaw)
        lift = -geom.vertices[:, 1].min()  # the lowest point on the table
        objects.append(SceneObject(k + 1, c, name, geom, R, np.array([pos[k, 0], lift, pos[k, 1]]),
                                   model))
    # the table: one base colour, per-cell brightness and a slight tint (wood, laminate, cloth)
    table = (rng.uniform(0.25, 0.85, size=3) * rng.uniform(0.7, 1.0, size=(12, 12, 1))
             * rng.uniform(0.9, 1.1, size=(12, 12, 3)))
    lighting = rd.Lighting.random(rng) if config.jitter_lighting else rd.Lighting()
    # camera path: elevation and distance start far enough inside their ranges for the swing
    el_lo, el_hi = np.deg2rad(config.elevation_deg)
    swing = min(np.deg2rad(config.elevation_swing_deg), (el_hi - el_lo) / 2)
    centre = np.array([pos[:, 0].mean(), 0.05, pos[:, 1].mean()])
    path = CameraPath(
        centre=centre,
        azimuth0=rng.uniform(0.0, 2.0 * np.pi),
        azimuth_step=np.deg2rad(rng.uniform(*config.orbit_deg_per_frame)) * rng.choice([-1, 1]),
        elevation0=rng.uniform(el_lo + swing, el_hi - swing),
        distance0=rng.uniform(*config.distance),
        amplitudes=np.array([swing, config.distance_swing, config.look_jitter,
                             config.look_jitter * 0.5, config.look_jitter,
                             np.deg2rad(config.roll_deg)]) * rng.uniform(0.5, 1.0, size=6),
        periods=rng.uniform(40.0, 120.0, size=6),
        phases=rng.uniform(0.0, 2.0 * np.pi, size=6),
    )
    return NocsScene(split, int(index), objects, table.astype(np.float32), lighting, path)


def _table_texture(scene: NocsScene, R: np.ndarray, c: np.ndarray, camera: rd.Camera,
                   step: int = 16):
    """(H, W, 3) float32 albedo of the table seen from (R, c): the colour grid bilinearly
    interpolated at the world point of each pixel (anchored to the table, not to the image).
    Evaluated every ``step`` pixels and interpolated in between (the grid is smooth)."""
    H, W = camera.height, camera.width
    h, w = max(2, -(-H // step) + 1), max(2, -(-W // step) + 1)
    v, u = np.meshgrid(np.linspace(0.0, H - 1.0, h), np.linspace(0.0, W - 1.0, w), indexing="ij")
    K = camera.K
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = rays @ R  # world directions (R^T d per sample)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -c[1] / d[..., 1]
    lam = np.where(np.isfinite(lam) & (lam > 0), lam, 0.0)
    n = scene.table.shape[0]
    gx = np.clip((c[0] + lam * d[..., 0]) / TABLE_CELL + n / 2 - 0.5, 0, n - 1.001)
    gz = np.clip((c[2] + lam * d[..., 2]) / TABLE_CELL + n / 2 - 0.5, 0, n - 1.001)
    i, j = gx.astype(np.int64), gz.astype(np.int64)
    fx, fz = (gx - i)[..., None], (gz - j)[..., None]
    t = scene.table
    coarse = ((t[i, j] * (1 - fx) + t[i + 1, j] * fx) * (1 - fz)
              + (t[i, j + 1] * (1 - fx) + t[i + 1, j + 1] * fx) * fz).astype(np.float32)
    cols = coarse.transpose(0, 2, 1).reshape(h * 3, w) @ lerp_weights(W, w).T  # (h * 3, W)
    cols = cols.reshape(h, 3, W).transpose(0, 2, 1).reshape(h, W * 3)
    return (lerp_weights(H, h) @ cols).reshape(H, W, 3)


@dataclass
class NocsFrameData:
    """One rendered frame (see the module docstring for the files it becomes).

    Attributes:
        color (H, W, 3) uint8; depth (H, W) uint16 mm (degraded); depth_clean (H, W) float64 m;
        mask (H, W) uint8 (inst ids, 255 background); coord (H, W, 3) uint8 (z flipped);
        meta: meta.txt lines as (inst_id, class_id, model_name); gt: the _gt.json dict;
        camera_pose: (R (3, 3), c (3,)) world-to-camera rotation and camera centre.
    """

    color: np.ndarray
    depth: np.ndarray
    depth_clean: np.ndarray
    mask: np.ndarray
    coord: np.ndarray
    meta: list
    gt: dict
    camera_pose: tuple


def render_nocs_frame(scene: NocsScene, frame: int, camera: rd.Camera, rng: np.random.Generator,
                      config: NocsSynthConfig = NocsSynthConfig(),
                      backend: str = "auto") -> NocsFrameData:
    """Render frame ``frame`` of ``scene`` (sensor noise drawn from ``rng``)."""
    R, c = scene.path.pose(frame)
    insts = [rd.Instance(o.geometry, R @ o.R_w, R @ (o.t_w - c)) for o in scene.objects]
    table = rd.BackgroundPlane(point=R @ (np.zeros(3) - c), normal=R @ _UP,
                               texture=_table_texture(scene, R, c, camera))
    ren = rd.render_instances(insts, camera, table, backend)
    far = (ren.instance < 0) & (ren.depth > config.max_range)
    ren.depth[far] = 0.0
    rays, _ = rd.camera_rays(camera)
    mask = np.full(ren.depth.shape, MASK_BACKGROUND, dtype=np.uint8)
    coord = np.zeros(ren.depth.shape + (3,), dtype=np.uint8)  # 0 outside the objects
    meta = []
    gt = {k: [] for k in ("inst_ids", "class_ids", "model_names", "RTs", "scales",
                          "handle_visible", "visib_fract")}
    for i, (o, inst) in enumerate(zip(scene.objects, insts, strict=True)):
        vis = ren.instance == i
        n_vis = int(vis.sum())
        if n_vis == 0:
            continue
        mask[vis] = o.inst_id
        meta.append((o.inst_id, o.class_id, o.name))
        if o.class_id == 0:
            continue
        m = o.model
        p = rays[vis] * ren.depth[vis][:, None]  # clean camera points
        coord[vis] = encode_coord((p - inst.t) @ inst.R / m.scale + 0.5)  # R^T (p - t) / s
        handle = True
        if o.class_id == NOCS_MUG:
            n_handle = int(m.handle_faces[ren.face[vis]].sum())
            handle = n_handle >= config.handle_min_fraction * n_vis
        sRT = np.eye(4)
        sRT[:3, :3] = m.scale * inst.R
        sRT[:3, 3] = inst.t
        gt["inst_ids"].append(o.inst_id)
        gt["class_ids"].append(o.class_id)
        gt["model_names"].append(o.name)
        gt["RTs"].append(sRT.tolist())
        gt["scales"].append([float(x) for x in m.scales])
        gt["handle_visible"].append(bool(handle))
        gt["visib_fract"].append(n_vis / int(ren.full[i].sum()))
    gt["intrinsics"] = camera.K.tolist()
    gt["depth_unit_m"] = 0.001
    color = rd.shade(ren, scene.lighting, rng if config.jitter_lighting else None)
    depth_m = rd.degrade_depth(ren.depth, ren.cos_incidence, rng, config.depth)
    depth = rd.quantize_depth(depth_m, camera.depth_scale)
    return NocsFrameData(color, depth, ren.depth, mask, coord, meta, gt, (R, c))


def frame_rng(seed: int, split: str, scene: int, frame: int) -> np.random.Generator:
    """The sensor-noise generator of one frame."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _FRAME_STREAM,
                                                         SPLIT_CODE[split], int(scene),
                                                         int(frame)]))


# ------------------------------------------------------------------------------------------------
# writing


def scene_dir(out_dir, split: str, index: int) -> str:
    """``<out_dir>/real/<split>/scene_<index + 1>`` (REAL275 numbers its scenes from 1)."""
    return os.path.join(os.fspath(out_dir), "real", split, f"scene_{int(index) + 1}")


def write_nocs_frame(sdir: str, frame: int, data: NocsFrameData,
                     pool: ThreadPoolExecutor | None = None) -> list:
    """Write one frame's pngs, meta.txt and gt.json; returns the futures of the pngs (encoded in
    ``pool`` when given; empty otherwise)."""
    prefix = os.path.join(sdir, f"{int(frame):04d}")
    futures = []
    for suffix, arr in (("color", data.color), ("depth", data.depth), ("mask", data.mask),
                        ("coord", data.coord)):
        path = f"{prefix}_{suffix}.png"
        if pool is None:
            save_png(path, arr)
        else:
            futures.append(pool.submit(save_png, path, arr))
    with open(prefix + "_meta.txt", "w") as fh:
        fh.writelines(f"{i} {c} {name}\n" for i, c, name in data.meta)
    write_json(prefix + "_gt.json", data.gt, indent=None)
    return futures


@lru_cache(maxsize=8)
def _cached_scene(seed, split, index, config):
    return make_scene(seed, split, index, config)


def _scene_job(args) -> dict:
    out_dir, split, index, frames, camera, seed, config, backend = args
    scene = _cached_scene(seed, split, index, config)
    sdir = scene_dir(out_dir, split, index)
    counts = np.zeros(len(NOCS_CLASS_IDS) + 1, dtype=np.int64)
    pending = []
    with ThreadPoolExecutor(max_workers=2) as pool:  # PNG encoding overlaps rendering
        for f in frames:
            data = render_nocs_frame(scene, f, camera, frame_rng(seed, split, index, f), config,
                                     backend)
            pending.extend(write_nocs_frame(sdir, f, data, pool))
            for _, c, _ in data.meta:
                counts[c] += 1
            while len(pending) > 16:  # bound the frames held in memory
                pending.pop(0).result()
        for fut in pending:
            fut.result()
    return {"split": split, "frames": len(frames), "instances": counts.tolist()}


_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def single_threaded_blas():
    """Spawn workers with one BLAS thread each (unless the user set these variables): the
    renderer's small matrix products gain nothing from threads, and OpenBLAS's spinning threads
    took about 40 % more CPU time per frame on 2 cores (measured: 137 vs 82 ms)."""
    saved = {k: os.environ.get(k) for k in _BLAS_THREADS}
    for k in _BLAS_THREADS:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _check_count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def generate_nocs_dataset(
    out_dir: str | os.PathLike,
    n_train_scenes: int,
    n_test_scenes: int,
    frames_per_scene: int,
    seed: int = 0,
    config: NocsSynthConfig | None = None,
    workers: int = 1,
    progress: bool = True,
    image_size: tuple[int, int] = NOCS_IMAGE_SIZE,
    backend: str = "auto",
) -> dict:
    """Render and write a synthetic category-level dataset in the NOCS real layout.

    Args:
        out_dir: dataset root; writes ``real/{train,test}/scene_<N>/``,
            ``obj_models/real_{train,test}/<model>.obj`` and ``synth_info.json`` (which keeps
            the records of earlier runs into the same root under ``earlier_runs``). A model
            file that exists with another shape (another seed) is refused before anything is
            written.
        n_train_scenes, n_test_scenes: videos per split; frames_per_scene: frames per video.
        seed: the same seed and config give byte-identical files (``synth_info.json`` aside,
            which records timings).
        config: :class:`NocsSynthConfig` (default one when None).
        workers: rendering processes (results do not depend on it).
        image_size: (width, height); the REAL275 intrinsics are scaled to it.

    Returns:
        A summary dict: root, scenes and frames per split, annotated instances per class
        (``instances``: class name -> count over all frames), models per split, seconds,
        frames_per_second.
    """

    n_train_scenes = _check_count("n_train_scenes", n_train_scenes, 0)
    n_test_scenes = _check_count("n_test_scenes", n_test_scenes, 0)
    frames_per_scene = _check_count("frames_per_scene", frames_per_scene, 1)
    workers = _check_count("workers", workers, 1)
    seed = _check_count("seed", seed, 0)
    if frames_per_scene > 10000:
        raise ValueError(f"frames_per_scene: at most 10000 (4-digit frame names), got "
                         f"{frames_per_scene}")
    config = NocsSynthConfig() if config is None else config
    if not isinstance(config, NocsSynthConfig):
        raise ValueError(f"config: expected a NocsSynthConfig, got {type(config).__name__}")
    config.check()
    if len(image_size) != 2:
        raise ValueError(f"image_size: expected (width, height), got {image_size!r}")
    camera = nocs_camera(int(image_size[0]), int(image_size[1]))

    resolve_backend(backend)  # fail early on a bad backend
    out_dir = os.fspath(out_dir)
    scenes = {"train": n_train_scenes, "test": n_test_scenes}
    models, model_files = {}, {}
    for split in SPLITS:
        n_models = config.train_models if split == "train" else config.test_models
        mdir = os.path.join(out_dir, "obj_models", f"real_{split}")
        models[split] = []
        for c in NOCS_CLASS_IDS:
            for k in range(n_models):
                m = category_model(c, split, k, int(seed))
                model_files[os.path.join(mdir, m.name + ".obj")] = m.to_obj()
                models[split].append(m.name)
    check_files_unchanged(model_files)  # before anything is written
    for path, text in model_files.items():
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as fh:
            fh.write(text)

    jobs = []
    chunk = 10  # frames per job: keeps the progress bar moving and the workers balanced
    for split in SPLITS:
        for index in range(scenes[split]):
            os.makedirs(scene_dir(out_dir, split, index), exist_ok=True)
            for start in range(0, frames_per_scene, chunk):
                frames = list(range(start, min(start + chunk, frames_per_scene)))
                jobs.append((out_dir, split, index, frames, camera, int(seed), config, backend))
    total = sum(len(j[3]) for j in jobs)
    instances = np.zeros(len(NOCS_CLASS_IDS) + 1, dtype=np.int64)
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc="synth-nocs", unit="frame", disable=not progress)

    def collect(res):
        instances[:] += res["instances"]
        bar.update(res["frames"])

    if workers == 1:
        for job in jobs:
            collect(_scene_job(job))
    else:
        # spawn, not fork: forking a process that runs jax (multithreaded) can deadlock
        ctx = multiprocessing.get_context("spawn")
        with single_threaded_blas(), ProcessPoolExecutor(max_workers=workers,
                                                         mp_context=ctx) as pool:
            for res in pool.map(_scene_job, jobs):
                collect(res)
    bar.close()
    seconds = time.perf_counter() - t0

    summary = {
        "root": out_dir,
        "scenes": scenes,
        "frames": {s: scenes[s] * frames_per_scene for s in SPLITS},
        "instances": {("distractor" if c == 0 else NOCS_CLASSES[c]): int(instances[c])
                      for c in range(len(instances))},
        "models": models,
        "seconds": seconds,
        "frames_per_second": total / seconds if seconds > 0 else float("inf"),
    }
    info_path = os.path.join(out_dir, "synth_info.json")
    write_json(info_path, {
        "generator": "ssconv_jax.data.synth.nocs_scenes.generate_nocs_dataset",
        "seed": int(seed), "config": dataclasses.asdict(config),
        "image_size": [camera.width, camera.height], "intrinsics": camera.K.tolist(),
        "frames_per_scene": frames_per_scene, "workers": workers, **summary,
        "earlier_runs": earlier_runs(info_path)}, indent=1)
    return summary
