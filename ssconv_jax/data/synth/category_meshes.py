"""Parametric shape families of the six NOCS categories, sampled per instance by a seeded rng.

Each class is a family of procedural meshes built from the primitives of
:mod:`ssconv_jax.data.synth.meshes` with randomised proportions, sizes and colours:

* bottle: revolved profile (body, rounded shoulder, neck) with a cap; 15-30 cm tall.
* bowl: revolved open bowl (thick wall, foot) of varied depth and flare; 12-20 cm wide.
* camera: body box, lens cylinders towards +z, top box, shutter button, grip; 8-15 cm wide.
* can: revolved cylinder with bevelled rims, varied aspect; 10-16 cm tall.
* laptop: base and screen boxes hinged along x, opening angle 70-130 degrees; 25-40 cm wide.
* mug: revolved cup (open top, thick wall) with a ring handle towards +x; 7.5-11 cm tall.

Canonical frame (NOCS): y up, the symmetry axis of bottle, bowl, can and the mug body; the mug
handle points to +x; the laptop hinge runs along x, the camera lens looks to +z. Vertices are
NOCS-normalised: centred at the tight bounding-box centre and divided by the box diagonal ``s``
(metres), so ``nocs = vertices + 0.5`` lies in [0, 1] and the metric model is ``s * vertices``.

Meshes are closed and outward-facing (the ray caster culls back faces); open shapes (bowl, mug)
are thick-walled solids. Built in the library's z-up frame, then turned to y up.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh

from ssconv_jax.data.readers.nocs import NOCS_CLASS_IDS, NOCS_CLASSES, NOCS_SYMMETRIC
from ssconv_jax.data.synth.meshes import Part, assemble_parts, box, cylinder, revolved, torus
from ssconv_jax.data.synth.seeding import SPLIT_CODE

#: Longest edge of a category mesh, metres (coarser than the instance library: faster to render).
CATEGORY_MAX_EDGE = 0.02

# the library builds z up; NOCS is y up: rotate -90 degrees about x (z -> y, y -> -z, x fixed)
_Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True, eq=False)  # compared and hashed by identity (holds arrays)
class CategoryModel:
    """One sampled category instance.

    Attributes:
        class_id: NOCS class id (1..6).
        name: model name (unique per split, e.g. ``mug_train_03``).
        vertices: (V, 3) float64 NOCS-normalised (bbox centre at 0, bbox diagonal 1).
        faces: (F, 3) int64, outward winding.
        vertex_colors: (V, 3) uint8 RGB.
        scale: metric bounding-box diagonal ``s``, metres.
        handle_faces: (F,) bool, True for faces of the mug handle (all False for other classes).
    """

    class_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    scale: float
    handle_faces: np.ndarray

    @property
    def class_name(self) -> str:
        return NOCS_CLASSES[self.class_id]

    @property
    def scales(self) -> np.ndarray:
        """(3,) normalised bounding-box extents (extent / diagonal; unit norm)."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    @property
    def symmetric(self) -> bool:
        """True for the classes symmetric about y (bottle, bowl, can)."""
        return self.class_id in NOCS_SYMMETRIC

    @property
    def metric_vertices(self) -> np.ndarray:
        """(V, 3) vertices in metres (``scale * vertices``), for rendering."""
        return self.vertices * self.scale

    @property
    def face_colors(self) -> np.ndarray:
        """(F, 3) float32 in [0, 1]: mean of the face's vertex colours."""
        return (self.vertex_colors[self.faces].astype(np.float32).mean(axis=1) / 255.0).astype(
            np.float32)

    @property
    def mesh(self) -> trimesh.Trimesh:
        """A fresh trimesh of the NOCS-normalised model (vertex colours)."""
        return trimesh.Trimesh(vertices=self.vertices.copy(), faces=self.faces.copy(),
                               vertex_colors=self.vertex_colors.copy(), process=False)

    def to_obj(self) -> str:
        """Wavefront OBJ text of the NOCS-normalised mesh (geometry only)."""
        return trimesh.exchange.obj.export_obj(self.mesh, include_normals=False,
                                               include_color=False, include_texture=False)


# ----------------------------------------------------------------------------------------------
# The families. Each returns (parts, handle part indices), metres, z up.


def _color(rng: np.random.Generator, lo: float = 25.0, hi: float = 240.0) -> tuple:
    return tuple(int(c) for c in rng.uniform(lo, hi, size=3))


def _pattern(rng: np.random.Generator) -> str:
    # z bands are invariant under rotations about the axis: symmetric classes stay symmetric
    return "bands" if rng.random() < 0.5 else "plain"


