"""Reader of datasets in the BOP layout (LineMOD ``lm``, LineMOD-Occluded ``lmo``, and the
synthetic datasets of :mod:`ssconv_jax.data.synth.bop_scenes`).

Layout (see notes/DATASETS.md)::

    root/camera.json                      (optional here: per-image intrinsics are authoritative)
    root/models/models_info.json          diameter, min/size (mm), symmetries_*
    root/models/obj_000001.ply            mm
    root/<split>/<scene:06d>/rgb/<im:06d>.png, depth/<im:06d>.png
    root/<split>/<scene:06d>/mask/<im:06d>_<gt:06d>.png, mask_visib/...
    root/<split>/<scene:06d>/scene_camera.json, scene_gt.json, scene_gt_info.json

JSON keys are strings of integers, rotations 9 numbers row-major, translations in mm, depth
value * depth_scale = mm. Every problem raises :class:`DatasetFormatError` naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.sample import (
    ObjectDataset,
    ObjectModelInfo,
    ObjectSample,
    as_matrix,
    check_choice,
    check_depth_scale,
    check_intrinsics,
    check_rotation,
    int_keyed,
    make_sample,
    read_json,
    read_ply_vertices_mm,
    read_png,
)


@dataclass(frozen=True)
class BopAnnotation:
    """One entry of a ``scene_gt.json``: pose R (3, 3), t (3,) metres."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray


def read_models_info(path: str) -> dict[int, dict]:
    """``models_info.json`` as {obj_id: entry}; every entry must have a positive ``diameter``."""
    info = int_keyed(read_json(path), path, "models_info")
    for obj_id, entry in info.items():
        if not isinstance(entry, dict) or "diameter" not in entry:
            raise DatasetFormatError(path, f"object {obj_id}: missing key 'diameter'")
        try:
            d = float(entry["diameter"])
        except (TypeError, ValueError):
            raise DatasetFormatError(path, f"object {obj_id}: diameter is not a number") from None
        if not d > 0:
            raise DatasetFormatError(path, f"object {obj_id}: diameter must be > 0, got {d}")
    return info


def has_symmetry(models_info_entry: dict) -> bool:
    """Whether a BOP ``models_info.json`` entry declares any (discrete or continuous) symmetry
    (``symmetries_continuous`` / ``symmetries_discrete`` non-empty)."""
    return (bool(models_info_entry.get("symmetries_continuous"))
            or bool(models_info_entry.get("symmetries_discrete")))


def read_scene_gt(path: str, scene_id: int) -> dict[int, list[BopAnnotation]]:
    """``scene_gt.json`` as {im_id: [annotation, ...]} with checked shapes."""
    raw = int_keyed(read_json(path), path, "scene_gt")
    out = {}
    for im_id, entries in raw.items():
        if not isinstance(entries, list):
            raise DatasetFormatError(path, f"image {im_id}: expected a list of annotations")
        anns = []
        for gt_id, e in enumerate(entries):
            where = f"image {im_id}, annotation {gt_id}"
            if not isinstance(e, dict):
                raise DatasetFormatError(path, f"{where}: expected an object")
            for key in ("cam_R_m2c", "cam_t_m2c", "obj_id"):
                if key not in e:
                    raise DatasetFormatError(path, f"{where}: missing key {key!r}")
            R = as_matrix(e["cam_R_m2c"], (3, 3), path, f"{where}: cam_R_m2c")
            check_rotation(R, path, f"{where}: cam_R_m2c")
            t = as_matrix(e["cam_t_m2c"], (3,), path, f"{where}: cam_t_m2c") / 1000.0
            try:
                obj_id = int(e["obj_id"])
            except (TypeError, ValueError):
                raise DatasetFormatError(path, f"{where}: obj_id is not an integer") from None
            anns.append(BopAnnotation(scene_id, im_id, gt_id, obj_id, R, t))
        out[im_id] = anns
    return out


