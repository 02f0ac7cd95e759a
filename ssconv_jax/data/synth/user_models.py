"""A user's own object models in the BOP layout, for the scene writer
(:func:`~ssconv_jax.data.synth.bop_scenes.generate_bop_dataset` with ``models_dir``).

The folder holds what a BOP dataset's ``models/`` holds::

    models_info.json      {"<obj_id>": {"diameter": mm, ..., optional "symmetries_discrete":
                          [16 numbers (4x4 row-major, translation in mm), ...],
                          "symmetries_continuous": [{"axis": [3], "offset": [3] mm}, ...]}}
    obj_<obj_id:06d>.ply  the mesh in millimetres (triangles; vertex colours used when present)

The meshes are rendered as they are (metres inside); the written dataset gets the user's PLY
files byte for byte and their ``models_info.json`` entries unchanged, so the readers score
symmetric objects from the user's own symmetry entries. Every problem is a
:class:`DatasetFormatError` naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import trimesh

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.bop import has_symmetry, read_models_info
from ssconv_jax.data.sample import load_ply_mesh
from ssconv_jax.data.synth.meshes import ObjectModel, existing_models_info, same_entry

__all__ = ["UNIT_TOLERANCE", "UserModels", "load_user_models", "write_user_models"]

#: grey (uint8 RGB) of a mesh without vertex colours (textures are not read)
PLAIN_GREY = (160, 160, 160)
#: relative slack of the check that models_info's diameter fits the mesh's extent: the diameter
#: lies between the longest bounding-box side and the box diagonal (it is the largest vertex
#: distance); a mesh in metres (1000 times too small) or a wrong entry fails by far more
UNIT_TOLERANCE = 0.05


@dataclass(frozen=True)
class UserModels:
    """The loaded models: ``models`` {obj_id: ObjectModel (metres)}, ``entries`` {obj_id: the
    models_info.json entry as given}, ``files`` {obj_id: PLY path}, ``models_dir``."""

    models_dir: str
    models: dict
    entries: dict
    files: dict


def _check_symmetries(entry: dict, obj_id: int, path: str) -> None:
    """BOP's symmetry keys must have BOP's shapes (4x4 matrices of 16 numbers; axis and offset
    of 3 numbers), so that the readers can use them."""
    for i, m in enumerate(entry.get("symmetries_discrete") or []):
        arr = np.asarray(m, dtype=object)
        if arr.size != 16 or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                     for x in arr.ravel()):
            raise DatasetFormatError(path, f"object {obj_id}: symmetries_discrete[{i}] must be 16 "
                                           "numbers (a 4x4 matrix, row-major)")
    for i, s in enumerate(entry.get("symmetries_continuous") or []):
        ok = isinstance(s, dict) and all(
            isinstance(s.get(k), list) and len(s[k]) == 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in s[k])
            for k in ("axis", "offset"))
        if not ok:
            raise DatasetFormatError(path, f"object {obj_id}: symmetries_continuous[{i}] must be "
                                           "{'axis': [3 numbers], 'offset': [3 numbers]}")


def _vertex_colours(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V, 3) uint8: the PLY's vertex colours, else PLAIN_GREY."""
    visual = mesh.visual
    if getattr(visual, "kind", None) == "vertex":
        colours = np.asarray(visual.vertex_colors)[:, :3]
        if colours.shape == (len(mesh.vertices), 3):
            return colours.astype(np.uint8)
    return np.tile(np.asarray(PLAIN_GREY, np.uint8), (len(mesh.vertices), 1))


def _read_mesh(path: str, obj_id: int, diameter_mm: float, info_path: str) -> ObjectModel:
    if not os.path.isfile(path):
        raise DatasetFormatError(path, f"model file not found (models_info.json lists object "
                                       f"{obj_id})")
    mesh, v, f = load_ply_mesh(path, need_faces=True)
    extent = v.max(axis=0) - v.min(axis=0)
    lo, hi = float(extent.max()), float(np.linalg.norm(extent))
    if not lo * (1 - UNIT_TOLERANCE) <= diameter_mm <= hi * (1 + UNIT_TOLERANCE):
        raise DatasetFormatError(path, f"the mesh spans {lo:.4g} mm (box diagonal {hi:.4g} mm) but "
                                       f"{info_path} gives object {obj_id} a diameter of "
                                       f"{diameter_mm:.4g} mm: BOP models are in millimetres (is "
                                       f"the mesh in metres?)")
    colours = _vertex_colours(mesh)
    for arr in (v, f, colours):
        arr.setflags(write=False)
    return ObjectModel(obj_id, f"obj_{obj_id:06d}", v / 1000.0, f, colours, False,
                       diameter_mm / 1000.0)


