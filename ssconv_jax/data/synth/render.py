"""RGB-D rendering of posed meshes by ray casting, with sensor-like degradations.

Camera frame is OpenCV (x right, y down, z forward); a model point p lands at ``R p + t``.
The pipeline is split into pure steps so that each can be tested on its own:

1. :func:`render_instances` casts the pixel-centre rays of every instance (only the pixels of its
   projected footprint) and keeps the nearest hit: clean depth (metres), the instance and face
   hit at each pixel, the cosine between ray and surface normal, and each instance's full mask.
2. :func:`degrade_depth` adds distance-dependent noise and missing pixels (random dropout,
   grazing angles, depth edges) and quantises to uint16 with ``depth_scale``.
3. :func:`shade` produces Lambertian RGB with lighting and colour jitter and sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ssconv_jax.data.readers.linemod_meta import LINEMOD_IMAGE_SIZE, LINEMOD_INTRINSICS
from ssconv_jax.data.synth import raycast


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: ``K`` (3, 3), image ``width`` x ``height``, ``depth_scale`` (mm per unit
    of the stored uint16 depth, BOP convention)."""

    K: np.ndarray
    width: int
    height: int
    depth_scale: float = 1.0

    @staticmethod
    def linemod(width: int = LINEMOD_IMAGE_SIZE[0], height: int = LINEMOD_IMAGE_SIZE[1],
                depth_scale: float = 1.0) -> Camera:
        """LineMOD's Kinect intrinsics, scaled when the image size is not 640 x 480."""
        fx, fy, cx, cy = LINEMOD_INTRINSICS
        sx = width / LINEMOD_IMAGE_SIZE[0]
        sy = height / LINEMOD_IMAGE_SIZE[1]
        # pixel centres sit at integer coordinates: scale about the corner at (-0.5, -0.5)
        K = np.array(
            [[fx * sx, 0.0, (cx + 0.5) * sx - 0.5], [0.0, fy * sy, (cy + 0.5) * sy - 0.5],
             [0.0, 0.0, 1.0]]
        )
        return Camera(K, int(width), int(height), float(depth_scale))