def _bottle(rng):
    height = rng.uniform(0.15, 0.30)
    radius = np.clip(height * rng.uniform(0.12, 0.2), 0.025, 0.05)
    neck = max(radius * rng.uniform(0.25, 0.45), 0.011)
    cap_h = rng.uniform(0.012, 0.025)
    body_top = height * rng.uniform(0.45, 0.65)
    neck_start = min(body_top + height * rng.uniform(0.1, 0.2), height - cap_h - 0.01)
    shoulder = [[radius + (neck - radius) * (0.5 - 0.5 * np.cos(np.pi * s)),
                 body_top + (neck_start - body_top) * s] for s in np.linspace(0.2, 0.8, 4)]
    prof = ([[0, 0], [radius * 0.92, 0], [radius, 0.006], [radius, body_top]] + shoulder
            + [[neck, neck_start], [neck, height - cap_h * 0.5], [0, height - cap_h * 0.5]])
    cap_r = neck * rng.uniform(1.05, 1.25)
    cap = [[0, height - cap_h], [cap_r, height - cap_h], [cap_r, height], [0, height]]
    return [Part(*revolved(prof), _color(rng), _pattern(rng)),
            Part(*revolved(cap, sections=24), _color(rng))], ()


def _bowl(rng):
    rim = rng.uniform(0.06, 0.10)
    height = 2 * rim * rng.uniform(0.28, 0.5)
    foot = rim * rng.uniform(0.35, 0.55)
    foot_h = rng.uniform(0.004, 0.01)
    wall = rng.uniform(0.004, 0.008)
    flare = rng.uniform(1.3, 2.5)  # > 1: the wall widens fast near the foot (rounded bowl)
    s = np.linspace(0.0, 1.0, 7)
    r = foot + (rim - foot) * (1.0 - (1.0 - s) ** flare)
    z = foot_h + (height - foot_h) * s
    outer = [[0, 0], [foot, 0]] + np.stack([r, z], 1).tolist()
    floor = foot_h + wall * 1.5
    inner = np.stack([r - wall, np.maximum(z, floor)], 1)[::-1].tolist()
    return [Part(*revolved(outer + inner + [[0, floor]], sections=40), _color(rng),
                 _pattern(rng))], ()


def _can(rng):
    height = rng.uniform(0.10, 0.16)
    radius = np.clip(height * rng.uniform(0.2, 0.38), 0.025, 0.05)
    b = rng.uniform(0.003, 0.006)  # bevel
    prof = [[0, 0], [radius - b, 0], [radius, b], [radius, height - b], [radius - b, height],
            [radius - 2 * b, height], [radius - 2 * b, height - b], [0, height - b]]
    return [Part(*revolved(prof, sections=40), _color(rng), _pattern(rng))], ()


def _mug(rng):
    height = rng.uniform(0.075, 0.11)
    top = rng.uniform(0.035, 0.05)
    bottom = top * rng.uniform(0.85, 1.0)
    wall = rng.uniform(0.005, 0.008)
    floor = rng.uniform(0.006, 0.012)
    body = [[0, 0], [bottom - 0.003, 0], [bottom, 0.003], [top, height], [top - wall, height],
            [bottom - wall, floor], [0, floor]]
    # ring handle in the xz plane, stretched vertically, touching the outer wall at its middle
    tube = rng.uniform(0.003, wall - 0.002)
    zc = height * rng.uniform(0.45, 0.6)
    stretch = rng.uniform(1.1, 1.6)
    major = min(rng.uniform(0.013, 0.02),
                (min(zc, height - zc) - tube - 0.006) / stretch)
    r_out = bottom + (top - bottom) * zc / height
    dip = max(wall - tube - 0.001, 0.0)  # centre line inside the wall, tube clear of the cavity
    hv, hf = torus(major, tube, at=(r_out + major - dip, 0.0, 0.0),
                   rot=trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    hv = hv * np.array([1.0, 1.0, stretch]) + np.array([0.0, 0.0, zc])
    return [Part(*revolved(body, sections=40), _color(rng), _pattern(rng)),
            Part(hv, hf, _color(rng))], (1,)


def _laptop(rng):
    width = rng.uniform(0.25, 0.40)
    depth = width * rng.uniform(0.62, 0.75)
    base_t = rng.uniform(0.012, 0.022)
    screen_t = rng.uniform(0.005, 0.009)
    screen_l = depth * rng.uniform(0.9, 1.0)
    angle = np.deg2rad(rng.uniform(70.0, 130.0))  # between base and screen
    shell, dark = _color(rng, 40, 220), _color(rng, 10, 70)
    # the hinge at the back edge (y = +depth/2, z = base_t); closed, the screen lies on the base
    # towards -y; opening turns it about x by -angle
    c, s_ = np.cos(-angle), np.sin(-angle)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])
    hinge = np.array([0.0, depth / 2, base_t])

    def on_screen(extents, centre):
        v, f = box(extents)
        return (v + centre) @ rot.T + hinge, f

    return [
        Part(*box((width, depth, base_t), at=(0.0, 0.0, base_t / 2)), shell),
        Part(*box((width * 0.85, depth * 0.45, 0.002), at=(0.0, depth * 0.1, base_t + 0.0005)),
             dark),
        Part(*on_screen((width * rng.uniform(0.97, 1.0), screen_l, screen_t),
                        (0.0, -screen_l / 2, screen_t / 2)), shell),
        Part(*on_screen((width * 0.9, screen_l * 0.85, 0.002), (0.0, -screen_l * 0.52, 0.0)),
             dark),
    ], ()


