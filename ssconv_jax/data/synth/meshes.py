"""A library of procedural, instance-level object meshes (metres, per-vertex colour).

Every object is built deterministically from trimesh primitives (boxes, cylinders, revolved
profiles, extruded polygons, tori, spheres) composed into one mesh, subdivided so that no edge is
longer than ``MAX_EDGE`` (dense, roughly uniform vertices, like scanned models), centred at its
bounding-box centre. Internally everything is in metres; :func:`write_models` writes the meshes in
millimetres as BOP PLY files together with ``models_info.json``.

Three objects are rotationally symmetric about their z axis (``can``, ``vase``, ``bowl``) and are
scored with ADD-S; the others carry handles, offset parts and asymmetric profiles, so that no
rotation other than the identity maps them onto themselves.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh
from trimesh.remesh import subdivide_to_size
from trimesh.transformations import rotation_matrix

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.sample import read_json

#: Longest edge of a library mesh, metres.
MAX_EDGE = 0.01


@dataclass(frozen=True)
class ObjectModel:
    """One library object.

    Attributes:
        obj_id: BOP object id (1-based).
        name: short name.
        vertices: (V, 3) float64 metres, bounding-box centre at the origin.
        faces: (F, 3) int64 vertex indices, outward (counter-clockwise) winding.
        vertex_colors: (V, 3) uint8 RGB.
        symmetric: True when the object has a continuous symmetry about its z axis.
        diameter: largest distance between two vertices, metres.
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    symmetric: bool
    diameter: float

    @property
    def mesh(self) -> trimesh.Trimesh:
        """A fresh trimesh of the object (metres, vertex colours)."""
        return trimesh.Trimesh(
            vertices=self.vertices.copy(),
            faces=self.faces.copy(),
            vertex_colors=self.vertex_colors.copy(),
            process=False,
        )

    @property
    def face_colors(self) -> np.ndarray:
        """(F, 3) float32 in [0, 1]: mean of the face's vertex colours."""
        return (self.vertex_colors[self.faces].astype(np.float32).mean(axis=1) / 255.0).astype(
            np.float32
        )

    @property
    def extent(self) -> np.ndarray:
        """(3,) bounding-box size, metres."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    def models_info(self) -> dict:
        """The BOP ``models_info.json`` entry of this object (millimetres)."""
        lo = self.vertices.min(axis=0) * 1000.0
        size = self.extent * 1000.0
        info = {
            "diameter": float(self.diameter * 1000.0),
            "min_x": float(lo[0]),
            "min_y": float(lo[1]),
            "min_z": float(lo[2]),
            "size_x": float(size[0]),
            "size_y": float(size[1]),
            "size_z": float(size[2]),
        }
        if self.symmetric:
            info["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
        return info


# ----------------------------------------------------------------------------------------------
# Parts. Each returns (vertices, faces) in metres; colours are attached by ``Part``.


@dataclass
class Part:
    """One coloured piece of a procedural mesh (:func:`assemble_parts` joins them).

    vertices (V, 3) float64 metres, faces (F, 3) int64, color RGB uint8 triple, pattern: "plain",
    "bands" (stripes along z) or "checker".
    """

    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[int, int, int]
    pattern: str = "plain"  # plain | bands (z stripes) | checker


def _place(mesh: trimesh.Trimesh, rot: np.ndarray | None = None, at=(0.0, 0.0, 0.0)):
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if rot is not None:
        v = v @ np.asarray(rot)[:3, :3].T
    return v + np.asarray(at, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _rot(axis, degrees: float) -> np.ndarray:
    return rotation_matrix(np.deg2rad(degrees), axis)[:3, :3]


def box(extents, at=(0.0, 0.0, 0.0), rot=None):
    """Box primitive of ``extents`` (3,) centred at the origin,
    rotated by ``rot`` (3, 3), moved to ``at`` (metres): (vertices (V, 3), faces (F, 3))."""
    return _place(trimesh.creation.box(extents=extents), rot, at)


def cylinder(radius, height, at=(0.0, 0.0, 0.0), rot=None, sections=24):
    """Cylinder primitive along z (centred),
    rotated by ``rot`` (3, 3), moved to ``at`` (metres): (vertices (V, 3), faces (F, 3))."""
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    return _place(mesh, rot, at)


def revolved(profile, at=(0.0, 0.0, 0.0), rot=None, sections=32):
    """Revolve an (n, 2) profile of (radius, z) about z; the profile runs from the axis (bottom)
    counter-clockwise to the axis (top), so the result is closed with outward normals."""
    return _place(trimesh.creation.revolve(np.asarray(profile, float), sections=sections), rot, at)


def prism(polygon, height, at=(0.0, 0.0, 0.0), rot=None):
    """Extrude a convex, counter-clockwise (n, 2) polygon along +z by ``height``."""
    poly = np.asarray(polygon, dtype=np.float64)
    n = len(poly)
    fan = np.stack([np.zeros(n - 2, int), np.arange(1, n - 1), np.arange(2, n)], axis=1)
    return _place(trimesh.creation.extrude_triangulation(poly, fan, height), rot, at)


def torus(major, minor, at=(0.0, 0.0, 0.0), rot=None):
    """Torus primitive about z (major and minor radii),
    rotated by ``rot`` (3, 3), moved to ``at`` (metres): (vertices (V, 3), faces (F, 3))."""
    mesh = trimesh.creation.torus(
        major_radius=major, minor_radius=minor, major_sections=24, minor_sections=10
    )
    return _place(mesh, rot, at)


def ellipsoid(radii, at=(0.0, 0.0, 0.0), rot=None):
    """Ellipsoid primitive with semi-axes ``radii`` (3,),
    rotated by ``rot`` (3, 3), moved to ``at`` (metres): (vertices (V, 3), faces (F, 3))."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    mesh.vertices = mesh.vertices * np.asarray(radii, dtype=np.float64)
    return _place(mesh, rot, at)