class Geometry:
    """A mesh ready for rendering: vertices (V, 3) metres (model frame), faces (F, 3), face
    albedo (F, 3) float32 in [0, 1]. Face normals and the Embree intersector are cached."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, face_colors: np.ndarray):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.face_colors = np.asarray(face_colors, dtype=np.float32)
        if self.face_colors.shape != (len(self.faces), 3):
            raise ValueError(
                f"face_colors: expected shape ({len(self.faces)}, 3), got {self.face_colors.shape}"
            )
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        self._embree = None

    @staticmethod
    def from_object(model) -> Geometry:
        """From a :class:`ssconv_jax.data.synth.meshes.ObjectModel` (cached on the model)."""
        cache = _GEOMETRY_CACHE.get(id(model))
        if cache is None or cache[0] is not model:
            cache = (model, Geometry(model.vertices, model.faces, model.face_colors))
            _GEOMETRY_CACHE[id(model)] = cache
        return cache[1]

    def embree(self) -> raycast.EmbreeMesh:
        if self._embree is None:
            self._embree = raycast.EmbreeMesh(self.vertices, self.faces)
        return self._embree


_GEOMETRY_CACHE: dict[int, tuple] = {}


@dataclass
class Instance:
    """A geometry placed in the camera frame: camera point = ``R @ p + t`` (metres)."""

    geometry: Geometry
    R: np.ndarray
    t: np.ndarray


@dataclass
class BackgroundPlane:
    """An infinite plane through ``point`` (camera frame, metres) with unit ``normal``,
    textured in image space with ``texture`` (H, W, 3) float32 albedo."""

    point: np.ndarray
    normal: np.ndarray
    texture: np.ndarray


@dataclass
class Render:
    """Clean render of a scene (H x W image).

    Attributes:
        depth: (H, W) float64 camera z in metres, 0 where no surface.
        instance: (H, W) int32 index of the instance hit, -1 for background plane or nothing.
        face: (H, W) int32 face index within that instance's geometry (-1 elsewhere).
        cos_incidence: (H, W) float32 |cos| of the angle between ray and surface normal
            (1 facing the camera, 0 at grazing angles; 1 where nothing is hit).
        albedo: (H, W, 3) float32 surface colour; normal (H, W, 3) float32 camera-frame normal.
        rois: per instance (x0, y0, x1, y1) or None; full: per instance (h, w) bool full mask
            inside its roi (the instance alone, ignoring the others).
    """

    depth: np.ndarray
    instance: np.ndarray
    face: np.ndarray
    cos_incidence: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    rois: list = field(default_factory=list)
    full: list = field(default_factory=list)

    def full_mask(self, i: int) -> np.ndarray:
        """(H, W) bool: pixels covered by instance ``i`` alone (occlusions ignored)."""
        out = np.zeros(self.depth.shape, dtype=bool)
        if self.rois[i] is not None:
            x0, y0, x1, y1 = self.rois[i]
            out[y0:y1, x0:x1] = self.full[i]
        return out

    def visible_mask(self, i: int) -> np.ndarray:
        """(H, W) bool: pixels where instance ``i`` is the nearest surface."""
        return self.instance == i


_RAY_CACHE: dict = {}


def camera_rays(camera: Camera):
    """Pixel-centre ray directions (H, W, 3) float32 with z = 1, and their norms (H, W)."""
    key = (camera.K.tobytes(), camera.width, camera.height)
    hit = _RAY_CACHE.get(key)
    if hit is None:
        vv, uu = np.mgrid[0 : camera.height, 0 : camera.width]
        rays = np.stack(
            [(uu - camera.K[0, 2]) / camera.K[0, 0], (vv - camera.K[1, 2]) / camera.K[1, 1],
             np.ones(uu.shape)], axis=-1)
        hit = (rays.astype(np.float32), np.linalg.norm(rays, axis=-1).astype(np.float32))
        for a in hit:
            a.setflags(write=False)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = hit
    return hit


def _cast(inst: Instance, camera: Camera, backend: str):
    R = np.asarray(inst.R, dtype=np.float64)
    t = np.asarray(inst.t, dtype=np.float64).reshape(3)
    if backend == "embree":
        return inst.geometry.embree().cast(R, t, camera.K, camera.width, camera.height)
    v = inst.geometry.vertices @ R.T + t
    return raycast.cast_numpy(v, inst.geometry.faces, camera.K, camera.width, camera.height)


def render_instances(
    instances: list[Instance],
    camera: Camera,
    background: BackgroundPlane | None = None,
    backend: str = "auto",
) -> Render:
    """Ray-cast ``instances`` (and an optional background plane) into a clean :class:`Render`.

    Only the pixels inside each instance's projected footprint are cast, so the cost grows with
    the objects' image area, not with the image size.
    """
    backend = raycast.resolve_backend(backend)
    H, W = camera.height, camera.width
    rays, ray_norm = camera_rays(camera)
    inst_id = np.full((H, W), -1, dtype=np.int32)
    face = np.full((H, W), -1, dtype=np.int32)
    if background is not None:  # the plane first; objects overwrite it where they are closer
        n = np.asarray(background.normal, dtype=np.float32)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            zbuf = np.float64(np.dot(background.point, n)) / denom
        zbuf[~(zbuf > raycast.NEAR) | ~np.isfinite(zbuf)] = np.inf
        albedo = np.array(background.texture, dtype=np.float32)
        normal = np.broadcast_to(n, (H, W, 3)).copy()
        cos = np.abs(denom) / ray_norm
    else:
        zbuf = np.full((H, W), np.inf)
        albedo = np.zeros((H, W, 3), dtype=np.float32)
        normal = np.zeros((H, W, 3), dtype=np.float32)
        cos = np.ones((H, W), dtype=np.float32)
    rois, fulls = [], []
    for i, inst in enumerate(instances):
        roi, z, f = _cast(inst, camera, backend)
        rois.append(roi)
        if roi is None:
            fulls.append(None)
            continue
        fulls.append(f >= 0)
        x0, y0, x1, y1 = roi
        sub = zbuf[y0:y1, x0:x1]
        closer = z < sub
        sub[closer] = z[closer]
        inst_id[y0:y1, x0:x1][closer] = i
        face[y0:y1, x0:x1][closer] = f[closer]
    for i, inst in enumerate(instances):
        if rois[i] is None:
            continue
        x0, y0, x1, y1 = rois[i]
        sel = inst_id[y0:y1, x0:x1] == i  # where this instance won (others may cover it)
        if not sel.any():
            continue
        fi = face[y0:y1, x0:x1][sel]
        nrm = (inst.geometry.face_normals[fi] @ np.asarray(inst.R, np.float64).T)
        albedo[y0:y1, x0:x1][sel] = inst.geometry.face_colors[fi]
        normal[y0:y1, x0:x1][sel] = nrm
        c = np.abs(np.einsum("nc,nc->n", rays[y0:y1, x0:x1][sel], nrm))
        cos[y0:y1, x0:x1][sel] = c / ray_norm[y0:y1, x0:x1][sel]
    hit = np.isfinite(zbuf)
    cos[~hit] = 1.0
    zbuf[~hit] = 0.0
    return Render(zbuf, inst_id, face, cos.astype(np.float32, copy=False), albedo, normal, rois,
                  fulls)


@dataclass(frozen=True)
class DepthDegradation:
    """Parameters of the depth sensor model (all probabilities per pixel).

    ``noise_scale`` multiplies the Kinect axial noise sigma(z) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2
    (Nguyen et al. 2012); 0 disables noise.
    """

    noise_scale: float = 1.0
    dropout: float = 0.01
    grazing_cos: float = 0.2  # pixels seen under more than ~78 degrees...
    grazing_drop: float = 0.8  # ... are dropped with this probability
    edge_jump: float = 0.02  # metres: a depth step larger than this to a 4-neighbour is an edge
    edge_drop: float = 0.5

    @staticmethod
    def clean() -> DepthDegradation:
        return DepthDegradation(0.0, 0.0, 0.0, 0.0, np.inf, 0.0)


def axial_noise_sigma(z: np.ndarray) -> np.ndarray:
    """Kinect axial depth noise standard deviation (metres) at depth ``z`` (metres)."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


