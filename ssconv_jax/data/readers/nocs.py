"""Reader of the NOCS datasets (REAL275 / CAMERA25) and of our synthetic data in the same layout.

Layout (see notes/DATASETS.md)::

    root/camera/{train,val}/<5 digits>/<4 digits>_{color,coord,depth,mask}.png, _meta.txt
    root/real/{train,test}/scene_<N>/<4 digits>_{color,coord,depth,mask}.png, _meta.txt
    root/real/{train,test}/scene_<N>/<4 digits>_gt.json      (ours only: poses, no pickle)
    root/camera_full_depths/{train,val}/<5 digits>/<4 digits>_composed.png  (optional)
    root/gts/{val,real_test}/results_*.pkl                   (published GT; pickles, opt-in)
    root/obj_models/{real_train,real_test,...}/<model_name>.obj

Both folder spellings are read: NOCS's own ``real/`` and ``camera/``, and ``Real/`` and
``CAMERA/`` as the original SS-Conv, SPD and DualPoseNet lay them out. CAMERA frames take their
depth from the composed depth (real background + rendered objects, which the original trains
on) when ``camera_full_depths`` holds it, else from ``_depth.png``.

* color: RGB uint8. depth: uint16 millimetres (0 = missing), or 3-channel with value = G*256 + R
  (there 32001 marks "no depth", as the original's ``load_depth`` reads it).
* mask: uint8, pixel = instance id (1-based), 255 = background (3-channel masks: the R channel).
* coord: uint8 RGB, NOCS = RGB / 255 with the z channel flipped (z = 1 - B/255). Pixels outside
  the objects are 0 in the png (so z decodes to 1 there): only pixels inside a mask mean anything.
* meta.txt: ``inst_id class_id model_name`` (real) or ``inst_id class_id synset model_id``
  (camera), one line per instance; class 0 = distractor.
* pose sRT (4, 4): camera point = s R (nocs - 0.5) + t, s = the metric box diagonal (metres);
  scales (3,) = normalised box extents (||scales|| = 1), metric box size = s * scales.

Every malformed file raises :class:`DatasetFormatError` naming the file.
"""

from __future__ import annotations

import glob
import io
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image

from ssconv_jax.data.batching import choose_indices
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.nocs_pickles import load_pickle
from ssconv_jax.data.sample import (
    EmptySampleError,
    as_matrix,
    check_choice,
    check_frame_sizes,
    check_intrinsics,
    check_png_chunks,
    read_json,
)

#: class names by NOCS class id (0 = background / distractor)
NOCS_CLASSES = ("BG", "bottle", "bowl", "camera", "can", "laptop", "mug")
#: the object class ids: bottle, bowl, camera, can, laptop, mug
NOCS_CLASS_IDS = (1, 2, 3, 4, 5, 6)
#: classes symmetric about their y axis (the mug only when its handle is not visible)
NOCS_SYMMETRIC = (1, 2, 4)
NOCS_MUG = 6
NOCS_SUBSETS = ("real/train", "real/test", "camera/train", "camera/val")
NOCS_GT_SPLITS = ("val", "real_test")
#: the spellings of each source folder found in the wild (first: NOCS's own)
SOURCE_FOLDERS = {"real": ("real", "Real"), "camera": ("camera", "CAMERA")}
COMPOSED_DEPTH_DIR = "camera_full_depths"
#: value of a 3-channel (encoded) depth png where there is no depth (the original maps it to 0)
ENCODED_DEPTH_INVALID = 32001
REAL_INTRINSICS = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
CAMERA_INTRINSICS = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
NOCS_IMAGE_SIZE = (640, 480)  # width, height
MASK_BACKGROUND = 255

_FRAME_RE = re.compile(r"^(\d{4})_color\.png$")


