"""3D IoU of posed boxes (NOCS protocol), exact and as the published code computes it.

Conventions (notes/DATASETS.md): a pose is an sRT (4, 4): upper 3x3 = s R, last column t in
metres, camera point = sRT @ (x, 1) for x in the object's NOCS-centred frame; ``scales`` (3,) are
the box extents in that frame, so the box is ``[-scales/2, scales/2]`` mapped by the sRT. Pure
numpy (scipy for the convex hull).

3D IoU, three ways:

* :func:`iou_3d` — **exact** IoU of the two oriented boxes (volume of the convex intersection).
* :func:`iou_3d_aabb` — the protocol as described: axis-aligned bounds of the transformed corners
  (min / max **per coordinate**), then box IoU. Equals the exact value for axis-aligned boxes,
  over-counts volume for rotated ones.
* :func:`iou_3d_nocs_legacy` — what the NOCS reference code computes: it takes min / max over
  the wrong array axis (per corner, over x, y, z), then multiplies 8 "extents". The value is not
  a volume ratio (a 10 cm cube 60 cm in front of the camera, shifted 2 cm sideways: 0.939
  instead of 0.667; it even depends on where the boxes are). **Only for comparison with published
  tables**; never use it to judge a model.

Symmetric classes (:func:`~ssconv_jax.data.readers.nocs.is_nocs_symmetric`: bottle, bowl, can;
mug when its handle is not visible): :func:`class_iou` is the max over 20 rotations of the
*first* box (pass the ground truth first) about its own y axis.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ssconv_jax.data.readers.nocs import is_nocs_symmetric

__all__ = ["IOU_METHODS", "N_SYMMETRY_ROTATIONS", "box_corners", "check_srt", "class_iou", "iou_3d",
           "iou_3d_aabb", "iou_3d_nocs_legacy", "rotation_y", "transform_box"]

#: the IoU variants of :func:`class_iou` (``method``)
IOU_METHODS = ("exact", "aabb", "legacy")
#: rotations about y over which a symmetric class's IoU is maximised
N_SYMMETRY_ROTATIONS = 20

# corners in the reference order (x, y, z signs: ++ +, ++ -, -+ +, -+ -, +- +, +- -, -- +, -- -)
_CORNER_SIGNS = np.array([[1, 1, 1], [1, 1, -1], [-1, 1, 1], [-1, 1, -1],
                          [1, -1, 1], [1, -1, -1], [-1, -1, 1], [-1, -1, -1]], np.float64)
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                   if np.count_nonzero(_CORNER_SIGNS[i] != _CORNER_SIGNS[j]) == 1])


def check_srt(RT, name: str) -> np.ndarray:
    """``RT`` as a float64 (4, 4) sRT; ValueError naming ``name`` unless finite and (4, 4)."""
    RT = np.asarray(RT, np.float64)
    if RT.shape != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) sRT, got shape {RT.shape}")
    if not np.all(np.isfinite(RT)):
        raise ValueError(f"{name}: contains NaN or inf")
    return RT


def _check_scales(scales, name: str) -> np.ndarray:
    scales = np.asarray(scales, np.float64)
    if scales.shape != (3,):
        raise ValueError(f"{name}: expected (3,) box extents, got shape {scales.shape}")
    if not np.all(np.isfinite(scales)) or np.any(scales < 0):
        raise ValueError(f"{name}: extents must be finite and >= 0, got {scales}")
    return scales


def box_corners(scales) -> np.ndarray:
    """(8, 3) corners ``+-scales/2`` of a box, in the NOCS reference order (x, y, z signs
    ``+++, ++-, -++, -+-, +-+, +--, --+, ---``)."""
    return _CORNER_SIGNS * (_check_scales(scales, "scales") / 2.0)


def transform_box(RT, scales) -> np.ndarray:
    """(8, 3) camera-frame corners of the box ``scales`` posed by ``RT``."""
    RT = check_srt(RT, "RT")
    return box_corners(scales) @ RT[:3, :3].T + RT[:3, 3]


def _aabb_iou(lo1, hi1, lo2, hi2) -> float:
    inter = np.clip(np.minimum(hi1, hi2) - np.maximum(lo1, lo2), 0.0, None).prod()
    union = (hi1 - lo1).prod() + (hi2 - lo2).prod() - inter
    return float(inter / union) if union > 0 else 0.0


def iou_3d_aabb(RT_1, scales_1, RT_2, scales_2) -> float:
    """IoU of the axis-aligned bounds (per coordinate) of the two posed boxes' corners."""
    c1, c2 = transform_box(RT_1, scales_1), transform_box(RT_2, scales_2)
    return _aabb_iou(c1.min(0), c1.max(0), c2.min(0), c2.max(0))


