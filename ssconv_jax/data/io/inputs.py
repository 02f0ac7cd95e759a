"""Inputs and outputs of a single-object ``predict`` command: a segmented point cloud from a file
or from an RGB-D frame and a mask, and the estimated pose as JSON.

Clouds are returned as points (N, 3) float32 in metres (camera frame) and colours (N, 3) float32
in [0, 1] or None. Every problem with a file raises :class:`DatasetFormatError` (a ValueError)
naming the file; bad arguments raise ValueError naming the argument.
"""

from __future__ import annotations

import io
import math
import os

import numpy as np
from PIL import Image

from ssconv_jax.common.jsonio import jsonable, write_json
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.sample import (
    as_matrix,
    check_choice,
    check_depth_scale,
    check_frame_sizes,
    check_intrinsics,
    check_png_chunks,
    depth_to_points,
    read_json,
    read_png,
)

CLOUD_SUFFIXES = (".npy", ".npz", ".ply", ".xyz", ".txt")
UNIT_SCALE = {"m": 1.0, "mm": 1e-3}


# ------------------------------------------------------------------------------------------------
# point clouds


def load_cloud(path: str | os.PathLike, units: str = "m",
               drop_nonfinite: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a point cloud (optionally coloured).

    Formats, by suffix:

    * ``.npy``: (N, 3) points or (N, 6) points and colours.
    * ``.npz``: arrays ``points`` (N, 3) and optionally ``rgb`` (N, 3) (no pickles).
    * ``.ply``: vertices of an ASCII or binary (little- or big-endian) PLY, with colours from
      ``red green blue`` vertex properties when present; faces and other elements are ignored.
    * ``.xyz`` / ``.txt``: whitespace- (or comma-) separated columns ``x y z [r g b]``; lines
      starting with ``#`` are comments.

    Colours: integer PLY properties are divided by their type's maximum (255 for uchar); other
    colours are taken as [0, 1] when none exceeds 1, else as 0..255.

    Args:
        units: unit of the stored coordinates, ``"m"`` (default) or ``"mm"``.
        drop_nonfinite: drop points with NaN/inf coordinates (organised clouds mark missing
            depth so) instead of raising.

    Returns:
        points (N, 3) float32 metres, rgb (N, 3) float32 in [0, 1] or None.
    """
    check_choice("units", units, tuple(UNIT_SCALE))
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "point cloud file not found")
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".npy":
        pts, rgb = _split_columns(_load_npy(path), path)
    elif suffix == ".npz":
        pts, rgb = _load_npz(path)
    elif suffix == ".ply":
        pts, rgb = _load_ply(path)
    elif suffix in (".xyz", ".txt"):
        pts, rgb = _split_columns(_load_text(path), path)
    else:
        raise DatasetFormatError(path, f"unknown point cloud suffix {suffix!r}; expected one of "
                                       f"{', '.join(CLOUD_SUFFIXES)}")
    return _finish_cloud(path, pts, rgb, UNIT_SCALE[units], drop_nonfinite)


def _load_npy(path: str) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DatasetFormatError(path, f"cannot read .npy: {exc}") from exc


def _load_npz(path: str):
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.keys())
            if "points" not in keys:
                raise DatasetFormatError(path, f"no array 'points' in .npz (arrays: {keys})")
            pts = z["points"]
            rgb = z["rgb"] if "rgb" in keys else None
    except DatasetFormatError:
        raise
    except (ValueError, OSError, EOFError) as exc:
        raise DatasetFormatError(path, f"cannot read .npz: {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DatasetFormatError(path, f"'points' must have shape (N, 3), got {pts.shape}")
    if rgb is not None and rgb.shape != pts.shape:
        raise DatasetFormatError(path, f"'rgb' must have the shape of 'points' {pts.shape}, got "
                                       f"{rgb.shape}")
    return pts, rgb


def _load_text(path: str) -> np.ndarray:
    try:
        with open(path) as fh:
            lines = [ln.replace(",", " ").split() for ln in fh]
    except UnicodeDecodeError as exc:
        raise DatasetFormatError(path, f"not a text file: {exc}") from exc
    rows = [(n, r) for n, r in enumerate(lines, 1) if r and not r[0].startswith("#")]
    if not rows:
        return np.zeros((0, 3))
    width = len(rows[0][1])
    for n, r in rows:
        if len(r) != width:
            raise DatasetFormatError(path, f"line {n}: {len(r)} columns, the first data line "
                                           f"has {width}")
    try:
        return np.array([r for _, r in rows], dtype=np.float64)
    except ValueError as exc:
        raise DatasetFormatError(path, f"non-numeric value: {exc}") from exc


def _split_columns(arr: np.ndarray, path: str):
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise DatasetFormatError(path, f"expected columns x y z or x y z r g b, i.e. shape "
                                       f"(N, 3) or (N, 6), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise DatasetFormatError(path, f"expected numbers, got dtype {arr.dtype}")
    return arr[:, :3], (arr[:, 3:] if arr.shape[1] == 6 else None)


def _colours01(rgb, path: str, scale: float | None = None) -> np.ndarray:
    rgb = np.asarray(rgb, dtype=np.float64)
    if not np.all(np.isfinite(rgb)):
        raise DatasetFormatError(path, "colours contain NaN or inf")
    if scale is None:
        scale = 255.0 if rgb.size and rgb.max() > 1.0 else 1.0
    rgb = rgb / scale
    if rgb.size and (rgb.min() < 0.0 or rgb.max() > 1.0):
        raise DatasetFormatError(path, f"colours outside [0, 1] and 0..255 (range "
                                       f"{rgb.min() * scale:g}..{rgb.max() * scale:g})")
    return rgb.astype(np.float32)


def _finish_cloud(path, pts, rgb, scale, drop_nonfinite):
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) == 0:
        raise DatasetFormatError(path, "empty point cloud")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        if not drop_nonfinite:
            raise DatasetFormatError(path, f"{int((~finite).sum())} point(s) with NaN or inf "
                                           "coordinates (drop_nonfinite=True drops them)")
        pts = pts[finite]
        rgb = None if rgb is None else np.asarray(rgb)[finite]
        if len(pts) == 0:
            raise DatasetFormatError(path, "empty point cloud (no finite point)")
    rgb = None if rgb is None else _colours01(rgb, path)
    return (pts * scale).astype(np.float32), rgb


# ------------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}
_COLOUR_NAMES = (("red", "green", "blue"), ("r", "g", "b"),
                 ("diffuse_red", "diffuse_green", "diffuse_blue"))


def _parse_ply_header(data: bytes, path: str):
    """(format, elements [(name, count, [(prop, type) or (prop, (count type, item type))])],
    offset of the body)."""
    if not data.startswith(b"ply"):
        raise DatasetFormatError(path, "not a PLY file (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise DatasetFormatError(path, "PLY header has no 'end_header'")
    body = data.find(b"\n", end)
    body = len(data) if body < 0 else body + 1
    fmt, elements = None, []
    for n, raw in enumerate(data[:end].decode("ascii", "replace").splitlines(), 1):
        words = raw.split()
        if not words or words[0] in ("ply", "comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    prop = (words[4], (_PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
                else:
                    prop = (words[2], _PLY_TYPES[words[1]])
                elements[-1][2].append(prop)
            else:
                raise ValueError(f"unknown keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError) as exc:
            raise DatasetFormatError(path, f"PLY header line {n} {raw.strip()!r}: {exc}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DatasetFormatError(path, f"unsupported PLY format {fmt!r}")
    return fmt, elements, body


def _load_ply(path: str):
    with open(path, "rb") as fh:
        data = fh.read()
    fmt, elements, offset = _parse_ply_header(data, path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise DatasetFormatError(path, f"PLY has no 'vertex' element (elements: {names})")
    props = elements[names.index("vertex")][2]
    if any(not isinstance(t, str) for _, t in props):
        raise DatasetFormatError(path, "PLY vertex element with list properties is not supported")
    pnames = [p for p, _ in props]
    if not all(c in pnames for c in "xyz"):
        raise DatasetFormatError(path, f"PLY vertices lack x, y, z (properties: {pnames})")
    if fmt == "ascii":
        table = _ply_ascii_vertices(data[offset:], elements, path)
        cols = {p: table[:, i] for i, p in enumerate(pnames)}
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        cols = _ply_binary_vertices(data, offset, elements, endian, path)
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
    rgb, rgb_scale = None, None
    for trio in _COLOUR_NAMES:
        if all(c in pnames for c in trio):
            rgb = np.stack([cols[c] for c in trio], axis=1)
            kind = np.dtype(dict(props)[trio[0]])
            if np.issubdtype(kind, np.integer):
                rgb_scale = float(np.iinfo(kind).max)
            break
    # integer colours scale by their type's maximum; load_cloud then sees them in [0, 1]
    return pts, None if rgb is None else _colours01(rgb, path, rgb_scale)


def _ply_ascii_vertices(body: bytes, elements, path: str) -> np.ndarray:
    lines = body.decode("ascii", "replace").splitlines()
    start = 0
    for name, count, props in elements:
        if name == "vertex":
            rows = lines[start:start + count]
            if len(rows) < count:
                raise DatasetFormatError(path, f"PLY declares {count} vertices, has {len(rows)}")
            try:
                table = np.array([r.split() for r in rows], dtype=np.float64)
            except ValueError as exc:
                raise DatasetFormatError(path, f"PLY vertex rows: {exc}") from exc
            if table.ndim != 2 or table.shape[1] != len(props):
                raise DatasetFormatError(path, f"PLY vertex rows need {len(props)} numbers each")
            return table.reshape(count, len(props))
        start += count  # one line per element row
    raise AssertionError("unreachable")  # pragma: no cover


def _ply_binary_vertices(data: bytes, offset: int, elements, endian: str, path: str) -> dict:
    for name, count, props in elements:
        scalar = all(isinstance(t, str) for _, t in props)
        if name == "vertex":
            dtype = np.dtype([(p, endian + t) for p, t in props])
            if offset + count * dtype.itemsize > len(data):
                raise DatasetFormatError(path, f"PLY truncated: {count} vertices need "
                                               f"{count * dtype.itemsize} bytes")
            arr = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            return {p: arr[p].astype(np.float64) for p, _ in props}
        if scalar:
            offset += count * np.dtype([(p, endian + t) for p, t in props]).itemsize
            continue
        for _ in range(count):  # rows of varying length before the vertices (rare)
            for _, t in props:
                if isinstance(t, str):
                    offset += np.dtype(t).itemsize
                else:
                    n = int(np.frombuffer(data, endian + t[0], 1, offset)[0])
                    offset += np.dtype(t[0]).itemsize + n * np.dtype(t[1]).itemsize
    raise AssertionError("unreachable")  # pragma: no cover


# ------------------------------------------------------------------------------------------------
# RGB-D


def read_intrinsics(K) -> tuple[np.ndarray, float | None]:
    """(K (3, 3) float64, depth_scale or None) from a (3, 3) array, 9 numbers, or a JSON file:
    a BOP ``camera.json`` (fx, fy, cx, cy[, depth_scale]) or one ``scene_camera.json`` entry
    (cam_K[, depth_scale]). fx, fy must be finite and > 0, cx, cy finite and depth_scale finite
    and > 0; errors name the file and the key."""
    if isinstance(K, (str, os.PathLike)):
        path = os.fspath(K)
        cam = read_json(path)
        if not isinstance(cam, dict):
            raise DatasetFormatError(path, "camera JSON must be an object")
        if "cam_K" in cam:
            mat = as_matrix(cam["cam_K"], (3, 3), path, "cam_K")
            check_intrinsics(mat, path, "cam_K")
        elif all(key in cam for key in ("fx", "fy", "cx", "cy")):
            for key in ("fx", "fy", "cx", "cy"):  # each checked on its own: the error names it
                check_intrinsics(_with_entry(key, cam[key], path), path, "camera")
            mat = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]],
                            [0.0, 0.0, 1.0]], dtype=np.float64)
        else:
            raise DatasetFormatError(path, f"camera JSON needs fx, fy, cx, cy or cam_K (keys: "
                                           f"{sorted(cam)[:8]})")
        scale = cam.get("depth_scale")
        return mat, None if scale is None else check_depth_scale(scale, path, "camera")
    mat = np.asarray(K, dtype=np.float64)
    if mat.size != 9 or not np.all(np.isfinite(mat)):
        raise ValueError(f"K: expected a (3, 3) matrix, 9 numbers or a camera.json path, got "
                         f"shape {mat.shape}")
    mat = mat.reshape(3, 3)
    if not (mat[0, 0] > 0 and mat[1, 1] > 0):
        raise ValueError(f"K: focal lengths must be > 0, got fx={mat[0, 0]}, fy={mat[1, 1]}")
    return mat, None


def _with_entry(key: str, value, path: str) -> np.ndarray:
    """A (3, 3) matrix valid except for entry ``key`` (fx, fy, cx or cy) = ``value``, so that
    :func:`check_intrinsics` judges that one entry."""
    mat = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    index = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DatasetFormatError(path, f"camera: {key} must be a number, got {value!r}")
    mat[index] = value
    return mat


def read_mask(path: str | os.PathLike, mask_value: int | None = None) -> np.ndarray:
    """(H, W) bool mask: a binary PNG (first channel > 127) or, with ``mask_value``, the pixels
    of an instance PNG equal to it (first channel of a colour PNG)."""
    path = os.fspath(path)
    if mask_value is None:
        return read_png(path, "mask")

    if not os.path.isfile(path):
        raise DatasetFormatError(path, "mask image not found")
    with open(path, "rb") as fh:
        data = fh.read()
    check_png_chunks(data, path)  # a flipped byte must not change the instance ids silently
    try:
        with Image.open(io.BytesIO(data)) as im:
            arr = np.array(im)
    except Exception as exc:  # PIL raises several types for bad files
        raise DatasetFormatError(path, f"cannot read mask image: {exc}") from exc
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise DatasetFormatError(path, f"expected a mask image, got shape {arr.shape}")
    return arr == int(mask_value)


def cloud_from_rgbd(rgb_path, depth_path, mask_path, K, depth_scale: float | None = None,
                    mask_value: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """The masked object's cloud of an RGB-D frame.

    Args:
        rgb_path: colour PNG/JPEG, or None for no colours.
        depth_path: uint16 depth PNG, value * depth_scale = mm, 0 = missing.
        mask_path: binary mask PNG, an instance PNG with ``mask_value``, or None (all pixels
            with depth).
        K: (3, 3) intrinsics, 9 numbers, or a ``camera.json`` path (BOP root camera.json or a
            ``{"cam_K": ..., "depth_scale": ...}`` object).
        depth_scale: mm per depth unit; None: the camera JSON's depth_scale, else 1.0.

    Returns:
        points (N, 3) float32 metres (camera frame), rgb (N, 3) float32 in [0, 1] or None.
    """
    mat, json_scale = read_intrinsics(K)
    if depth_scale is None:
        depth_scale = 1.0 if json_scale is None else json_scale
    if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale)
            and depth_scale > 0):
        raise ValueError(f"depth_scale: must be a positive number, got {depth_scale!r}")
    depth_path = os.fspath(depth_path)
    depth = read_png(depth_path, "depth")
    sizes = {"depth": (depth_path, depth.shape)}
    if mask_path is None:
        mask = np.ones(depth.shape, bool)
        where = depth_path
    else:
        where = os.fspath(mask_path)
        mask = read_mask(where, mask_value)
        sizes["mask"] = (where, mask.shape)
    image = None
    if rgb_path is not None:
        rgb_path = os.fspath(rgb_path)
        image = read_png(rgb_path, "rgb")
        sizes["rgb"] = (rgb_path, image.shape[:2])
    _check_sizes(sizes, _camera_size(K))
    pts, pix = depth_to_points(depth, mat, float(depth_scale), mask)
    if len(pts) == 0:
        what = "mask" if mask_value is None else f"mask value {mask_value}"
        raise DatasetFormatError(where, f"empty point cloud: the {what} selects no pixel with "
                                        "valid depth")
    rgb = None if image is None else image[pix[:, 0], pix[:, 1]].astype(np.float32) / 255.0
    return pts, rgb


def _camera_size(K) -> tuple[int, int] | None:
    """(height, width) of a camera JSON that gives them (a BOP camera.json does), else None."""
    if not isinstance(K, (str, os.PathLike)):
        return None
    cam = read_json(os.fspath(K))
    h, w = cam.get("height"), cam.get("width")
    if all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (h, w)):
        return h, w
    return None


def _check_sizes(sizes: dict[str, tuple[str, tuple]], camera: tuple[int, int] | None) -> None:
    """Images of one frame must share one size. The error names the file that is wrong: the
    one that differs from the camera's width and height when the camera JSON gives them, else
    as :func:`~ssconv_jax.data.sample.check_frame_sizes` decides."""
    if camera is not None:
        for kind, (path, shape) in sizes.items():
            if tuple(shape[:2]) != camera:
                raise DatasetFormatError(path, f"{kind} image size {tuple(shape[:2])} differs "
                                               f"from the camera's (height, width) {camera}")
    check_frame_sizes(sizes)


# ------------------------------------------------------------------------------------------------
# pose JSON

POSE_KEYS = ("R", "t_m", "t_mm", "cam_R_m2c", "cam_t_m2c")


def write_pose_json(path: str | os.PathLike, R, t, extra: dict | None = None) -> None:
    """Write a model-to-camera pose (t in metres) as JSON::

        {"R": [[...], [...], [...]], "t_m": [x, y, z], "t_mm": [...],
         "cam_R_m2c": 9 numbers row-major, "cam_t_m2c": mm (BOP style), **extra}

    ``extra`` (obj_id, time, model info, ...) must not reuse those keys; numpy values are
    converted and non-finite numbers written as null (:mod:`ssconv_jax.common.jsonio`).
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"R: expected a finite (3, 3) rotation, got shape {R.shape}")
    if t.size != 3 or not np.all(np.isfinite(t)):
        raise ValueError(f"t: expected 3 finite numbers (metres), got shape {t.shape}")
    t = t.reshape(3)
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(POSE_KEYS))
    if clash:
        raise ValueError(f"extra: keys {clash} are reserved for the pose")
    doc = {"R": R.tolist(), "t_m": t.tolist(), "t_mm": (t * 1000.0).tolist(),
           "cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": (t * 1000.0).tolist()}
    doc.update(jsonable(extra))
    write_json(path, doc, indent=1)