def cone(radius, height, at=(0.0, 0.0, 0.0), rot=None, sections=24):
    """Cone primitive along z (base at z = 0),
    rotated by ``rot`` (3, 3), moved to ``at`` (metres): (vertices (V, 3), faces (F, 3))."""
    return _place(trimesh.creation.cone(radius=radius, height=height, sections=sections), rot, at)


# ----------------------------------------------------------------------------------------------
# The objects. Sizes in metres; the comments give the longest extent.


def _mug():  # ~13 cm with handle
    body = revolved([[0, 0], [0.040, 0], [0.042, 0.004], [0.044, 0.095], [0.040, 0.097],
                     [0.036, 0.090], [0, 0.088]])
    handle = torus(0.030, 0.007, at=(0.046, 0.0, 0.050), rot=_rot([1, 0, 0], 90))
    return [Part(*body, (40, 90, 170), "bands"), Part(*handle, (200, 200, 60))]


def _can():  # ~12 cm, symmetric
    body = revolved([[0, 0], [0.028, 0], [0.033, 0.006], [0.033, 0.116], [0.029, 0.122],
                     [0, 0.121]], sections=40)
    return [Part(*body, (190, 40, 40), "bands")]


def _drill():  # ~22 cm
    parts = [
        Part(*box((0.150, 0.055, 0.065), at=(0.0, 0.0, 0.11)), (30, 140, 60)),
        Part(*cylinder(0.018, 0.06, at=(0.104, 0.0, 0.115), rot=_rot([0, 1, 0], 90)),
             (60, 60, 60)),
        Part(*cylinder(0.006, 0.03, at=(0.145, 0.0, 0.115), rot=_rot([0, 1, 0], 90)),
             (170, 170, 170)),
        Part(*box((0.045, 0.045, 0.090), at=(-0.030, 0.0, 0.035),
                  rot=_rot([0, 1, 0], -12)), (40, 40, 40)),
        Part(*box((0.085, 0.075, 0.030), at=(-0.040, 0.0, -0.020)), (200, 120, 30)),
        Part(*box((0.012, 0.015, 0.022), at=(0.002, 0.0, 0.068)), (210, 30, 30)),
    ]
    return parts


