"""The per-object sample that every reader yields, and the pieces readers share: checked file
loading (PNG, JSON, YAML, PLY) and back-projection of masked depth to a camera-frame cloud."""

from __future__ import annotations

import io
import json
import math
import os
import zlib
from dataclasses import dataclass

import numpy as np
import trimesh
import yaml
from PIL import Image

from ssconv_jax.common.jsonio import int_keys
from ssconv_jax.data.io.errors import DatasetFormatError


@dataclass
class ObjectSample:
    """One annotated object in one RGB-D frame.

    Attributes:
        points: (N, 3) float32 segmented cloud, camera frame (OpenCV), metres.
        rgb: (N, 3) float32 colours of those points in [0, 1].
        pixels: (N, 2) int32 (row, column) of each point in the image.
        R: (3, 3) float32 model-to-camera rotation; t: (3,) float32 translation, metres.
        obj_id: object id. model_points: (M, 3) float32 model vertices, metres.
        diameter: model diameter, metres. symmetric: scored with ADD-S.
        scene_id, im_id, gt_id: where the annotation comes from (gt_id = index in the image's
            annotation list). K: (3, 3) float32 intrinsics of the image.
    """

    points: np.ndarray
    rgb: np.ndarray
    pixels: np.ndarray
    R: np.ndarray
    t: np.ndarray
    obj_id: int
    model_points: np.ndarray
    diameter: float
    symmetric: bool
    scene_id: int
    im_id: int
    gt_id: int
    K: np.ndarray


@dataclass(frozen=True)
class ObjectModelInfo:
    """What a reader knows about one object model: points (M, 3) float32 metres (mesh vertices),
    diameter (metres), symmetric."""

    obj_id: int
    points: np.ndarray
    diameter: float
    symmetric: bool


class EmptySampleError(DatasetFormatError):
    """A mask selects no pixel with a valid depth measurement."""


def depth_to_points(depth: np.ndarray, K: np.ndarray, depth_scale: float, mask: np.ndarray):
    """Back-project the masked, valid depth pixels.

    Args:
        depth: (H, W) integer depth; value * depth_scale = millimetres; 0 = missing.
        K: (3, 3) intrinsics (pixel centres at integer coordinates).
        mask: (H, W) bool.

    Returns:
        points (N, 3) float32 metres (camera frame), pixels (N, 2) int32 (row, column).
    """
    if depth.shape != mask.shape:
        raise ValueError(f"mask: shape {mask.shape} differs from depth shape {depth.shape}")
    rows, cols = np.nonzero(mask & (depth > 0))
    z = depth[rows, cols].astype(np.float64) * (float(depth_scale) / 1000.0)
    x = (cols - K[0, 2]) * z / K[0, 0]
    y = (rows - K[1, 2]) * z / K[1, 1]
    pts = np.stack([x, y, z], axis=1).astype(np.float32)
    return pts, np.stack([rows, cols], axis=1).astype(np.int32)


def read_png(path: str, kind: str) -> np.ndarray:
    """Read a PNG as ``kind``: "rgb" -> (H, W, 3) uint8; "depth" -> (H, W) uint16;
    "mask" -> (H, W) bool (first channel > 127, so 0/255 and 3-channel 255 masks both work;
    a 1-bit PNG as is).

    A PNG's chunk checksums are verified first: PIL does not check them on the image data, so a
    flipped byte could otherwise decode into different pixels without an error. An 8-bit depth
    image is refused (it cannot hold millimetres: it is a visualisation, or was saved at the
    wrong bit depth), and so is a colour image of more than 8 bits (it would wrap around)."""

    if not os.path.isfile(path):
        raise DatasetFormatError(path, f"{kind} image not found")
    with open(path, "rb") as fh:
        data = fh.read()
    check_png_chunks(data, path)
    try:
        with Image.open(io.BytesIO(data)) as im:
            # a palette image's values are indices: its colours are the palette's
            arr = np.array(im.convert("RGB") if kind == "rgb" and im.mode == "P" else im)
    except Exception as exc:  # PIL raises several types for bad files
        raise DatasetFormatError(path, f"cannot read {kind} image: {exc}") from exc
    if kind == "rgb":
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=2)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise DatasetFormatError(path, f"expected an RGB image, got shape {arr.shape}")
        if arr.dtype != np.uint8:
            raise DatasetFormatError(path, f"expected an 8-bit colour image, got {arr.dtype}")
        return arr[..., :3]
    if kind == "depth":
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.integer):
            raise DatasetFormatError(
                path, f"expected a single-channel integer depth image, got {arr.shape} {arr.dtype}"
            )
        if arr.dtype.itemsize < 2:
            raise DatasetFormatError(path, f"8-bit depth image ({arr.dtype}): depth must be a "
                                           "16-bit PNG (value * depth_scale = mm); 8 bits cannot "
                                           "hold millimetres")
        if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
            raise DatasetFormatError(path, "depth values outside the uint16 range")
        return arr.astype(np.uint16)
    if kind == "mask":
        if arr.ndim == 3:
            arr = arr[..., 0]
        if arr.ndim != 2:
            raise DatasetFormatError(path, f"expected a mask image, got shape {arr.shape}")
        return arr.copy() if arr.dtype == bool else arr > 127
    raise ValueError(f"kind: expected 'rgb', 'depth' or 'mask', got {kind!r}")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png_chunks(data: bytes, path: str) -> None:
    """Verify the length and CRC-32 of every chunk of a PNG file's bytes (other formats, e.g.
    a JPEG colour image, are left to PIL); :class:`DatasetFormatError` naming ``path``."""
    if not data.startswith(PNG_SIGNATURE):
        return
    pos = len(PNG_SIGNATURE)
    while pos < len(data):
        if pos + 12 > len(data):
            raise DatasetFormatError(path, f"corrupt PNG: truncated chunk at byte {pos}")
        length = int.from_bytes(data[pos:pos + 4], "big")
        end = pos + 12 + length
        if end > len(data):
            raise DatasetFormatError(path, f"corrupt PNG: chunk at byte {pos} runs past the end "
                                           "of the file")
        body = data[pos + 4:pos + 8 + length]  # type and data, which the CRC covers
        if zlib.crc32(body) != int.from_bytes(data[end - 4:end], "big"):
            name = body[:4].decode("ascii", "replace")
            raise DatasetFormatError(path, f"corrupt PNG: checksum of chunk {name!r} at byte "
                                           f"{pos} does not match")
        if body[:4] == b"IEND":
            return
        pos = end
    raise DatasetFormatError(path, "corrupt PNG: no IEND chunk (truncated file?)")