def read_scene_camera(path: str) -> dict[int, tuple[np.ndarray, float]]:
    """``scene_camera.json`` as {im_id: (K (3, 3), depth_scale)}."""
    raw = int_keyed(read_json(path), path, "scene_camera")
    out = {}
    for im_id, e in raw.items():
        if not isinstance(e, dict) or "cam_K" not in e:
            raise DatasetFormatError(path, f"image {im_id}: missing key 'cam_K'")
        K = as_matrix(e["cam_K"], (3, 3), path, f"image {im_id}: cam_K")
        check_intrinsics(K, path, f"image {im_id}: cam_K")
        out[im_id] = (K, check_depth_scale(e.get("depth_scale", 1.0), path, f"image {im_id}"))
    return out


class BopDataset(ObjectDataset):
    """Annotated objects of one split of a BOP dataset, as :class:`ObjectSample`.

    Args:
        root: dataset root (holds ``models/`` and the split folders).
        split: split folder name (``test``, ``train``, ``train_pbr``, ...).
        obj_ids: keep only these objects (default: all annotated ones).
        scene_ids: keep only these scenes (default: all folders of the split).
        mask: ``"visib"`` (mask_visib, default) or ``"full"`` (mask) for segmentation.
        min_visib_fract: drop annotations whose ``visib_fract`` (scene_gt_info.json) is lower.
        on_empty: what iteration does with an annotation whose mask selects no valid depth:
            ``"raise"`` (default) or ``"skip"``. Indexing always raises :class:`EmptySampleError`.
    """

    def __init__(self, root, split: str = "test", obj_ids=None, scene_ids=None,
                 mask: str = "visib", min_visib_fract: float = 0.0, on_empty: str = "raise"):
        check_choice("mask", mask, ("visib", "full"))
        check_choice("on_empty", on_empty, ("raise", "skip"))
        self.root = os.fspath(root)
        self.split = split
        self.mask_kind = mask
        self.on_empty = on_empty
        self.models_dir = os.path.join(self.root, "models")
        self.models_info = read_models_info(os.path.join(self.models_dir, "models_info.json"))
        if obj_ids is not None:
            obj_ids = [int(o) for o in obj_ids]
            unknown = sorted(set(obj_ids) - set(self.models_info))
            if unknown:
                raise DatasetFormatError(
                    os.path.join(self.models_dir, "models_info.json"),
                    f"unknown object ids {unknown}; known: {sorted(self.models_info)}")
        split_dir = os.path.join(self.root, split)
        if not os.path.isdir(split_dir):
            raise DatasetFormatError(split_dir, "split folder not found")
        if scene_ids is None:
            scene_ids = sorted(int(d) for d in os.listdir(split_dir)
                               if d.isdigit() and os.path.isdir(os.path.join(split_dir, d)))
            if not scene_ids:
                raise DatasetFormatError(split_dir, "no scene folders (000001, ...) found")
        self._gt: dict[int, dict[int, list[BopAnnotation]]] = {}
        self._cam: dict[int, dict] = {}
        self.index: list[BopAnnotation] = []
        for scene_id in scene_ids:
            sdir = self.scene_dir(int(scene_id))
            gt_path = os.path.join(sdir, "scene_gt.json")
            gts = read_scene_gt(gt_path, int(scene_id))
            cams = read_scene_camera(os.path.join(sdir, "scene_camera.json"))
            info = None
            if min_visib_fract > 0:
                info_path = os.path.join(sdir, "scene_gt_info.json")
                info = int_keyed(read_json(info_path), info_path, "scene_gt_info")
            for im_id, anns in sorted(gts.items()):
                if im_id not in cams:
                    raise DatasetFormatError(os.path.join(sdir, "scene_camera.json"),
                                             f"no entry for image {im_id}")
                for a in anns:
                    if a.obj_id not in self.models_info:
                        raise DatasetFormatError(gt_path, f"image {im_id}: unknown obj_id "
                                                          f"{a.obj_id} (not in models_info.json)")
                    if obj_ids is not None and a.obj_id not in obj_ids:
                        continue
                    if info is not None and _visib(info, im_id, a.gt_id, sdir) < min_visib_fract:
                        continue
                    self.index.append(a)
            self._gt[int(scene_id)] = gts
            self._cam[int(scene_id)] = cams
        self._models: dict[int, ObjectModelInfo] = {}

    def scene_dir(self, scene_id: int) -> str:
        return os.path.join(self.root, self.split, f"{int(scene_id):06d}")

    def model(self, obj_id: int) -> ObjectModelInfo:
        """The object's model points (vertices, metres), diameter (metres) and symmetry."""
        obj_id = int(obj_id)
        if obj_id not in self._models:
            if obj_id not in self.models_info:
                raise DatasetFormatError(os.path.join(self.models_dir, "models_info.json"),
                                         f"unknown object id {obj_id}")
            entry = self.models_info[obj_id]
            pts = read_ply_vertices_mm(os.path.join(self.models_dir, f"obj_{obj_id:06d}.ply"))
            pts.setflags(write=False)
            self._models[obj_id] = ObjectModelInfo(obj_id, pts, float(entry["diameter"]) / 1000.0,
                                                   has_symmetry(entry))
        return self._models[obj_id]

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float]:
        """(K (3, 3), depth_scale) of an image."""
        return self._cam[int(scene_id)][int(im_id)]

    def annotations(self, scene_id: int, im_id: int) -> list[BopAnnotation]:
        return self._gt[int(scene_id)][int(im_id)]

    def image_paths(self, scene_id: int, im_id: int) -> dict[str, str]:
        sdir = self.scene_dir(scene_id)
        return {"rgb": os.path.join(sdir, "rgb", f"{im_id:06d}.png"),
                "depth": os.path.join(sdir, "depth", f"{im_id:06d}.png")}

    def mask_path(self, scene_id: int, im_id: int, gt_id: int, kind: str | None = None) -> str:
        folder = "mask_visib" if (kind or self.mask_kind) == "visib" else "mask"
        return os.path.join(self.scene_dir(scene_id), folder, f"{im_id:06d}_{gt_id:06d}.png")

    def read_frame(self, scene_id: int, im_id: int) -> dict:
        """All of an image: rgb (H, W, 3) uint8, depth (H, W) uint16, K, depth_scale,
        annotations, masks and masks_visib (lists of (H, W) bool, one per annotation)."""
        paths = self.image_paths(scene_id, im_id)
        K, scale = self.camera(scene_id, im_id)
        anns = self.annotations(scene_id, im_id)
        return {
            "rgb": read_png(paths["rgb"], "rgb"), "depth": read_png(paths["depth"], "depth"),
            "K": K, "depth_scale": scale, "annotations": anns,
            "masks": [read_png(self.mask_path(scene_id, im_id, a.gt_id, "full"), "mask")
                      for a in anns],
            "masks_visib": [read_png(self.mask_path(scene_id, im_id, a.gt_id, "visib"), "mask")
                            for a in anns],
        }

    def __getitem__(self, i: int) -> ObjectSample:
        a = self.index[i]
        paths = self.image_paths(a.scene_id, a.im_id)
        rgb = read_png(paths["rgb"], "rgb")
        depth = read_png(paths["depth"], "depth")
        mpath = self.mask_path(a.scene_id, a.im_id, a.gt_id)
        mask = read_png(mpath, "mask")
        K, scale = self.camera(a.scene_id, a.im_id)
        return make_sample(rgb, depth, mask, K, scale, a.R, a.t, self.model(a.obj_id),
                           a.scene_id, a.im_id, a.gt_id, mpath, rgb_path=paths["rgb"],
                           depth_path=paths["depth"])


def _visib(info: dict, im_id: int, gt_id: int, sdir: str) -> float:
    path = os.path.join(sdir, "scene_gt_info.json")
    try:
        return float(info[im_id][gt_id]["visib_fract"])
    except (KeyError, IndexError, TypeError, ValueError):
        raise DatasetFormatError(path, f"image {im_id}, annotation {gt_id}: missing "
                                       f"'visib_fract'") from None