def is_nocs_symmetric(class_id: int, handle_visible: bool = True) -> bool:
    """Whether NOCS class ``class_id`` is treated as continuously symmetric about its y axis (labels
    canonicalised, IoU maximised over y rotations, rotation error between the y axes): bottle,
    bowl and can always; the mug only when its handle is not visible (``handle_visible=False``)."""
    return int(class_id) in NOCS_SYMMETRIC or (int(class_id) == NOCS_MUG and not handle_visible)


@dataclass(frozen=True)
class NocsInstance:
    """One line of a ``_meta.txt``: ``model_name`` is the real model name, or the camera model id
    (then ``synset`` holds the ShapeNet synset; None for real data)."""

    inst_id: int
    class_id: int
    model_name: str
    synset: str | None = None


@dataclass(frozen=True)
class NocsGT:
    """Our ``_gt.json``: per annotated instance (class_id > 0, meta.txt order) the pose and size.

    Attributes: inst_ids, class_ids (n,) int; model_names (n,) str; RTs (n, 4, 4) float64 sRT;
    scales (n, 3) float64; handle_visible (n,) bool; visib_fract (n,) float64 (NaN: unknown,
    null in the file); intrinsics (3, 3) float64; depth_unit_m float.
    """

    inst_ids: np.ndarray
    class_ids: np.ndarray
    model_names: tuple
    RTs: np.ndarray
    scales: np.ndarray
    handle_visible: np.ndarray
    visib_fract: np.ndarray
    intrinsics: np.ndarray
    depth_unit_m: float


@dataclass
class NocsFrame:
    """One RGB-D frame with its instances.

    Attributes:
        prefix: path without the ``_color.png`` suffix (``.../scene_1/0000``).
        color: (H, W, 3) uint8 RGB. depth_m: (H, W) float32 metres, 0 = missing.
        mask: (H, W) uint8 instance ids, 255 = background.
        coord: (H, W, 3) float32 NOCS in [0, 1] (z flipped back), or None without a coord png.
        instances: the meta.txt lines. K: (3, 3) float64 intrinsics.
        gt: our ``_gt.json`` or None (published data: poses are in the gts pickles).
    """

    prefix: str
    color: np.ndarray
    depth_m: np.ndarray
    mask: np.ndarray
    coord: np.ndarray | None
    instances: list
    K: np.ndarray
    gt: NocsGT | None

    @property
    def scene(self) -> str:
        return os.path.basename(os.path.dirname(self.prefix))

    @property
    def frame_id(self) -> int:
        return int(os.path.basename(self.prefix))

    def instance(self, inst_id: int) -> NocsInstance:
        for inst in self.instances:
            if inst.inst_id == int(inst_id):
                return inst
        known = [i.inst_id for i in self.instances]
        raise ValueError(f"inst_id: {inst_id} is not in {self.prefix}_meta.txt (ids {known})")


# ---------------------------------------------------------------------------------------------
# files


def _read_image(path: str, what: str) -> np.ndarray:

    if not os.path.isfile(path):
        raise DatasetFormatError(path, f"{what} image not found")
    with open(path, "rb") as fh:
        data = fh.read()
    check_png_chunks(data, path)  # PIL does not check the image data's checksums
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.array(im)
    except Exception as exc:  # PIL raises several types for bad files
        raise DatasetFormatError(path, f"cannot read {what} image: {exc}") from exc