def read_json(path: str):
    """Load a JSON file, with errors naming the file."""
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "file not found")
    try:
        with open(path) as fh:
            return json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetFormatError(path, f"invalid JSON: {exc}") from exc


def int_keyed(d, path: str, what: str) -> dict[int, object]:
    """A JSON / YAML mapping keyed by integers (as JSON stores them: strings) as {int: value},
    via :func:`ssconv_jax.common.jsonio.int_keys`; :class:`DatasetFormatError` naming ``path``
    and ``what`` (e.g. "scene_gt") when it is not a mapping or a key is not an integer."""
    if not isinstance(d, dict):
        raise DatasetFormatError(path, f"{what}: expected a mapping, got {type(d).__name__}")
    try:
        return int_keys(d)
    except (TypeError, ValueError) as exc:  # int("abc"): the message quotes the key
        raise DatasetFormatError(path, f"{what}: a key is not an integer ({exc})") from None


def read_yaml(path: str):
    """Load a YAML file (safe loader: no code runs), with errors naming the file."""

    if not os.path.isfile(path):
        raise DatasetFormatError(path, "file not found")
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        with open(path) as fh:
            return yaml.load(fh, Loader=loader)
    except yaml.YAMLError as exc:
        raise DatasetFormatError(path, f"invalid YAML: {exc}") from exc


