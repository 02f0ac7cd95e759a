"""Reader of datasets in the BOP layout (LineMOD ``lm``, LineMOD-Occluded ``lmo``, and the
synthetic datasets of :mod:`ssconv_jax.data.synth.bop_scenes`).

Layout (see notes/DATASETS.md)::

    root/camera.json                      (optional here: per-image intrinsics are authoritative)
    root/models/models_info.json          diameter, min/size (mm), symmetries_*
    root/models/obj_000001.ply            mm
    root/<split>/<scene:06d>/rgb/<im:06d>.png, depth/<im:06d>.png  (extensions: see below)
    root/<split>/<scene:06d>/mask/<im:06d>_<gt:06d>.png, mask_visib/...
    root/<split>/<scene:06d>/scene_camera.json, scene_gt.json, scene_gt_info.json

JSON keys are strings of integers, rotations 9 numbers row-major, translations in mm, depth
value * depth_scale = mm. Every problem raises :class:`DatasetFormatError` naming the file.

bop_toolkit's rules (``bop_toolkit_lib/dataset_params.py``) followed here:

- image extensions (:func:`image_candidates`): RGB is ``.png``, but ``.jpg`` in every ``*_pbr``
  split; ITODD (``itodd``) has ``gray/*.tif`` instead of ``rgb/`` and ``depth/*.tif``. Where the
  rule's file is absent, the other extensions (png, jpg, tif) are tried, so a release that
  differs (HANDAL ships jpg although the toolkit's table says png) still reads.
- ``test_targets_bop19.json`` at the root restricts a ``test*`` split to the BOP targets.
- ``min_visib_fract``: annotations less visible (``scene_gt_info.json``) are skipped (the BOP
  evaluation uses 0.1); :attr:`BopDataset.counts` reports how many.
- symmetric objects (ADD-S): bop_toolkit's fixed per-dataset lists (:data:`BOP_SYMMETRIC_IDS`)
  for the datasets it knows (by folder name; ``lm`` / ``lmo`` also by their models' diameters),
  else ``models_info.json``'s symmetries.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from PIL import Image

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.linemod_meta import is_linemod_models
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

#: bop_toolkit's ``symmetric_obj_ids`` (``dataset_params.get_model_params``), by dataset folder
#: name: its evaluation scores these with ADI (ADD-S) whatever ``models_info.json`` says. The
#: DenseFusion / SS-Conv LineMOD protocol uses only eggbox and glue, (10, 11) (pass
#: ``symmetric_ids=(10, 11)`` to reproduce it on BOP ``lm``).
BOP_SYMMETRIC_IDS: dict[str, tuple[int, ...]] = {
    "lm": (3, 7, 10, 11),
    "lmo": (10, 11),
    "tless": tuple(range(1, 31)),
    "tudl": (),
    "tyol": (3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 15, 16, 17, 18, 19, 21),
    "ruapc": (8, 9, 12, 13),
    "icmi": (1, 2, 6),
    "icbin": (1,),
    "itodd": (2, 3, 4, 5, 7, 8, 9, 11, 12, 14, 17, 18, 19, 23, 24, 25, 27, 28),
    "hbs": (10, 12, 18, 29),
    "hb": (6, 10, 11, 12, 13, 14, 18, 24, 29),
    "ycbv": (1, 13, 14, 16, 18, 19, 20, 21),
    "hope": (),
    "handal": (26, 35, 36, 37, 38, 39, 40),
}

#: folder names of BOP's LineMOD datasets: their list applies only to LineMOD's own models
#: (checked by diameter), so that other objects written to a folder of that name keep the
#: symmetries of their models_info
LINEMOD_FOLDERS = ("lm", "lmo")

#: the file at the dataset root listing the BOP 2019+ test targets
TEST_TARGETS_FILE = "test_targets_bop19.json"

_IMAGE_EXTS = (".png", ".jpg", ".tif")


def dataset_name(root) -> str:
    """A BOP dataset's name as bop_toolkit uses it: the root folder's name (``lm``, ``lmo``)."""
    return os.path.basename(os.path.normpath(os.fspath(root)))


def image_candidates(dataset: str, split: str, modality: str) -> list[tuple[str, str]]:
    """(folder, extension) pairs to look for an image, bop_toolkit's rule first.

    ``modality`` is "colour" or "depth". The rule: colour ``rgb/*.png``, ``rgb/*.jpg`` in a
    ``*_pbr`` split (bop_toolkit: split_type "pbr"), ``gray/*.tif`` for ITODD; depth
    ``depth/*.png``, ``depth/*.tif`` for ITODD. The other extensions (and ``gray/`` for colour)
    follow as fall-backs, in that order."""
    check_choice("modality", modality, ("colour", "depth"))
    itodd = dataset.startswith("itodd")
    if modality == "depth":
        first = ("depth", ".tif" if itodd else ".png")
        folders = ("depth",)
    else:
        pbr = split == "pbr" or split.endswith("_pbr")
        first = ("gray", ".tif") if itodd else ("rgb", ".jpg" if pbr else ".png")
        folders = ("rgb", "gray")
    rest = [(f, e) for f in folders for e in _IMAGE_EXTS if (f, e) != first]
    return [first, *rest]


def find_image(scene_dir: str, im_id: int, candidates) -> str:
    """The first existing ``scene_dir/<folder>/<im_id:06d><ext>`` of ``candidates``; when none
    exists, a DatasetFormatError naming the rule's file and the others tried."""
    paths = [os.path.join(scene_dir, f, f"{int(im_id):06d}{e}") for f, e in candidates]
    for p in paths:
        if os.path.isfile(p):
            return p
    tried = ", ".join(os.path.relpath(p, scene_dir) for p in paths[1:])
    raise DatasetFormatError(paths[0], f"image not found (also looked for {tried})")


def read_image(path: str, kind: str) -> np.ndarray:
    """:func:`~ssconv_jax.data.sample.read_png` for PNG files; JPEG / TIFF (pbr RGB, ITODD gray
    and depth) decoded by PIL under the same rules: "rgb" -> (H, W, 3) uint8 (a grey image is
    repeated over the channels), "depth" -> (H, W) uint16 from a 16-bit integer image."""
    if path.lower().endswith(".png"):
        return read_png(path, kind)
    if not os.path.isfile(path):
        raise DatasetFormatError(path, f"{kind} image not found")
    try:
        with Image.open(path) as im:
            arr = np.array(im.convert("RGB") if kind == "rgb" and im.mode not in ("RGB", "L")
                           else im)
    except Exception as exc:  # PIL raises several types for bad files
        raise DatasetFormatError(path, f"cannot read {kind} image: {exc}") from exc
    if kind == "rgb":
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=2)
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
            raise DatasetFormatError(path, f"expected an 8-bit colour or grey image, got "
                                           f"{arr.shape} {arr.dtype}")
        return arr
    if kind == "depth":
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.integer) or arr.dtype.itemsize < 2:
            raise DatasetFormatError(path, f"expected a 16-bit single-channel integer depth "
                                           f"image, got {arr.shape} {arr.dtype}")
        if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
            raise DatasetFormatError(path, "depth values outside the uint16 range")
        return arr.astype(np.uint16)
    raise ValueError(f"kind: expected 'rgb' or 'depth' for a non-PNG image, got {kind!r}")


def read_test_targets(path: str) -> dict[tuple[int, int, int], int]:
    """``test_targets_bop19.json`` as {(scene_id, im_id, obj_id): inst_count}."""
    raw = read_json(path)
    if not isinstance(raw, list):
        raise DatasetFormatError(path, "expected a list of {scene_id, im_id, obj_id, inst_count}")
    out = {}
    for i, e in enumerate(raw):
        try:
            key = (int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"]))
            count = int(e["inst_count"])
        except (TypeError, KeyError, ValueError):
            raise DatasetFormatError(path, f"entry {i}: needs integer scene_id, im_id, obj_id "
                                           f"and inst_count") from None
        out[key] = count
    return out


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
        root: dataset root (holds ``models/`` and the split folders); its folder name is the
            dataset's name for bop_toolkit's per-dataset rules (``lm``, ``lmo``, ``itodd``, ...).
        split: split folder name (``test``, ``train``, ``train_pbr``, ...).
        obj_ids: keep only these objects (default: all annotated ones).
        scene_ids: keep only these scenes (default: all folders of the split).
        mask: ``"visib"`` (mask_visib, default) or ``"full"`` (mask) for segmentation.
        min_visib_fract: skip annotations whose ``visib_fract`` (scene_gt_info.json) is lower
            (default 0: all; bop_toolkit's evaluation uses 0.1).
        on_empty: what iteration does with an annotation whose mask selects no valid depth:
            ``"raise"`` (default) or ``"skip"``. Indexing always raises :class:`EmptySampleError`.
        symmetric_ids: the objects scored with ADD-S: None (default) = :data:`BOP_SYMMETRIC_IDS`
            of the dataset when bop_toolkit keeps a list for it (for ``lm`` / ``lmo`` only when
            the models are LineMOD's, by diameter: :data:`LINEMOD_FOLDERS`), else the objects whose
            ``models_info.json`` entry declares a symmetry; ``"models_info"`` = always the
            latter; a collection of ids = exactly those.
        test_targets: with a ``test_targets_bop19.json`` at the root and a ``test*`` split, read
            only its targets (default True; False reads every annotation).

    Attributes:
        counts: {"annotations": in scene_gt.json of the scenes read, "read": in the index,
        "other_objects": not in obj_ids, "below_min_visib": under min_visib_fract,
        "not_targeted": left out by the test targets} (the skipped annotations, by reason).
        symmetric_ids: the resolved set; symmetry_source: "symmetric_ids", "bop_toolkit" or
        "models_info". targets_path: the targets file used, or None.
    """

    def __init__(self, root, split: str = "test", obj_ids=None, scene_ids=None,
                 mask: str = "visib", min_visib_fract: float = 0.0, on_empty: str = "raise",
                 symmetric_ids=None, test_targets: bool = True):
        check_choice("mask", mask, ("visib", "full"))
        check_choice("on_empty", on_empty, ("raise", "skip"))
        if not 0.0 <= float(min_visib_fract) <= 1.0:
            raise ValueError(f"min_visib_fract: must be in [0, 1], got {min_visib_fract!r}")
        self.root = os.fspath(root)
        self.name = dataset_name(self.root)
        self.split = split
        self.mask_kind = mask
        self.on_empty = on_empty
        self.models_dir = os.path.join(self.root, "models")
        info_path = os.path.join(self.models_dir, "models_info.json")
        self.models_info = read_models_info(info_path)
        if obj_ids is not None:
            obj_ids = [int(o) for o in obj_ids]
            unknown = sorted(set(obj_ids) - set(self.models_info))
            if unknown:
                raise DatasetFormatError(info_path, f"unknown object ids {unknown}; known: "
                                                    f"{sorted(self.models_info)}")
        self.symmetric_ids, self.symmetry_source = self._resolve_symmetric(symmetric_ids)
        split_dir = os.path.join(self.root, split)
        if not os.path.isdir(split_dir):
            raise DatasetFormatError(split_dir, "split folder not found")
        if scene_ids is None:
            scene_ids = sorted(int(d) for d in os.listdir(split_dir)
                               if d.isdigit() and os.path.isdir(os.path.join(split_dir, d)))
            if not scene_ids:
                raise DatasetFormatError(split_dir, "no scene folders (000001, ...) found")
        targets_path = os.path.join(self.root, TEST_TARGETS_FILE)
        use_targets = test_targets and split.startswith("test") and os.path.isfile(targets_path)
        self.targets_path = targets_path if use_targets else None
        targets = read_test_targets(targets_path) if use_targets else None
        self.counts = {"annotations": 0, "read": 0, "other_objects": 0, "below_min_visib": 0,
                       "not_targeted": 0}
        self._gt: dict[int, dict[int, list[BopAnnotation]]] = {}
        self._cam: dict[int, dict] = {}
        self.index: list[BopAnnotation] = []
        for scene_id in scene_ids:
            self._read_scene(int(scene_id), obj_ids, float(min_visib_fract), targets)
        self.counts["read"] = len(self.index)
        self._models: dict[int, ObjectModelInfo] = {}

    def _resolve_symmetric(self, symmetric_ids) -> tuple[frozenset, str]:
        """(ids scored with ADD-S, where the list came from); see the class docstring."""
        if symmetric_ids is None and self.name in BOP_SYMMETRIC_IDS and (
                self.name not in LINEMOD_FOLDERS or is_linemod_models(self.models_info)):
            return frozenset(BOP_SYMMETRIC_IDS[self.name]), "bop_toolkit"
        if symmetric_ids is None or (isinstance(symmetric_ids, str)
                                     and symmetric_ids == "models_info"):
            return (frozenset(o for o, e in self.models_info.items() if has_symmetry(e)),
                    "models_info")
        if isinstance(symmetric_ids, str):
            raise ValueError(f"symmetric_ids: expected None, 'models_info' or object ids, got "
                             f"{symmetric_ids!r}")
        try:
            return frozenset(int(o) for o in symmetric_ids), "symmetric_ids"
        except (TypeError, ValueError):
            raise ValueError(f"symmetric_ids: expected None, 'models_info' or integer object "
                             f"ids, got {symmetric_ids!r}") from None

    def _read_scene(self, scene_id: int, obj_ids, min_visib_fract: float, targets) -> None:
        """Index the annotations of one scene that pass the object, visibility and target
        filters (counting the others in ``self.counts``)."""
        sdir = self.scene_dir(scene_id)
        gt_path = os.path.join(sdir, "scene_gt.json")
        gts = read_scene_gt(gt_path, scene_id)
        cams = read_scene_camera(os.path.join(sdir, "scene_camera.json"))
        info = None
        # scene_gt_info.json is read only when needed: visibility filter, or a target that names
        # fewer instances than the image annotates (the most visible ones are the targets)
        info_path = os.path.join(sdir, "scene_gt_info.json")
        if min_visib_fract > 0 or (targets is not None and os.path.isfile(info_path)):
            info = int_keyed(read_json(info_path), info_path, "scene_gt_info")
        for im_id, anns in sorted(gts.items()):
            if im_id not in cams:
                raise DatasetFormatError(os.path.join(sdir, "scene_camera.json"),
                                         f"no entry for image {im_id}")
            keep = []
            for a in anns:
                self.counts["annotations"] += 1
                if a.obj_id not in self.models_info:
                    raise DatasetFormatError(gt_path, f"image {im_id}: unknown obj_id "
                                                      f"{a.obj_id} (not in models_info.json)")
                if obj_ids is not None and a.obj_id not in obj_ids:
                    self.counts["other_objects"] += 1
                elif (min_visib_fract > 0
                      and _visib(info, im_id, a.gt_id, sdir) < min_visib_fract):
                    self.counts["below_min_visib"] += 1
                elif targets is not None and (scene_id, im_id, a.obj_id) not in targets:
                    self.counts["not_targeted"] += 1
                else:
                    keep.append(a)
            if targets is not None:
                keep = self._top_instances(keep, targets, info, sdir)
            self.index.extend(keep)
        self._gt[scene_id] = gts
        self._cam[scene_id] = cams

    def _top_instances(self, anns, targets, info, sdir) -> list[BopAnnotation]:
        """Of each target's annotations, the ``inst_count`` most visible (bop_toolkit counts
        that many estimates per target); the rest are counted as not targeted."""
        by_obj: dict[int, list[BopAnnotation]] = {}
        for a in anns:
            by_obj.setdefault(a.obj_id, []).append(a)
        out = []
        for obj_id, group in by_obj.items():
            n = targets[(group[0].scene_id, group[0].im_id, obj_id)]
            if len(group) > n:
                if info is None:
                    raise DatasetFormatError(
                        os.path.join(sdir, "scene_gt_info.json"),
                        f"file not found: needed to choose the {n} targeted instance(s) of object "
                        f"{obj_id} among {len(group)} in image {group[0].im_id}")
                group = sorted(group, key=lambda a: -_visib(info, a.im_id, a.gt_id, sdir))[:n]
                self.counts["not_targeted"] += len(by_obj[obj_id]) - n
            out.extend(group)
        return sorted(out, key=lambda a: a.gt_id)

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
                                                   obj_id in self.symmetric_ids)
        return self._models[obj_id]

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float]:
        """(K (3, 3), depth_scale) of an image."""
        return self._cam[int(scene_id)][int(im_id)]

    def annotations(self, scene_id: int, im_id: int) -> list[BopAnnotation]:
        return self._gt[int(scene_id)][int(im_id)]

    def image_paths(self, scene_id: int, im_id: int) -> dict[str, str]:
        """{"rgb": colour (or ITODD gray) image, "depth": depth image} of an image, by
        bop_toolkit's extension rules (:func:`image_candidates`); DatasetFormatError naming the
        expected file when neither it nor a fall-back exists."""
        sdir = self.scene_dir(scene_id)
        return {"rgb": find_image(sdir, im_id, image_candidates(self.name, self.split, "colour")),
                "depth": find_image(sdir, im_id, image_candidates(self.name, self.split, "depth"))}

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
            "rgb": read_image(paths["rgb"], "rgb"), "depth": read_image(paths["depth"], "depth"),
            "K": K, "depth_scale": scale, "annotations": anns,
            "masks": [read_png(self.mask_path(scene_id, im_id, a.gt_id, "full"), "mask")
                      for a in anns],
            "masks_visib": [read_png(self.mask_path(scene_id, im_id, a.gt_id, "visib"), "mask")
                            for a in anns],
        }

    def __getitem__(self, i: int) -> ObjectSample:
        a = self.index[i]
        paths = self.image_paths(a.scene_id, a.im_id)
        rgb = read_image(paths["rgb"], "rgb")
        depth = read_image(paths["depth"], "depth")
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