def decode_depth(raw: np.ndarray, path: str | None = None) -> np.ndarray:
    """Depth png contents as (H, W) uint16 depth units: single channel as is; 3/4-channel
    encoded depth (some CAMERA frames) as G * 256 + R."""
    if raw.ndim == 3 and raw.shape[2] in (3, 4):
        if raw.dtype != np.uint8:
            raise DatasetFormatError(path, f"3-channel depth must be uint8, got {raw.dtype}")
        depth = (raw[..., 1].astype(np.uint16) << 8) | raw[..., 0].astype(np.uint16)
        depth[depth == ENCODED_DEPTH_INVALID] = 0
        return depth
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
        raise DatasetFormatError(path, f"expected a single-channel integer or 3-channel depth "
                                       f"image, got {raw.shape} {raw.dtype}")
    if raw.dtype.itemsize < 2:  # a visualisation, or saved at the wrong bit depth
        raise DatasetFormatError(path, f"8-bit single-channel depth image ({raw.dtype}): depth "
                                       "must be a 16-bit PNG (or 3-channel encoded); 8 bits "
                                       "cannot hold millimetres")
    if raw.min(initial=0) < 0 or raw.max(initial=0) > 65535:
        raise DatasetFormatError(path, "depth values outside the uint16 range")
    return raw.astype(np.uint16)


def decode_coord(raw: np.ndarray, path: str | None = None) -> np.ndarray:
    """Coord png (H, W, 3 or 4) uint8 -> (H, W, 3) float32 NOCS in [0, 1] with z = 1 - B/255."""
    if raw.ndim != 3 or raw.shape[2] not in (3, 4) or raw.dtype != np.uint8:
        raise DatasetFormatError(path, f"expected an RGB uint8 coord image, got {raw.shape} "
                                       f"{raw.dtype}")
    coord = raw[..., :3].astype(np.float32) / 255.0
    coord[..., 2] = 1.0 - coord[..., 2]
    return coord


def encode_coord(nocs: np.ndarray) -> np.ndarray:
    """Inverse of :func:`decode_coord`: (H, W, 3) NOCS in [0, 1] -> uint8 RGB (z flipped).
    Writers should zero the pixels outside objects afterwards, as the published pngs do."""
    c = np.clip(np.asarray(nocs, np.float64), 0.0, 1.0).copy()
    c[..., 2] = 1.0 - c[..., 2]
    return np.round(c * 255.0).astype(np.uint8)


def read_meta(path: str) -> list[NocsInstance]:
    """``_meta.txt`` lines as :class:`NocsInstance` (3 fields: real, 4 fields: camera)."""
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "meta file not found")
    out, seen = [], set()
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) not in (3, 4):
                raise DatasetFormatError(path, f"line {n}: expected 'inst_id class_id model_name' "
                                               f"or 'inst_id class_id synset model_id', got "
                                               f"{line.strip()!r}")
            try:
                inst_id, class_id = int(fields[0]), int(fields[1])
            except ValueError:
                raise DatasetFormatError(path, f"line {n}: inst_id and class_id must be "
                                               f"integers, got {line.strip()!r}") from None
            if not 1 <= inst_id < MASK_BACKGROUND:
                raise DatasetFormatError(path, f"line {n}: inst_id {inst_id} outside 1..254")
            if not 0 <= class_id < len(NOCS_CLASSES):
                raise DatasetFormatError(path, f"line {n}: class_id {class_id} outside "
                                               f"0..{len(NOCS_CLASSES) - 1}")
            if inst_id in seen:
                raise DatasetFormatError(path, f"line {n}: duplicate inst_id {inst_id}")
            seen.add(inst_id)
            if len(fields) == 3:
                out.append(NocsInstance(inst_id, class_id, fields[2]))
            else:
                out.append(NocsInstance(inst_id, class_id, fields[3], synset=fields[2]))
    return out