def load_ply_mesh(path, need_faces: bool = False):
    """(trimesh mesh, vertices (V, 3) float64 in the file's units, faces (F, 3) int64) of a PLY
    file; a :class:`DatasetFormatError` naming ``path`` when it is missing or unreadable, has no
    vertices, non-finite ones, faces indexing past them, or (``need_faces``: the surface is
    drawn or rendered) no triangles."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "model file not found")
    try:
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types on malformed PLY
        raise DatasetFormatError(path, f"cannot read PLY model: {exc}") from exc
    v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    f = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise DatasetFormatError(path, f"model has no vertices (shape {v.shape})")
    if not np.all(np.isfinite(v)):
        raise DatasetFormatError(path, "model vertices contain NaN or inf")
    if need_faces and (f.ndim != 2 or f.shape[1] != 3 or len(f) == 0):
        raise DatasetFormatError(path, "model has no triangles: a point cloud cannot be drawn "
                                       "or rendered")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise DatasetFormatError(path, f"a face indexes vertex {int(f.max())} of {len(v)}")
    return mesh, v, f


def read_ply_vertices_mm(path: str) -> np.ndarray:
    """Vertices of a PLY mesh stored in millimetres, returned as (V, 3) float32 metres."""
    _, v, _ = load_ply_mesh(path)
    return (v / 1000.0).astype(np.float32)


def as_matrix(value, shape: tuple, path: str, what: str) -> np.ndarray:
    """``value`` (a list of numbers) reshaped row-major to ``shape`` as float64, or a
    :class:`DatasetFormatError` naming ``path`` and ``what``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DatasetFormatError(path, f"{what}: not a list of numbers ({exc})") from exc
    if arr.size != int(np.prod(shape)):
        raise DatasetFormatError(path, f"{what}: expected {int(np.prod(shape))} numbers, "
                                       f"got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise DatasetFormatError(path, f"{what}: contains NaN or inf")
    return arr.reshape(shape)


def check_rotation(R: np.ndarray, path: str, what: str, tol: float = 1e-3) -> None:
    """Raise a :class:`DatasetFormatError` unless ``R`` is a rotation matrix."""
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise DatasetFormatError(path, f"{what}: not a rotation matrix (|R R^T - I| = {err:.2g}, "
                                       f"det = {np.linalg.det(R):.3f})")


def check_intrinsics(K: np.ndarray, path: str, what: str) -> np.ndarray:
    """``K`` (3, 3) if its focal lengths fx = K[0, 0], fy = K[1, 1] are finite and > 0 and its
    principal point cx, cy finite, else a :class:`DatasetFormatError` naming ``path``, ``what``
    (e.g. "image 3: cam_K") and the entry: fx = 0 would put every point at infinity."""
    K = np.asarray(K, dtype=np.float64)
    for name, value, positive in (("fx", K[0, 0], True), ("fy", K[1, 1], True),
                                  ("cx", K[0, 2], False), ("cy", K[1, 2], False)):
        value = float(value)
        if not math.isfinite(value) or (positive and not value > 0):
            rule = "a finite number > 0" if positive else "a finite number"
            raise DatasetFormatError(path, f"{what}: {name} must be {rule}, got {value!r}")
    return K


def check_depth_scale(value, path: str, what: str) -> float:
    """``value`` as a float if it is a finite number > 0 (mm per depth unit), else a
    :class:`DatasetFormatError` naming ``path`` and ``what``."""
    try:
        scale = float(value)
    except (TypeError, ValueError):
        raise DatasetFormatError(path, f"{what}: depth_scale must be a number, got {value!r}") from None
    if not (math.isfinite(scale) and scale > 0):
        raise DatasetFormatError(path, f"{what}: depth_scale must be a finite number > 0, got {scale!r}")
    return scale


def check_frame_sizes(sizes: dict[str, tuple[str | None, tuple]], fallback: str | None = None) -> None:
    """The images of one frame must share one size: ``sizes`` maps each image kind ("rgb",
    "depth", "mask", ...) to (its path, its shape). The :class:`DatasetFormatError` names the
    image whose size the others, which agree, do not share, so that a wrong-size depth or colour
    image is not blamed on the mask; without such a majority it names the first image that
    differs from the first one, and that one's path too. ``fallback`` names a file whose path
    is not known (None)."""
    shapes = {k: tuple(v[1][:2]) for k, v in sizes.items()}
    if len(set(shapes.values())) <= 1:
        return
    for kind, shape in shapes.items():
        others = {k: s for k, s in shapes.items() if k != kind}
        if len(others) >= 2 and len(set(others.values())) == 1:
            listed = ", ".join(f"{k} {s}" for k, s in others.items())
            raise DatasetFormatError(sizes[kind][0] or fallback, f"{kind} image size {shape} differs "
                                                                 f"from the frame's other images ({listed})")
    first = next(iter(shapes))
    odd = next(k for k in shapes if shapes[k] != shapes[first])
    raise DatasetFormatError(sizes[odd][0] or fallback, f"{odd} image size {shapes[odd]} differs from "
                                                        f"the {first} image {sizes[first][0]} size "
                                                        f"{shapes[first]}")


def make_sample(rgb, depth, mask, K, depth_scale, R, t, model: ObjectModelInfo, scene_id,
                im_id, gt_id, mask_path: str, rgb_path: str | None = None,
                depth_path: str | None = None) -> ObjectSample:
    """Assemble an :class:`ObjectSample` from one frame's arrays; ``mask_path`` names the mask
    in the error raised when it selects no valid depth. Images of different sizes are an error
    naming the wrong one (:func:`check_frame_sizes`)."""
    check_frame_sizes({"rgb": (rgb_path, rgb.shape), "depth": (depth_path, depth.shape),
                       "mask": (mask_path, mask.shape)}, fallback=mask_path)
    pts, pix = depth_to_points(depth, K, depth_scale, mask)
    if len(pts) == 0:
        raise EmptySampleError(mask_path, f"mask of object {model.obj_id} (scene {scene_id}, "
                                          f"image {im_id}) selects no pixel with valid depth")
    colors = rgb[pix[:, 0], pix[:, 1]].astype(np.float32) / 255.0
    return ObjectSample(
        points=pts, rgb=colors, pixels=pix, R=np.asarray(R, np.float32),
        t=np.asarray(t, np.float32).reshape(3), obj_id=int(model.obj_id),
        model_points=model.points, diameter=float(model.diameter),
        symmetric=bool(model.symmetric), scene_id=int(scene_id), im_id=int(im_id),
        gt_id=int(gt_id), K=np.asarray(K, np.float32))


def check_choice(name: str, value, options: tuple) -> None:
    """ValueError naming the argument unless ``value`` is one of ``options``."""
    if value not in options:
        expected = " or ".join(repr(o) for o in options)
        raise ValueError(f"{name}: expected {expected}, got {value!r}")


class ObjectDataset:
    """Shared behaviour of the readers: ``self.index`` lists the annotations, ``self[i]`` reads
    one ``ObjectSample``; iteration skips empty masks when ``on_empty == "skip"``."""

    index: list
    on_empty: str = "raise"

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> ObjectSample:  # pragma: no cover - each reader defines it
        raise NotImplementedError

    def __iter__(self):
        for i in range(len(self)):
            try:
                yield self[i]
            except EmptySampleError:
                if self.on_empty == "raise":
                    raise