def load_user_models(models_dir, obj_ids=None) -> UserModels:
    """Read the models of a BOP ``models/`` folder (see the module docstring).

    Args:
        models_dir: the folder. obj_ids: the objects to load (default: every entry of
            models_info.json).

    Returns:
        :class:`UserModels`; each ObjectModel's ``symmetric`` says whether its entry declares
        a symmetry (``symmetries_discrete`` or ``symmetries_continuous``), its ``name`` is the
        entry's ``name`` or ``obj_<id:06d>``.
    """
    models_dir = os.fspath(models_dir)
    if not os.path.isdir(models_dir):
        raise DatasetFormatError(models_dir, "models folder not found")
    info_path = os.path.join(models_dir, "models_info.json")
    info = read_models_info(info_path)
    if not info:
        raise DatasetFormatError(info_path, "lists no object")
    ids = sorted(info) if obj_ids is None else [int(o) for o in obj_ids]
    unknown = sorted(set(ids) - set(info))
    if unknown:
        raise DatasetFormatError(info_path, f"unknown object ids {unknown}; known: {sorted(info)}")
    models, entries, files = {}, {}, {}
    for obj_id in ids:
        entry = info[obj_id]
        _check_symmetries(entry, obj_id, info_path)
        path = os.path.join(models_dir, f"obj_{obj_id:06d}.ply")
        m = _read_mesh(path, obj_id, float(entry["diameter"]), info_path)
        name = str(entry.get("name", m.name))
        models[obj_id] = ObjectModel(obj_id, name, m.vertices, m.faces, m.vertex_colors,
                                     has_symmetry(entry), m.diameter)
        entries[obj_id], files[obj_id] = entry, path
    return UserModels(models_dir, models, entries, files)


def _same_file(a: str, b: str) -> bool:
    return os.path.exists(b) and os.path.samefile(a, b)


def write_user_models(models_dir, user: UserModels) -> None:
    """Copy the user's PLY files (byte for byte) into a dataset's ``models_dir`` and merge their
    models_info.json entries into its ``models_info.json``. As with the library's
    :func:`~ssconv_jax.data.synth.meshes.write_models`, an id that already stands for another
    model there (another entry, or another PLY) is refused before anything is written
    (DatasetFormatError naming the file)."""
    models_dir = os.fspath(models_dir)
    info_path = os.path.join(models_dir, "models_info.json")
    info = existing_models_info(info_path)
    blobs = {}
    for obj_id, src in user.files.items():
        key, dst = str(obj_id), os.path.join(models_dir, f"obj_{obj_id:06d}.ply")
        with open(src, "rb") as fh:
            blobs[obj_id] = fh.read()
        if key in info and not same_entry(info[key], user.entries[obj_id]):
            raise DatasetFormatError(info_path, f"object {key} is already another object; writing "
                                                "it would change the scenes written earlier: use "
                                                "another dataset root")
        if os.path.exists(dst) and not _same_file(src, dst):
            with open(dst, "rb") as fh:
                if fh.read() != blobs[obj_id]:
                    raise DatasetFormatError(dst, f"exists with another mesh than {src}; not "
                                                  "overwritten: use another dataset root")
    os.makedirs(models_dir, exist_ok=True)
    for obj_id, data in sorted(blobs.items()):
        dst = os.path.join(models_dir, f"obj_{obj_id:06d}.ply")
        if not _same_file(user.files[obj_id], dst):
            with open(dst, "wb") as fh:
                fh.write(data)
        info[str(obj_id)] = user.entries[obj_id]
    write_json(info_path, {k: info[k] for k in sorted(info, key=int)}, indent=2)