def read_gt_json(path: str, instances: Sequence[NocsInstance] | None = None) -> NocsGT:
    """Our ``_gt.json``, checked for shapes and, given the frame's meta ``instances``, for
    agreement with them (same annotated instances in meta order, same classes and models)."""
    d = read_json(path)
    if not isinstance(d, dict):
        raise DatasetFormatError(path, "expected a JSON object")
    keys = ("inst_ids", "class_ids", "model_names", "RTs", "scales", "handle_visible",
            "visib_fract", "intrinsics")
    missing = [k for k in keys if k not in d]
    if missing:
        raise DatasetFormatError(path, f"missing keys {missing}")
    n = len(d["inst_ids"]) if isinstance(d["inst_ids"], list) else -1
    for k in keys[:-1]:
        if not isinstance(d[k], list) or len(d[k]) != n:
            raise DatasetFormatError(path, f"{k}: expected a list of {n} entries (one per inst_id)")
    try:
        inst_ids = np.asarray(d["inst_ids"], np.int64).reshape(n)
        class_ids = np.asarray(d["class_ids"], np.int64).reshape(n)
    except (TypeError, ValueError):
        raise DatasetFormatError(path, "inst_ids / class_ids must be integers") from None
    RTs = as_matrix(d["RTs"], (n, 4, 4), path, "RTs")
    scales = as_matrix(d["scales"], (n, 3), path, "scales")
    # null: unknown (ground truth converted from published files, which do not record it)
    known = [v for v in d["visib_fract"] if v is not None]
    visib = np.full(n, np.nan)
    visib[[k for k, v in enumerate(d["visib_fract"]) if v is not None]] = \
        as_matrix(known, (len(known),), path, "visib_fract")
    K = check_intrinsics(as_matrix(d["intrinsics"], (3, 3), path, "intrinsics"), path, "intrinsics")
    if not all(isinstance(v, bool) for v in d["handle_visible"]):
        raise DatasetFormatError(path, "handle_visible: expected a list of booleans")
    unit = d.get("depth_unit_m", 0.001)
    if isinstance(unit, bool) or not isinstance(unit, (int, float)) or not 0 < unit < math.inf:
        raise DatasetFormatError(path, f"depth_unit_m: expected a finite number > 0, got {unit!r}")
    if n and not np.allclose(RTs[:, 3], [0.0, 0.0, 0.0, 1.0]):
        raise DatasetFormatError(path, "RTs: last row of every sRT must be (0, 0, 0, 1)")
    gt = NocsGT(inst_ids=inst_ids, class_ids=class_ids,
                model_names=tuple(str(m) for m in d["model_names"]), RTs=RTs, scales=scales,
                handle_visible=np.asarray(d["handle_visible"], bool), visib_fract=visib,
                intrinsics=K, depth_unit_m=float(unit))
    if instances is not None:
        # the annotated meta.txt instances (class_id > 0) in meta order; converted ground truth
        # may leave some out (not visible, too few depth pixels, a failed fit)
        annotated = [i for i in instances if i.class_id > 0]
        order = {i.inst_id: k for k, i in enumerate(annotated)}
        pos = [order.get(i, -1) for i in inst_ids.tolist()]
        if min(pos, default=0) < 0 or pos != sorted(set(pos)):
            raise DatasetFormatError(path, f"inst_ids {inst_ids.tolist()} are not meta.txt "
                                           f"instances with class_id > 0 in meta order "
                                           f"{[i.inst_id for i in annotated]}")
        annotated = [annotated[k] for k in pos]
        for inst, c, m in zip(annotated, class_ids.tolist(), gt.model_names, strict=True):
            if inst.class_id != c or inst.model_name != m:
                raise DatasetFormatError(path, f"instance {inst.inst_id}: class/model ({c}, {m!r})"
                                               f" differ from meta.txt ({inst.class_id}, "
                                               f"{inst.model_name!r})")
    return gt


def default_intrinsics(source: str) -> np.ndarray:
    """The published intrinsics of ``source`` "real" or "camera" (a copy)."""
    check_choice("source", source, ("real", "camera"))
    return (REAL_INTRINSICS if source == "real" else CAMERA_INTRINSICS).copy()


def _source_of(prefix: str) -> str | None:
    parts = os.path.normpath(os.path.abspath(prefix)).split(os.sep)
    if len(parts) < 4:
        return None
    return next((src for src, names in SOURCE_FOLDERS.items() if parts[-4] in names), None)


