"""Pictures of pose estimates: the posed object mesh drawn on the colour image.

The mesh is ray cast through every pixel centre with :func:`ssconv_jax.data.synth.raycast.cast_numpy`
(the renderer's exact caster), so the drawn silhouette is the set of pixels the posed model
covers, the same rule by which BOP's full masks (``mask/``) are made; that is what lets a test
compare it with a ground-truth mask by IoU. An overlay shows

* the estimate: its silhouette shaded by the surface's facing ratio |n . d| (n the face normal,
  d the pixel ray), blended over the image in :data:`PRED_COLOUR`;
* the object's axes at the estimated pose (x red, y green, z blue; projected line segments of
  ``axis_length`` metres from the model origin);
* the ground truth where known: the outline of its silhouette in :data:`GT_COLOUR`.

Category-level estimates have no mesh: :func:`overlay_box` draws their oriented 3D box (the 12
edges of :func:`box_corners`, projected with K, :func:`draw_box`) and axes instead.

Poses are model-to-camera, camera point = R @ model point + t, metres; K is the OpenCV pinhole
matrix (pixel centres at integer coordinates).
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw

from ssconv_jax.data.sample import load_ply_mesh
from ssconv_jax.data.synth.raycast import cast_numpy

__all__ = ["AXIS_COLOURS", "BOX_COLOUR", "BOX_EDGES", "GT_COLOUR", "PRED_COLOUR", "box_corners",
           "draw_axes", "draw_box", "mask_iou", "outline", "overlay_box", "overlay_pose",
           "project_points", "read_mesh_m", "silhouette"]

PRED_COLOUR = np.array([255, 140, 0], np.float64)  # orange: the estimate
GT_COLOUR = (0, 255, 255)  # cyan: the ground truth's outline
AXIS_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x, y, z
#: weight of the shaded estimate over the image
ALPHA = 0.6
BOX_COLOUR = (255, 140, 0)  # orange, as the shaded estimate
#: corner index pairs of the 12 box edges: corners i, j differ in exactly one of the three
#: sign bits of :func:`box_corners`' order (index = 4 bx + 2 by + bz)
BOX_EDGES = tuple((i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1)
#: points nearer the camera than this (metres) are not projected (an edge through the camera
#: plane has no finite image)
NEAR_M = 1e-3


def read_mesh_m(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64 metres, faces (F, 3) int64) of a BOP model PLY (millimetres;
    overlays draw its surface, so it needs triangles)."""
    _, v, f = load_ply_mesh(path, need_faces=True)
    return v / 1000.0, f