def _camera():  # ~14 cm
    return [
        Part(*box((0.120, 0.060, 0.075)), (45, 45, 50)),
        Part(*cylinder(0.028, 0.050, at=(0.025, -0.052, -0.005), rot=_rot([1, 0, 0], 90)),
             (120, 120, 130), "bands"),
        Part(*box((0.040, 0.035, 0.022), at=(-0.028, 0.005, 0.048)), (160, 30, 30)),
        Part(*cylinder(0.007, 0.010, at=(0.040, 0.012, 0.042)), (220, 220, 220)),
        Part(*box((0.025, 0.070, 0.050), at=(-0.070, -0.005, -0.005)), (60, 60, 70)),
    ]


def _vase():  # ~20 cm, symmetric
    prof = [[0, 0], [0.040, 0], [0.055, 0.03], [0.060, 0.07], [0.045, 0.12], [0.028, 0.16],
            [0.032, 0.195], [0.036, 0.200], [0.022, 0.196], [0, 0.190]]
    return [Part(*revolved(prof, sections=40), (220, 170, 90), "bands")]


def _iron():  # ~25 cm
    sole = [[-0.11, -0.050], [0.02, -0.055], [0.10, -0.025], [0.135, 0.0], [0.10, 0.025],
            [0.02, 0.055], [-0.11, 0.050]]
    return [
        Part(*prism(sole, 0.035), (150, 150, 160)),
        Part(*box((0.15, 0.025, 0.022), at=(-0.005, 0.0, 0.100)), (110, 50, 150)),
        Part(*box((0.022, 0.022, 0.060), at=(-0.065, 0.0, 0.062)), (110, 50, 150)),
        Part(*box((0.022, 0.022, 0.060), at=(0.055, 0.0, 0.062), rot=_rot([0, 1, 0], 20)),
             (110, 50, 150)),
        Part(*cylinder(0.010, 0.012, at=(-0.03, 0.035, 0.040), rot=_rot([1, 0, 0], 90)),
             (230, 230, 40)),
    ]


def _lamp():  # ~28 cm
    return [
        Part(*box((0.13, 0.10, 0.022), at=(0.0, 0.0, 0.011)), (30, 30, 30)),
        Part(*cylinder(0.009, 0.13, at=(-0.045, -0.030, 0.085)), (190, 190, 190)),
        Part(*cylinder(0.008, 0.12, at=(0.0, -0.030, 0.185), rot=_rot([0, 1, 0], 55)),
             (190, 190, 190)),
        Part(*cone(0.045, 0.07, at=(0.055, -0.030, 0.20), rot=_rot([0, 1, 0], 150)),
             (30, 120, 200)),
        Part(*cylinder(0.012, 0.01, at=(0.045, 0.030, 0.027)), (220, 40, 40)),
    ]


def _duck():  # ~12 cm
    return [
        Part(*ellipsoid((0.055, 0.038, 0.032), at=(0.0, 0.0, 0.032)), (240, 200, 30)),
        Part(*ellipsoid((0.026, 0.024, 0.024), at=(0.042, 0.0, 0.075)), (240, 200, 30)),
        Part(*cone(0.010, 0.030, at=(0.064, 0.0, 0.072), rot=_rot([0, 1, 0], 90)),
             (240, 110, 20)),
        Part(*cone(0.014, 0.030, at=(-0.050, 0.0, 0.045), rot=_rot([0, 1, 0], -60)),
             (220, 180, 30)),
        Part(*ellipsoid((0.005, 0.005, 0.005), at=(0.058, 0.018, 0.085)), (20, 20, 20)),
    ]


def _vise():  # ~25 cm
    return [
        Part(*box((0.20, 0.09, 0.030), at=(0.0, 0.0, 0.015)), (40, 70, 130)),
        Part(*box((0.040, 0.10, 0.080), at=(-0.080, 0.0, 0.070)), (40, 70, 130)),
        Part(*box((0.035, 0.10, 0.060), at=(0.010, 0.0, 0.060)), (60, 100, 170)),
        Part(*cylinder(0.008, 0.13, at=(0.060, 0.0, 0.055), rot=_rot([0, 1, 0], 90)),
             (170, 170, 170)),
        Part(*cylinder(0.005, 0.10, at=(0.125, 0.0, 0.055), rot=_rot([1, 0, 0], 90)),
             (170, 170, 170)),
    ]


def _bowl():  # ~17 cm, symmetric
    prof = [[0, 0], [0.040, 0], [0.042, 0.008], [0.070, 0.030], [0.085, 0.062],
            [0.080, 0.064], [0.064, 0.036], [0.036, 0.016], [0, 0.014]]
    return [Part(*revolved(prof, sections=48), (90, 170, 200), "bands")]