def iou_3d_nocs_legacy(RT_1, scales_1, RT_2, scales_2) -> float:
    """The NOCS reference implementation's "3D IoU", bug included, **for comparison with
    published tables only**.

    It bounds each corner over its own three coordinates (``max(x_i, y_i, z_i)``, ``min(...)``
    for corner i) instead of each coordinate over the 8 corners, intersects these 8 "intervals"
    of the two boxes corner by corner (in the order of :func:`box_corners`) and multiplies them.
    The result is not a volume ratio (it depends on where the boxes are in the camera frame) and
    is usually higher than the true IoU.
    """
    c1, c2 = transform_box(RT_1, scales_1), transform_box(RT_2, scales_2)
    hi1, lo1 = c1.max(1), c1.min(1)  # (8,): the axis bug
    hi2, lo2 = c2.max(1), c2.min(1)
    overlap = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    inter = 0.0 if overlap.min() < 0 else float(np.prod(overlap))
    union = float(np.prod(hi1 - lo1) + np.prod(hi2 - lo2) - inter)
    return inter / union if union > 0 else 0.0


def _box_frame(RT, scales):
    """Affine map of the unit cube [-1, 1]^3 onto the box: x = M u + t, and its |det|."""
    M = RT[:3, :3] * (scales / 2.0)[None, :]
    return M, RT[:3, 3], abs(float(np.linalg.det(M)))


def _points_inside(u: np.ndarray, tol: float) -> np.ndarray:
    return np.all(np.abs(u) <= 1.0 + tol, axis=-1)


def _edge_face_points(corners_u: np.ndarray, tol: float) -> np.ndarray:
    """Points where the edges of a box (corners given in the other box's unit-cube frame) cross
    the unit cube's faces and lie inside the cube."""
    a = corners_u[_EDGES[:, 0]][:, None, :]  # (12, 1, 3)
    d = corners_u[_EDGES[:, 1]][:, None, :] - a
    axis = np.repeat(np.arange(3), 2)  # the 6 faces: x = -1, x = 1, y = -1, ...
    side = np.tile([-1.0, 1.0], 3)
    a_k, d_k = a[:, :, axis], d[:, :, axis]  # (12, 1, 6)
    ok = np.abs(d_k) > 1e-15
    s = np.where(ok, (side - a_k) / np.where(ok, d_k, 1.0), -1.0)[:, 0, :]  # (12, 6)
    ok = ok[:, 0, :] & (s >= -tol) & (s <= 1.0 + tol)
    p = a + np.clip(s, 0.0, 1.0)[..., None] * d  # (12, 6, 3)
    p = p[ok]
    return p[_points_inside(p, tol)]


def _hull_volume(points: np.ndarray) -> float:

    if len(points) < 4:
        return 0.0
    try:
        return float(ConvexHull(points).volume)
    except QhullError:  # flat (touching boxes) or nearly so
        sv = np.linalg.svd(points - points.mean(0), compute_uv=False)
        if sv[0] == 0 or sv[2] <= 1e-10 * sv[0]:
            return 0.0
        return float(ConvexHull(points, qhull_options="QJ").volume)