def _camera(rng):
    width = rng.uniform(0.08, 0.14)
    height = width * rng.uniform(0.55, 0.75)
    depth = width * rng.uniform(0.3, 0.5)
    lens_r = height * rng.uniform(0.25, 0.4)
    lens_l = rng.uniform(0.015, 0.05)
    lens_x = width * rng.uniform(-0.15, 0.15)
    lens_z = height * rng.uniform(-0.05, 0.05)
    front = -depth / 2  # the lens looks to -y (+z once turned y up)
    rot_y = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    body, metal = _color(rng, 10, 90), _color(rng, 90, 200)
    top_w = width * rng.uniform(0.2, 0.4)
    side = 1.0 if rng.random() < 0.5 else -1.0
    return [
        Part(*box((width, depth, height)), body),
        Part(*cylinder(lens_r, lens_l + 0.004, at=(lens_x, front - lens_l / 2 + 0.002, lens_z),
                       rot=rot_y), metal, "bands"),
        Part(*cylinder(lens_r * 0.7, 0.004, at=(lens_x, front - lens_l - 0.001, lens_z),
                       rot=rot_y), (20, 20, 30)),
        Part(*box((top_w, depth * 0.7, height * 0.2),
                  at=(-side * width * 0.2, 0.0, height * 0.58)), _color(rng)),
        Part(*cylinder(0.006, 0.008, at=(side * width * 0.33, 0.0, height / 2 + 0.003)),
             _color(rng)),
        Part(*box((width * 0.18, depth * 0.35, height * 0.9),
                  at=(side * width * 0.38, front - depth * 0.12, 0.0)), body),
    ], ()


_FAMILIES = {1: _bottle, 2: _bowl, 3: _camera, 4: _can, 5: _laptop, 6: _mug}


def sample_category_model(class_id: int, rng: np.random.Generator,
                          name: str | None = None) -> CategoryModel:
    """A random instance of class ``class_id`` (1..6), NOCS-normalised (see module docstring)."""
    if int(class_id) not in _FAMILIES:
        raise ValueError(f"class_id: expected one of {NOCS_CLASS_IDS}, got {class_id!r}")
    class_id = int(class_id)
    parts, handle = _FAMILIES[class_id](rng)
    v, f, colors, owner = assemble_parts(parts, max_edge=CATEGORY_MAX_EDGE)
    v = v @ _Z_TO_Y.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = (lo + hi) / 2.0
    if class_id in NOCS_SYMMETRIC:  # the symmetry axis is the y axis exactly
        centre[[0, 2]] = 0.0
    scale = float(np.linalg.norm(hi - lo))
    v = (v - centre) / scale
    handle_faces = np.isin(owner, np.asarray(handle, dtype=np.int64))
    for arr in (v, f, colors, handle_faces):
        arr.setflags(write=False)
    return CategoryModel(class_id, name or NOCS_CLASSES[class_id], v, f, colors, scale,
                         handle_faces)


def model_name(class_id: int, split: str, index: int) -> str:
    """The name of instance ``index`` of a class in a split, e.g. ``mug_test_01``."""
    return f"{NOCS_CLASSES[int(class_id)]}_{split}_{int(index):02d}"


@lru_cache(maxsize=256)
def category_model(class_id: int, split: str, index: int, seed: int = 0) -> CategoryModel:
    """Instance ``index`` of class ``class_id`` in ``split`` ("train" or "test") for ``seed``.

    Deterministic and cached; the two splits draw from different streams, so their shapes are
    disjoint (held-out instances, like REAL275).
    """
    if split not in SPLIT_CODE:
        raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
    if int(index) < 0:
        raise ValueError(f"index: must be >= 0, got {index!r}")
    rng = np.random.default_rng(np.random.SeedSequence(
        [int(seed), 0x6E6F6373, SPLIT_CODE[split], int(class_id), int(index)]))
    return sample_category_model(class_id, rng, model_name(class_id, split, index))