def _stapler():  # ~18 cm
    arm = [[0.0, 0.0], [0.17, 0.0], [0.17, 0.018], [0.0, 0.030]]
    return [
        Part(*box((0.175, 0.045, 0.015), at=(0.0, 0.0, 0.0075)), (50, 50, 50)),
        Part(*prism(arm, 0.038, at=(-0.085, 0.019, 0.020), rot=_rot([1, 0, 0], 90)),
             (200, 40, 60)),
        Part(*cylinder(0.010, 0.050, at=(-0.080, 0.0, 0.022), rot=_rot([1, 0, 0], 90)),
             (150, 150, 150)),
        Part(*box((0.030, 0.030, 0.010), at=(0.060, -0.030, 0.005)), (230, 230, 230)),
    ]


def _watering_can():  # ~26 cm
    body = revolved([[0, 0], [0.060, 0], [0.062, 0.005], [0.062, 0.12], [0.045, 0.135],
                     [0, 0.135]])
    return [
        Part(*body, (60, 160, 80), "bands"),
        Part(*cylinder(0.010, 0.15, at=(0.105, 0.0, 0.095), rot=_rot([0, 1, 0], 55)),
             (60, 160, 80)),
        Part(*cone(0.020, 0.025, at=(0.165, 0.0, 0.140), rot=_rot([0, 1, 0], 55)),
             (230, 230, 230)),
        Part(*torus(0.040, 0.008, at=(-0.045, 0.0, 0.125), rot=_rot([1, 0, 0], 90)),
             (40, 100, 50)),
    ]


_BUILDERS = {
    1: ("mug", _mug, False),
    2: ("can", _can, True),
    3: ("drill", _drill, False),
    4: ("camera", _camera, False),
    5: ("vase", _vase, True),
    6: ("iron", _iron, False),
    7: ("lamp", _lamp, False),
    8: ("duck", _duck, False),
    9: ("vise", _vise, False),
    10: ("bowl", _bowl, True),
    11: ("stapler", _stapler, False),
    12: ("wateringcan", _watering_can, False),
}

#: Names of the synthetic objects by id.
SYNTH_NAMES: dict[int, str] = {k: v[0] for k, v in _BUILDERS.items()}
#: Ids of all synthetic objects.
SYNTH_OBJECT_IDS: tuple[int, ...] = tuple(sorted(_BUILDERS))


def _part_colors(v: np.ndarray, part: Part) -> np.ndarray:
    base = np.asarray(part.color, dtype=np.float64)
    if part.pattern == "bands":
        # stripes along z: invariant under rotations about z, so symmetric objects stay symmetric
        gain = 0.75 + 0.25 * (np.floor(v[:, 2] / 0.012) % 2)
    elif part.pattern == "checker":
        gain = 0.75 + 0.25 * (np.floor(v / 0.015).astype(int).sum(axis=1) % 2)
    else:
        gain = np.ones(len(v))
    return np.clip(base[None, :] * gain[:, None], 0, 255).astype(np.uint8)


def _diameter(vertices: np.ndarray) -> float:
    hull = trimesh.Trimesh(vertices=vertices, faces=np.zeros((0, 3), int), process=False)
    pts = np.asarray(hull.convex_hull.vertices)
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.max()))


def assemble_parts(parts: list[Part], max_edge: float = MAX_EDGE):
    """Subdivide the parts (no edge longer than ``max_edge``, metres), colour their vertices by
    pattern and concatenate them.

    Returns:
        vertices (V, 3) float64, faces (F, 3) int64, vertex colours (V, 3) uint8 and the index
        of the part each face comes from (F,) int64.
    """
    verts, faces, colors, owner = [], [], [], []
    offset = 0
    for k, part in enumerate(parts):
        v, f = subdivide_to_size(part.vertices, part.faces, max_edge=max_edge, max_iter=20)
        verts.append(v)
        faces.append(f + offset)
        colors.append(_part_colors(v, part))
        owner.append(np.full(len(f), k, dtype=np.int64))
        offset += len(v)
    return (np.concatenate(verts), np.concatenate(faces).astype(np.int64),
            np.concatenate(colors), np.concatenate(owner))