def read_pose_json(path: str | os.PathLike) -> dict:
    """Read a pose JSON back: {"R": (3, 3) float64, "t": (3,) metres, **extra}.

    Takes ``R`` and ``t_m`` when present, else the BOP keys ``cam_R_m2c`` / ``cam_t_m2c`` (mm)
    (or ``t_mm``); when several are present they must agree (1e-6 relative)."""
    path = os.fspath(path)
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise DatasetFormatError(path, "pose JSON must be an object")

    def arr(key, size):
        try:
            a = np.asarray(doc[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise DatasetFormatError(path, f"{key}: not a list of numbers") from None
        if a.size != size or not np.all(np.isfinite(a)):
            raise DatasetFormatError(path, f"{key}: expected {size} finite numbers")
        return a

    Rs = [arr(k, 9).reshape(3, 3) for k in ("R", "cam_R_m2c") if k in doc]
    ts = [arr(k, 3) * s for k, s in (("t_m", 1.0), ("t_mm", 1e-3), ("cam_t_m2c", 1e-3))
          if k in doc]
    if not Rs or not ts:
        raise DatasetFormatError(path, "pose JSON needs R (or cam_R_m2c) and t_m (or t_mm / "
                                       "cam_t_m2c)")
    for other in Rs[1:]:
        if not np.allclose(other, Rs[0], rtol=1e-6, atol=1e-9):
            raise DatasetFormatError(path, "R and cam_R_m2c disagree")
    for other in ts[1:]:
        if not np.allclose(other, ts[0], rtol=1e-6, atol=1e-9):
            raise DatasetFormatError(path, "t_m, t_mm and cam_t_m2c disagree")
    out = {"R": Rs[0], "t": ts[0].reshape(3)}
    out.update({k: v for k, v in doc.items() if k not in POSE_KEYS})
    return out