def silhouette(vertices_m, faces, R, t, K, width: int, height: int):
    """The posed mesh's pixels: (mask (H, W) bool, shade (H, W) float64 in [0, 1], the facing
    ratio |n . d| of the first surface hit, 0 off the object). Faces of either winding are
    drawn (no back-face culling: a user's mesh need not be consistently oriented)."""
    R, t, K = (np.asarray(a, np.float64) for a in (R, t, K))
    v = np.asarray(vertices_m, np.float64) @ R.T + t.reshape(3)
    mask = np.zeros((height, width), bool)
    shade = np.zeros((height, width))
    roi, _, face = cast_numpy(v, faces, K, width, height, cull_backfaces=False)
    if roi is None:
        return mask, shade
    x0, y0, x1, y1 = roi
    hit = face >= 0
    tri = v[np.asarray(faces)[face[hit]]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vv, uu = np.nonzero(hit)
    d = np.stack([(uu + x0 - K[0, 2]) / K[0, 0], (vv + y0 - K[1, 2]) / K[1, 1],
                  np.ones(len(uu))], axis=1)
    cos = np.abs(np.sum(n * d, 1)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(d, axis=1) + 1e-30)
    mask[y0:y1, x0:x1] = hit
    shade[vv + y0, uu + x0] = cos
    return mask, shade


def outline(mask: np.ndarray, width: int = 1) -> np.ndarray:
    """The pixels of ``mask`` (H, W) bool within ``width`` pixels of its border (4-neighbour)."""
    inner = mask.copy()
    for _ in range(width):
        m = inner
        inner = m.copy()
        inner[1:] &= m[:-1]
        inner[:-1] &= m[1:]
        inner[:, 1:] &= m[:, :-1]
        inner[:, :-1] &= m[:, 1:]
        inner[0], inner[-1], inner[:, 0], inner[:, -1] = False, False, False, False
    return mask & ~inner


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def draw_axes(image: np.ndarray, R, t, K, length: float, width: int = 2) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with the model frame's axes drawn: segments from R @ 0 + t to
    R @ (length e_i) + t projected with K, x red, y green, z blue (nothing when the origin is
    behind the camera; segments are clipped to the image by PIL)."""
    R, t, K = (np.asarray(a, np.float64) for a in (R, t, K))
    pts = np.vstack([np.zeros(3), length * np.eye(3)]) @ R.T + t.reshape(3)
    if np.any(pts[:, 2] <= 1e-3):
        return image
    uv = (pts @ K.T)[:, :2] / pts[:, 2:]
    pil = Image.fromarray(image)
    draw = ImageDraw.Draw(pil)
    for i in range(3):
        draw.line([tuple(uv[0]), tuple(uv[i + 1])], fill=AXIS_COLOURS[i], width=width)
    return np.asarray(pil)


def overlay_pose(image, mesh, R, t, K, R_gt=None, t_gt=None, axis_length: float | None = None):
    """One object drawn on ``image`` (H, W, 3) uint8 (module docstring): the estimate (R, t)
    shaded, its axes (``axis_length`` metres; default half the mesh's bounding-box diagonal),
    and the outline of the ground truth (R_gt, t_gt) when given. ``mesh``: (vertices m, faces).
    Returns (the new image, the estimate's silhouette (H, W) bool)."""
    image = np.asarray(image, np.uint8)
    h, w = image.shape[:2]
    vertices, faces = mesh
    mask, shade = silhouette(vertices, faces, R, t, K, w, h)
    out = image.astype(np.float64)
    colour = PRED_COLOUR * (0.35 + 0.65 * shade[mask])[:, None]
    out[mask] = (1 - ALPHA) * out[mask] + ALPHA * colour
    out = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if R_gt is not None and t_gt is not None:
        gt, _ = silhouette(vertices, faces, R_gt, t_gt, K, w, h)
        out[outline(gt, max(1, round(min(h, w) / 240)))] = GT_COLOUR
    if axis_length is None:
        axis_length = 0.5 * float(np.linalg.norm(np.ptp(vertices, axis=0)))
    out = draw_axes(out, R, t, K, axis_length, width=max(1, round(min(h, w) / 160)))
    return out, mask


def box_corners(R, t, size) -> np.ndarray:
    """The 8 corners (8, 3) float64, camera frame, metres, of the box of extents ``size`` (3,)
    metres centred at the object origin and posed by (R, t): corner 4 bx + 2 by + bz is
    R @ (s * size / 2) + t with s = (-1)^(1 - b) per axis, i.e. corner 0 is (-, -, -) and
    corner 7 (+, +, +)."""
    R, t, size = (np.asarray(a, np.float64) for a in (R, t, size))
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    return (signs * 0.5 * size.reshape(3)) @ R.T + t.reshape(3)


def project_points(points, K) -> np.ndarray:
    """Pinhole projection (n, 2) float64 (u, v) pixels of camera-frame points (n, 3): u = fx x / z
    + cx, v = fy y / z + cy (pixel centres at integer coordinates); z must be > 0."""
    p, K = np.asarray(points, np.float64), np.asarray(K, np.float64)
    return (p @ K.T)[:, :2] / p[:, 2:3]


def draw_box(image: np.ndarray, R, t, size, K, colour=BOX_COLOUR, width: int = 2) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with the 12 edges of the posed box (:func:`box_corners`)
    drawn as projected segments; an edge with an end nearer than :data:`NEAR_M` to the camera
    plane is left out (segments are clipped to the image by PIL)."""
    corners = box_corners(R, t, size)
    front = corners[:, 2] > NEAR_M
    uv = np.zeros((8, 2))
    uv[front] = project_points(corners[front], K)
    pil = Image.fromarray(np.asarray(image, np.uint8))
    draw = ImageDraw.Draw(pil)
    for i, j in BOX_EDGES:
        if front[i] and front[j]:
            draw.line([tuple(uv[i]), tuple(uv[j])], fill=tuple(colour), width=width)
    return np.asarray(pil)


def overlay_box(image, R, t, size, K, label: str | None = None, colour=BOX_COLOUR) -> np.ndarray:
    """One category-level estimate drawn on ``image`` (H, W, 3) uint8: its box (extents
    ``size`` metres, :func:`draw_box`), its axes (half the longest extent long, x red, y green, z
    blue) and ``label`` (e.g. the class name) at the box's top-most projected corner."""
    image = np.asarray(image, np.uint8)
    h, w = image.shape[:2]
    line = max(1, round(min(h, w) / 240))
    out = draw_box(image, R, t, size, K, colour, width=line)
    out = draw_axes(out, R, t, K, 0.5 * float(np.max(size)), width=line)
    corners = box_corners(R, t, size)
    if label and np.all(corners[:, 2] > NEAR_M):
        uv = project_points(corners, K)
        u, v = uv[np.argmin(uv[:, 1])]
        pil = Image.fromarray(out)
        ImageDraw.Draw(pil).text((float(u), float(v) - 12), label, fill=tuple(colour))
        out = np.asarray(pil)
    return out