@lru_cache(maxsize=None)
def _build(obj_id: int) -> ObjectModel:
    name, builder, symmetric = _BUILDERS[obj_id]
    v, f, c, _ = assemble_parts(builder())
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = v - (lo + hi) / 2.0
    if symmetric:  # the revolution axis must pass through the bbox centre: snap x, y exactly
        v[:, :2] -= (v[:, :2].max(axis=0) + v[:, :2].min(axis=0)) / 2.0
    for arr in (v, f, c):
        arr.setflags(write=False)
    return ObjectModel(obj_id, name, v, f, c, symmetric, _diameter(v))


def get_object(obj_id: int) -> ObjectModel:
    """The library object ``obj_id`` (cached; arrays are read-only)."""
    if int(obj_id) not in _BUILDERS:
        raise ValueError(f"obj_id: unknown synthetic object {obj_id!r}; known: {SYNTH_OBJECT_IDS}")
    return _build(int(obj_id))


def object_library(obj_ids=None) -> dict[int, ObjectModel]:
    """Objects by id (all of them when ``obj_ids`` is None)."""
    ids = SYNTH_OBJECT_IDS if obj_ids is None else tuple(int(i) for i in obj_ids)
    return {i: get_object(i) for i in ids}


def write_models(models_dir: str | os.PathLike, models: dict[int, ObjectModel]) -> None:
    """Write ``obj_XXXXXX.ply`` (millimetres, vertex colours) and ``models_info.json``.

    A ``models_dir`` that already holds models (an earlier ``synth`` into the same dataset
    root) is merged into: the entries of the other objects are kept, so the scenes written
    earlier stay readable. An id that already stands for another object (its entry differs, or
    its PLY exists without an entry) is refused before anything is written: overwriting it would
    silently change what the older scenes show.

    Raises:
      DatasetFormatError naming the file: an existing ``models_info.json`` that cannot be read,
      or an id that would change meaning.
    """
    models_dir = os.fspath(models_dir)
    info_path = os.path.join(models_dir, "models_info.json")
    info = existing_models_info(info_path)
    new = {str(obj_id): model.models_info() for obj_id, model in models.items()}
    for key, entry in new.items():
        ply = os.path.join(models_dir, f"obj_{int(key):06d}.ply")
        if key in info and not same_entry(info[key], entry):
            raise DatasetFormatError(info_path, f"object {key} is already another object "
                                                f"(diameter {info[key].get('diameter')!r} mm, "
                                                f"this one {entry['diameter']:.6g} mm); writing it "
                                                "would change the scenes written earlier: use "
                                                "another dataset root")
        if key not in info and os.path.exists(ply):
            raise DatasetFormatError(ply, f"exists, but {info_path} has no entry for object {key}; "
                                          "not overwritten: use another dataset root")
    os.makedirs(models_dir, exist_ok=True)
    for obj_id, model in sorted(models.items()):
        mesh = model.mesh
        mesh.vertices = mesh.vertices * 1000.0
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
        with open(os.path.join(models_dir, f"obj_{obj_id:06d}.ply"), "wb") as fh:
            fh.write(data)
    info.update(new)
    write_json(info_path, {k: info[k] for k in sorted(info, key=int)}, indent=2)


def existing_models_info(path: str) -> dict[str, dict]:
    """The entries of an existing ``models_info.json`` ({} when there is none), checked enough
    to merge into (a mapping of integer keys to objects)."""
    if not os.path.exists(path):
        return {}
    info = read_json(path)
    if not isinstance(info, dict) or not all(
            isinstance(v, dict) and k.strip().isdigit() for k, v in info.items()):
        raise DatasetFormatError(path, "not a models_info.json (a mapping of object ids to "
                                       "entries); cannot merge new objects into it")
    return {str(int(k)): v for k, v in info.items()}


def same_entry(a, b, rtol: float = 1e-6) -> bool:
    """Whether two JSON values agree (numbers to ``rtol``, relative to the larger magnitude)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_entry(a[k], b[k], rtol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same_entry(x, y, rtol) for x, y in zip(a, b, strict=True))
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (a, b)):
        return abs(a - b) <= rtol * max(abs(a), abs(b), 1.0)
    return a == b