def degrade_depth(
    depth: np.ndarray,
    cos_incidence: np.ndarray,
    rng: np.random.Generator,
    params: DepthDegradation = DepthDegradation(),
) -> np.ndarray:
    """Noisy depth with missing pixels (0). ``depth`` (H, W) metres, 0 = no measurement.

    Returns (H, W) float64 metres.
    """
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    out = d.copy()
    if params.noise_scale > 0:
        noise = rng.standard_normal(d.shape, dtype=np.float32)
        out = out + noise * (axial_noise_sigma(d) * params.noise_scale)
    drop = np.zeros(d.shape, dtype=bool)
    if params.dropout > 0:
        drop |= rng.random(d.shape, dtype=np.float32) < params.dropout
    if params.grazing_drop > 0:
        graze = cos_incidence < params.grazing_cos
        drop |= graze & (rng.random(d.shape, dtype=np.float32) < params.grazing_drop)
    if params.edge_drop > 0 and np.isfinite(params.edge_jump):
        jump = np.zeros(d.shape, dtype=bool)
        dy = np.abs(np.diff(d, axis=0)) > params.edge_jump
        dx = np.abs(np.diff(d, axis=1)) > params.edge_jump
        jump[1:] |= dy
        jump[:-1] |= dy
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        drop |= jump & (rng.random(d.shape, dtype=np.float32) < params.edge_drop)
    out[~valid | drop | (out <= 0)] = 0.0
    return out


def quantize_depth(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) metres -> uint16 with value * depth_scale = millimetres (0 stays 0)."""
    q = np.rint(np.asarray(depth_m) * 1000.0 / depth_scale)
    return np.clip(q, 0, np.iinfo(np.uint16).max).astype(np.uint16)


@dataclass(frozen=True)
class Lighting:
    """Lambertian lighting: unit ``direction`` towards the light (camera frame), ``ambient`` and
    ``diffuse`` weights, per-channel ``color`` gain; sensor ``gain``, ``gamma`` and ``noise``."""

    direction: tuple = (0.0, -0.5, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.75
    color: tuple = (1.0, 1.0, 1.0)
    gain: float = 1.0
    gamma: float = 1.0
    noise: float = 0.01

    @staticmethod
    def random(rng: np.random.Generator) -> Lighting:
        """Light from the camera's side within ~50 degrees, with colour and exposure jitter."""
        d = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), -1.0])
        return Lighting(
            direction=tuple(d / np.linalg.norm(d)),
            ambient=float(rng.uniform(0.2, 0.45)),
            diffuse=float(rng.uniform(0.5, 0.9)),
            color=tuple(rng.uniform(0.85, 1.15, size=3)),
            gain=float(rng.uniform(0.8, 1.2)),
            gamma=float(rng.uniform(0.85, 1.15)),
            noise=float(rng.uniform(0.005, 0.03)),
        )


def shade(render: Render, lighting: Lighting, rng: np.random.Generator | None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a :class:`Render` (black where nothing is hit).

    Sensor noise needs ``rng``; pass None for a noise-free image.
    """
    light = np.asarray(lighting.direction, dtype=np.float32)
    light = light / np.linalg.norm(light)
    # two-sided Lambert: the plane's normal may face either way; objects face the camera
    intensity = np.float32(lighting.ambient) + np.float32(lighting.diffuse) * np.abs(
        render.normal @ light)
    img = render.albedo * intensity[..., None]
    img *= np.asarray(lighting.color, np.float32)
    # exposure and gamma through a 256-entry table on the quantised linear image
    lut = (lighting.gain * (np.arange(256) / 255.0) ** lighting.gamma * 255.0).astype(np.float32)
    code = np.rint(np.clip(img, 0.0, 1.0) * np.float32(255.0)).astype(np.uint8)
    out = lut[code]
    if rng is not None and lighting.noise > 0:
        out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(255.0 * lighting.noise)
    out[render.depth <= 0] = 0.0
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
