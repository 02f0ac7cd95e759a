"""Segmented objects to pose (:class:`Detection`) and the folder-of-frames layout that
``ssconv-jax predict --frames DIR`` reads (RGB-D frames with one mask per object, no ground
truth needed)::

    DIR/camera.json                  fx, fy, cx, cy (pixels), depth_scale (mm per depth unit),
                                     optionally width, height (checked against the images);
                                     or {"cam_K": 9 numbers, "depth_scale": ...}
    DIR/rgb/<frame>.png              8-bit colour image (optional: grey points without it)
    DIR/depth/<frame>.png            16-bit depth, value * depth_scale = mm, 0 = no measurement
    DIR/mask/<frame>_<obj_id>.png    binary mask (non-zero = the object) of object ``obj_id``
    DIR/mask/<frame>_<obj_id>_<k>.png   the k-th instance when an object appears several times

``<frame>`` is a number (``000042``; it becomes the image id of the BOP CSV, scene id 0) and
``<obj_id>`` the object id the network was trained with; for a category-level run it is the
NOCS class id of the masked object (1 bottle, 2 bowl, 3 camera, 4 can, 5 laptop, 6 mug: the
run's classes), so one name rule serves both tasks. For pose prediction every frame with a
depth image needs at least one mask; a tracked sequence (:func:`read_frames_folder`, ``predict
--init``) may leave them out. A mask that selects no pixel with valid depth is a lost detection
(kept, with no cloud). Errors name the file
(:class:`~ssconv_jax.data.io.errors.DatasetFormatError`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import numpy as np

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.io.inputs import read_intrinsics, read_mask
from ssconv_jax.data.sample import check_frame_sizes, depth_to_points, read_json, read_png

__all__ = ["FRAME_MASK", "Detection", "FramePaths", "FramesFolder", "frame_detections",
           "read_frames_folder"]

#: mask file names of the frames layout: <frame>_<obj_id>[_<instance>].png
FRAME_MASK = re.compile(r"^(?P<frame>\d+)_(?P<obj>\d+)(?:_(?P<inst>\d+))?\.png$")


@dataclass
class Detection:
    """One segmented object of one frame, to be posed.

    Attributes:
        scene_id, im_id: where it is (the BOP CSV's keys); obj_id: the object;
            gt_id: its index among the frame's annotations (BOP) or instance number (frames).
        points: (P, 3) float32 camera-frame cloud, metres; None for a lost detection (the mask
            selects no valid depth). rgb: (P, 3) float32 colours in [0, 1] (or None).
        K: (3, 3) intrinsics; image_size: (height, width), or None where the colour image
            gives it.
        rgb_path: the colour image (for overlays), or None. mask_path: its mask file.
        R_gt, t_gt: the ground-truth pose (metres) where known, else None.
    """

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    points: np.ndarray | None
    rgb: np.ndarray | None
    K: np.ndarray
    image_size: tuple[int, int] | None
    rgb_path: str | None
    mask_path: str
    R_gt: np.ndarray | None = None
    t_gt: np.ndarray | None = None

    @property
    def lost(self) -> bool:
        return self.points is None


@dataclass
class FramePaths:
    """The files of one frame of a frames folder: ``name`` the digits of its file names
    (``"000042"``), ``im_id`` their number, ``depth`` / ``rgb`` (None without a colour image)
    paths, ``masks`` {(obj_id, instance): mask path}."""

    name: str
    im_id: int
    depth: str
    rgb: str | None
    masks: dict[tuple[int, int], str]


@dataclass
class FramesFolder:
    """A frames folder's camera (``K`` (3, 3), ``depth_scale`` mm per depth unit, ``size``
    (height, width) from camera.json or (None, None)) and its frames in number order."""

    camera: str
    K: np.ndarray
    depth_scale: float
    size: tuple
    frames: list[FramePaths]


def _frame_files(folder: str, sub: str) -> dict[int, tuple[str, str]]:
    """{frame number: (its digits, path)} of ``folder/sub/<digits>.png``."""
    where = os.path.join(folder, sub)
    if not os.path.isdir(where):
        return {}
    return {int(name[:-4]): (name[:-4], os.path.join(where, name)) for name in sorted(os.listdir(where))
            if name.endswith(".png") and name[:-4].isdigit()}


def read_frames_folder(folder: str | os.PathLike) -> FramesFolder:
    """The layout of a frames folder (module docstring), images not read: camera.json, and per
    depth image its colour image and masks (frames in number order). DatasetFormatError naming
    the file for a missing camera.json / depth folder or a mask without a depth image."""
    folder = os.fspath(folder)
    camera = os.path.join(folder, "camera.json")
    if not os.path.isfile(camera):
        raise DatasetFormatError(camera, "camera.json not found (fx, fy, cx, cy, depth_scale)")
    K, scale = read_intrinsics(camera)
    depths, rgbs = _frame_files(folder, "depth"), _frame_files(folder, "rgb")
    if not depths:
        raise DatasetFormatError(os.path.join(folder, "depth"), "no depth images <frame>.png")
    mask_dir = os.path.join(folder, "mask")
    masks: dict[int, dict[tuple[int, int], str]] = {}
    for name in sorted(os.listdir(mask_dir)) if os.path.isdir(mask_dir) else ():
        m = FRAME_MASK.match(name)
        if m is None:
            continue
        frame = int(m["frame"])
        if frame not in depths:
            raise DatasetFormatError(os.path.join(mask_dir, name), f"no depth image of frame "
                                                                  f"{m['frame']} in depth/")
        key, path = (int(m["obj"]), int(m["inst"] or 0)), os.path.join(mask_dir, name)
        if key in masks.setdefault(frame, {}):  # e.g. 000001_2.png and 000001_2_0.png
            raise DatasetFormatError(path, f"the same object and instance {key} as "
                                           f"{os.path.basename(masks[frame][key])}")
        masks[frame][key] = path
    cam = read_json(camera)
    frames = [FramePaths(name, frame, path, rgbs[frame][1] if frame in rgbs else None,
                         dict(sorted(masks.get(frame, {}).items())))
              for frame, (name, path) in sorted(depths.items())]
    return FramesFolder(camera, K, 1.0 if scale is None else scale,
                        (cam.get("height"), cam.get("width")), frames)


def frame_detections(folder: str | os.PathLike, obj_ids=None) -> list[Detection]:
    """Every (frame, mask) of a frames folder (layout: the module docstring) as a Detection,
    frames in number order, masks by object id then instance; ``obj_ids`` keeps only those
    objects. DatasetFormatError naming the file for a missing camera.json / depth folder, a
    frame without masks, a mask without depth, images of different sizes."""
    layout = read_frames_folder(folder)
    K, scale, size = layout.K, layout.depth_scale, layout.size  # size: checked against the images
    want = None if obj_ids is None else {int(o) for o in obj_ids}
    out = []
    for fp in layout.frames:
        frame, depth_path, rgb_path = fp.im_id, fp.depth, fp.rgb
        if not fp.masks:
            raise DatasetFormatError(depth_path, f"frame {frame} has no mask "
                                                 f"mask/{fp.name}_<obj_id>.png")
        depth = read_png(depth_path, "depth")
        image = read_png(rgb_path, "rgb") if rgb_path is not None else None
        for (obj_id, inst), mask_path in fp.masks.items():
            if want is not None and obj_id not in want:
                continue
            mask = read_mask(mask_path)
            sizes = {"depth": (depth_path, depth.shape), "mask": (mask_path, mask.shape)}
            if image is not None:
                sizes["rgb"] = (rgb_path, image.shape[:2])
            if all(isinstance(v, int) for v in size) and size != tuple(depth.shape):
                raise DatasetFormatError(depth_path, f"depth image size {depth.shape} differs "
                                                     f"from camera.json's (height, width) {size}")
            check_frame_sizes(sizes)
            pts, pix = depth_to_points(depth, K, scale, mask)
            lost = len(pts) == 0
            rgb = None if image is None or lost else image[pix[:, 0], pix[:, 1]].astype(np.float32) / 255.0
            out.append(Detection(0, frame, obj_id, inst, None if lost else pts, rgb, K,
                                 tuple(depth.shape), rgb_path, mask_path))
    return out