def iou_3d(RT_1, scales_1, RT_2, scales_2) -> float:
    """Exact IoU of the two oriented boxes: the volume of their convex intersection over the
    union's volume.

    The intersection's vertices are the corners of either box inside the other and the points
    where an edge of one crosses a face of the other; its volume is their convex hull's. Works in
    the second box's unit-cube frame (IoU is invariant under affine maps), so it also holds for
    sRTs whose 3x3 is any invertible matrix. Identical, nested, touching (IoU 0) and disjoint
    boxes are handled; a box of zero volume has IoU 0.
    """
    RT_1, RT_2 = check_srt(RT_1, "RT_1"), check_srt(RT_2, "RT_2")
    scales_1, scales_2 = _check_scales(scales_1, "scales_1"), _check_scales(scales_2, "scales_2")
    M1, t1, v1 = _box_frame(RT_1, scales_1)
    M2, t2, v2 = _box_frame(RT_2, scales_2)
    if v1 <= 1e-300 or v2 <= 1e-300:
        return 0.0
    c1 = transform_box(RT_1, scales_1)
    c2 = transform_box(RT_2, scales_2)
    if np.any(c1.min(0) > c2.max(0)) or np.any(c2.min(0) > c1.max(0)):
        return 0.0  # disjoint bounds
    tol = 1e-9
    # everything in box 2's frame, where box 2 is the cube [-1, 1]^3 of volume 8
    inv2 = np.linalg.inv(M2)
    c1_in_2 = (c1 - t2) @ inv2.T
    c2_in_1 = (c2 - t1) @ np.linalg.inv(M1).T
    cube = _CORNER_SIGNS
    pts = [c1_in_2[_points_inside(c1_in_2, tol)],
           cube[_points_inside(c2_in_1, tol)],
           _edge_face_points(c1_in_2, tol)]
    # edges of box 2 crossing the faces of box 1: found in box 1's frame, mapped to box 2's
    q = _edge_face_points(c2_in_1, tol)
    pts.append(((q @ M1.T + t1) - t2) @ inv2.T)
    inter = _hull_volume(np.concatenate(pts, axis=0)) * (v2 / 8.0)
    inter = min(inter, v1, v2)
    union = v1 + v2 - inter
    return float(inter / union) if union > 0 else 0.0


_IOU_FUNCTIONS = {"exact": iou_3d, "aabb": iou_3d_aabb, "legacy": iou_3d_nocs_legacy}


def rotation_y(theta: float) -> np.ndarray:
    """(4, 4) rotation by ``theta`` radians about the y axis."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


def class_iou(RT_1, scales_1, RT_2, scales_2, class_id: int, handle_visible: bool = True,
              method: str = "exact") -> float:
    """3D IoU with the symmetric-class rule: for symmetric classes
    (:func:`~ssconv_jax.data.readers.nocs.is_nocs_symmetric`) the max over the first box rotated
    about its own y axis by 2 pi k / 20, k = 0..19.

    Args: pass the ground truth as (RT_1, scales_1). method: "exact" (:func:`iou_3d`), "aabb"
    (:func:`iou_3d_aabb`) or "legacy" (:func:`iou_3d_nocs_legacy`, published-table comparison).
    """
    if method not in _IOU_FUNCTIONS:
        raise ValueError(f"method: expected one of {IOU_METHODS}, got {method!r}")
    fn = _IOU_FUNCTIONS[method]
    if not is_nocs_symmetric(class_id, handle_visible):
        return fn(RT_1, scales_1, RT_2, scales_2)
    RT_1 = check_srt(RT_1, "RT_1")
    return max(fn(RT_1 @ rotation_y(2.0 * np.pi * k / N_SYMMETRY_ROTATIONS), scales_1, RT_2,
                  scales_2) for k in range(N_SYMMETRY_ROTATIONS))