def subset_dir(root, subset: str) -> str:
    """The folder of ``subset`` ("real/train", ...) under ``root`` in whichever spelling exists
    (``real/`` or ``Real/``, ``camera/`` or ``CAMERA/``); DatasetFormatError when none does."""
    check_choice("subset", subset, NOCS_SUBSETS)
    source, split = subset.split("/")
    tried = [os.path.join(os.fspath(root), name, split) for name in SOURCE_FOLDERS[source]]
    for path in tried:
        if os.path.isdir(path):
            return path
    raise DatasetFormatError(tried[0], f"subset folder not found (also tried {tried[1:]})")


def composed_depth_path(root, subset: str, prefix: str) -> str | None:
    """``root/camera_full_depths/<split>/<scene>/<frame>_composed.png`` of a CAMERA frame
    ``prefix`` when that file exists, else None (also for real subsets)."""
    source, split = subset.split("/")
    if source != "camera":
        return None
    scene, frame = os.path.basename(os.path.dirname(prefix)), os.path.basename(prefix)
    path = os.path.join(os.fspath(root), COMPOSED_DEPTH_DIR, split, scene, frame + "_composed.png")
    return path if os.path.isfile(path) else None


def read_frame(prefix, intrinsics=None, source: str | None = None,
               depth_path: str | None = None) -> NocsFrame:
    """Read the frame ``<prefix>_{color,depth,mask,coord}.png``, ``_meta.txt`` (and ``_gt.json``).

    Args:
        prefix: the path without the suffixes, e.g. ``root/real/test/scene_1/0000``.
        intrinsics: (3, 3) to use; default: ``_gt.json``'s, else the published intrinsics of
            ``source`` ("real" / "camera"; default: the ``real`` / ``camera`` folder the frame
            lies in).
        depth_path: the depth png to read instead of ``<prefix>_depth.png`` (the composed
            CAMERA depth).
    """
    prefix = os.fspath(prefix)
    instances = read_meta(prefix + "_meta.txt")
    color_path = prefix + "_color.png"
    color = _read_image(color_path, "color")
    if color.ndim == 2:
        color = np.repeat(color[..., None], 3, axis=2)
    if color.ndim != 3 or color.shape[2] not in (3, 4) or color.dtype != np.uint8:
        raise DatasetFormatError(color_path, f"expected an RGB uint8 image, got {color.shape} "
                                             f"{color.dtype}")
    color = np.ascontiguousarray(color[..., :3])
    hw = color.shape[:2]
    depth_path = os.fspath(depth_path) if depth_path is not None else prefix + "_depth.png"
    depth = decode_depth(_read_image(depth_path, "depth"), depth_path)
    mask_path = prefix + "_mask.png"
    mask = _read_image(mask_path, "mask")
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise DatasetFormatError(mask_path, f"expected a uint8 mask, got {mask.shape} {mask.dtype}")
    coord_path = prefix + "_coord.png"
    coord = decode_coord(_read_image(coord_path, "coord"), coord_path) \
        if os.path.isfile(coord_path) else None
    sizes = {"color": (color_path, hw), "depth": (depth_path, depth.shape),
             "mask": (mask_path, mask.shape)}
    if coord is not None:
        sizes["coord"] = (coord_path, coord.shape)
    check_frame_sizes(sizes)  # the error names the image whose size the others do not share
    ids = set(np.unique(mask).tolist()) - {MASK_BACKGROUND}
    unknown = sorted(ids - {i.inst_id for i in instances})
    if unknown:
        raise DatasetFormatError(mask_path, f"instance ids {unknown} are not in {prefix}_meta.txt")
    gt_path = prefix + "_gt.json"
    gt = read_gt_json(gt_path, instances) if os.path.isfile(gt_path) else None
    if intrinsics is not None:
        K = np.asarray(intrinsics, np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsics: expected shape (3, 3), got {K.shape}")
    elif gt is not None:
        K = gt.intrinsics
    else:
        if source is None:
            source = _source_of(prefix)
        if source is None:
            raise ValueError(f"intrinsics: {prefix} is neither under a 'real' nor a 'camera' "
                             "folder and has no _gt.json; pass intrinsics")
        K = default_intrinsics(source)
    unit = gt.depth_unit_m if gt is not None else 0.001
    depth_m = depth.astype(np.float32) * np.float32(unit)
    return NocsFrame(prefix=prefix, color=color, depth_m=depth_m, mask=mask, coord=coord,
                     instances=instances, K=K, gt=gt)


def instance_points(frame: NocsFrame, inst_id: int, n_points: int | None = None,
                    rng: np.random.Generator | None = None) -> dict:
    """The observed cloud of one instance: its mask pixels with valid depth, back-projected.

    Args:
        n_points: rows to return (without replacement when there are enough pixels, else every
            pixel once followed by draws with replacement); None: every valid pixel, in image order.
        rng: numpy Generator (required when ``n_points`` is given).

    Returns a dict: points (n, 3) float32 camera-frame metres, colors (n, 3) float32 in [0, 1],
    nocs (n, 3) float32 centred (coord - 0.5) or None without a coord png, pixels (n, 2) int32
    (row, column), n_pixels (the number of distinct valid pixels).
    """
    frame.instance(inst_id)  # raises for ids not in meta.txt
    rows, cols = np.nonzero((frame.mask == int(inst_id)) & (frame.depth_m > 0))
    if len(rows) == 0:
        raise EmptySampleError(frame.prefix + "_mask.png", f"instance {inst_id} has no pixel "
                                                           "with valid depth")
    n_pixels = len(rows)
    if n_points is not None:
        if rng is None:
            raise ValueError("rng: a numpy Generator is required when n_points is given")
        idx, _ = choose_indices(n_pixels, int(n_points), rng)
        rows, cols = rows[idx], cols[idx]
    K = frame.K
    z = frame.depth_m[rows, cols].astype(np.float64)
    x = (cols - K[0, 2]) * z / K[0, 0]
    y = (rows - K[1, 2]) * z / K[1, 1]
    return {
        "points": np.stack([x, y, z], axis=1).astype(np.float32),
        "colors": frame.color[rows, cols].astype(np.float32) / 255.0,
        "nocs": None if frame.coord is None else frame.coord[rows, cols] - np.float32(0.5),
        "pixels": np.stack([rows, cols], axis=1).astype(np.int32),
        "n_pixels": n_pixels,
    }


# ---------------------------------------------------------------------------------------------
# datasets


class FrameSequence(Sequence):
    """The frames of one scene in frame order, read lazily (``len``, indexing, iteration)."""

    def __init__(self, prefixes: list, source: str | None = None, depths: list | None = None):
        self.prefixes = list(prefixes)
        self.source = source
        self.depths = list(depths) if depths is not None else [None] * len(self.prefixes)

    def __len__(self) -> int:
        return len(self.prefixes)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return FrameSequence(self.prefixes[i], self.source, self.depths[i])
        return read_frame(self.prefixes[i], source=self.source, depth_path=self.depths[i])


def _scene_key(name: str):
    digits = re.sub(r"\D", "", name)
    return (int(digits) if digits else -1, name)


class NocsDataset:
    """The frames of one subset of a NOCS root (published or ours).

    Args:
        root: dataset root (holds ``real/`` or ``Real/``, ``camera/`` or ``CAMERA/``, ...).
        subset: ``"real/train"``, ``"real/test"``, ``"camera/train"`` or ``"camera/val"``.
        scenes: keep only these scene folder names (default: all).

    ``ds[i]`` reads frame i as a :class:`NocsFrame` (scenes in numeric order, frames in id order);
    the intrinsics are the subset's published ones unless a frame's ``_gt.json`` gives others;
    CAMERA frames read the composed depth where it exists (:func:`composed_depth_path`).
    """

    def __init__(self, root, subset: str = "real/test", scenes=None):
        check_choice("subset", subset, NOCS_SUBSETS)
        self.root = os.fspath(root)
        self.subset = subset
        self.source = subset.split("/")[0]
        self.dir = subset_dir(self.root, subset)
        pattern = re.compile(r"^scene_\d+$" if self.source == "real" else r"^\d{5}$")
        found = sorted((d for d in os.listdir(self.dir)
                        if pattern.match(d) and os.path.isdir(os.path.join(self.dir, d))),
                       key=_scene_key)
        if scenes is not None:
            scenes = [str(s) for s in scenes]
            unknown = sorted(set(scenes) - set(found))
            if unknown:
                raise DatasetFormatError(self.dir, f"scenes {unknown} not found; found {found}")
            found = [s for s in found if s in scenes]
        self._scenes: dict[str, list[str]] = {}
        for scene in found:
            sdir = os.path.join(self.dir, scene)
            ids = sorted(int(m.group(1)) for m in map(_FRAME_RE.match, os.listdir(sdir)) if m)
            if ids:
                self._scenes[scene] = [os.path.join(sdir, f"{i:04d}") for i in ids]
        if not self._scenes:
            raise DatasetFormatError(self.dir, "no frames (<scene>/<4 digits>_color.png) found")
        self.index = [p for s in self._scenes.values() for p in s]
        self._depth = {p: composed_depth_path(self.root, subset, p) for p in self.index}

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> NocsFrame:
        return read_frame(self.index[i], source=self.source, depth_path=self._depth[self.index[i]])

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def scenes(self) -> list[str]:
        """Scene folder names, in numeric order."""
        return list(self._scenes)

    def sequence(self, scene: str) -> FrameSequence:
        """The frames of ``scene`` in frame order (for tracking)."""
        if scene not in self._scenes:
            raise KeyError(f"scene: {scene!r} not in {self.dir} (scenes {self.scenes()})")
        return FrameSequence(self._scenes[scene], self.source,
                             [self._depth[p] for p in self._scenes[scene]])


# ---------------------------------------------------------------------------------------------
# published ground truth (pickles) and pose recovery


def load_published_gts(root, split: str = "real_test", allow_pickle: bool = False) -> list[dict]:
    """The published ``<root>/gts/<split>/results_*.pkl`` files (sorted by name), as dicts.

    Unpickling runs arbitrary code embedded in the file, so this refuses unless
    ``allow_pickle=True`` is passed explicitly: only do that for files from a source you trust.
    """
    check_choice("split", split, NOCS_GT_SPLITS)
    folder = os.path.join(os.fspath(root), "gts", split)
    if allow_pickle is not True:
        raise ValueError(f"allow_pickle: {folder}/results_*.pkl are Python pickles, and unpickling "
                         "runs arbitrary code from the file. Pass allow_pickle=True only if you "
                         "trust their source.")

    paths = sorted(glob.glob(os.path.join(glob.escape(folder), "results_*.pkl")))
    if not paths:
        raise DatasetFormatError(folder, "no results_*.pkl files found")
    return [load_pickle(path, allow_pickle=True) for path in paths]


def umeyama_similarity(src, dst):
    """Least-squares similarity (Umeyama 1991): s, R, t minimising sum ||dst - (s R src + t)||^2.

    Args: src, dst (N, 3) corresponding points (e.g. centred NOCS and back-projected depth).
    Returns: sRT (4, 4) float64 (upper 3x3 = s R, last column t), so ``s = ||sRT[:3, 0]||``.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src, dst: expected two (N, 3) arrays, got {src.shape}, {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var_s = (a ** 2).sum() / len(src)
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    if var_s <= 0 or S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("src: points are degenerate (fewer than 3 non-collinear points)")
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var_s)
    out = np.eye(4)
    out[:3, :3] = s * R
    out[:3, 3] = mu_d - s * R @ mu_s
    return out
