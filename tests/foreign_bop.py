"""A BOP-format dataset written by a tool chain independent of :mod:`ssconv_jax.data.synth.bop_scenes`.

Hand-placed boxes (a symmetric cube and an asymmetric box) are rendered by an analytic
ray / oriented-box intersection per pixel (numpy), images go through PIL, annotations through
``json`` and the meshes through a small ASCII PLY writer of this module. Nothing here imports
``ssconv_jax``, so the fixture can check the readers rather than mirror them.

Conventions of the BOP format: camera point = R @ model point + t, t and meshes in mm, depth
value * depth_scale = mm, JSON keys are strings of integers, rotations 9 numbers row-major.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

#: LineMOD intrinsics at 640 x 480 (notes/DATASETS.md)
LM_FX, LM_FY, LM_CX, LM_CY = 572.4114, 573.57043, 325.2611, 242.04899
LM_SIZE = (640, 480)

OBJ_BOX = 2  # asymmetric (scored with ADD)
OBJ_CUBE = 10  # flagged with symmetries_discrete (scored with ADD-S)
EXTENTS_MM = {OBJ_BOX: (90.0, 60.0, 40.0), OBJ_CUBE: (70.0, 70.0, 70.0)}
#: one colour per face (-x, +x, -y, +y, -z, +z)
FACE_COLOURS = {
    OBJ_BOX: np.array([[200, 30, 30], [30, 200, 30], [30, 30, 200], [200, 200, 30],
                       [200, 30, 200], [30, 200, 200]], np.uint8),
    OBJ_CUBE: np.array([[250, 120, 0], [120, 250, 0], [0, 120, 250], [250, 0, 120],
                        [120, 0, 250], [0, 250, 120]], np.uint8),
}
BACKGROUND_RGB = (90, 90, 90)
PLANE_Z0_MM, PLANE_SLOPE = 700.0, 0.25  # table plane z = 700 + 0.25 y (camera frame, mm)


def axis_angle(axis, deg) -> np.ndarray:
    """Rotation matrix (Rodrigues) about ``axis`` by ``deg`` degrees."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    th = np.deg2rad(deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)


#: per image: (obj_id, axis, angle (deg), t (mm)) of each annotation, hand placed; image 1 has
#: the box in front of the cube, so that mask and mask_visib differ
BASE_POSES = (
    ((OBJ_CUBE, (1, 1, 0), 35.0, (-45.0, 5.0, 450.0)), (OBJ_BOX, (0, 1, 1), -25.0, (45.0, -5.0, 480.0))),
    ((OBJ_CUBE, (1, 0, 0.3), 40.0, (-30.0, -20.0, 500.0)), (OBJ_BOX, (0, 0, 1), 20.0, (10.0, 0.0, 420.0))),
    ((OBJ_BOX, (1, 0, 0), 70.0, (-40.0, -20.0, 520.0)), (OBJ_CUBE, (1, -1, 1), 60.0, (40.0, 25.0, 550.0))),
)


def scaled_intrinsics(width: int, height: int) -> np.ndarray:
    """LineMOD K rescaled to ``width`` x ``height`` (pixel centres at integer coordinates)."""
    sx, sy = width / LM_SIZE[0], height / LM_SIZE[1]
    return np.array([[LM_FX * sx, 0.0, (LM_CX + 0.5) * sx - 0.5],
                     [0.0, LM_FY * sy, (LM_CY + 0.5) * sy - 0.5],
                     [0.0, 0.0, 1.0]])


def image_poses(im_id: int):
    """[(obj_id, R, t_mm)] of image ``im_id``; images past the hand-placed three repeat them
    turned about z and pushed back."""
    turn, push = 15.0 * (im_id // len(BASE_POSES)), 20.0 * (im_id // len(BASE_POSES))
    out = []
    for obj_id, axis, deg, t in BASE_POSES[im_id % len(BASE_POSES)]:
        R = axis_angle((0, 0, 1), turn) @ axis_angle(axis, deg)
        out.append((obj_id, R, np.array(t) + np.array([0.0, 0.0, push])))
    return out


def box_mesh(extents_mm, n_div: int = 6):
    """Vertices (V, 3) mm and triangles (F, 3) of a box centred at the origin, each face a
    ``n_div`` x ``n_div`` grid (vertices shared along edges)."""
    h = np.asarray(extents_mm, np.float64) / 2.0
    index: dict[tuple, int] = {}
    verts, faces = [], []

    def vid(p):
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(verts)
            verts.append(p)
        return index[key]

    g = np.linspace(-1.0, 1.0, n_div + 1)
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        for sign in (-1.0, 1.0):
            ids = np.empty((n_div + 1, n_div + 1), int)
            for i, u in enumerate(g):
                for j, v in enumerate(g):
                    p = np.zeros(3)
                    p[axis], p[a], p[b] = sign * h[axis], u * h[a], v * h[b]
                    ids[i, j] = vid(p)
            for i in range(n_div):
                for j in range(n_div):
                    q = ids[i, j], ids[i + 1, j], ids[i + 1, j + 1], ids[i, j + 1]
                    tri = [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
                    if sign < 0:
                        tri = [t[::-1] for t in tri]
                    faces.extend(tri)
    return np.array(verts), np.array(faces, int)


def write_ascii_ply(path, vertices_mm, faces, colour=(128, 128, 128)):
    """Our own ASCII PLY writer: vertices (float x y z, uchar red green blue) and triangles."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    lines = ["ply", "format ascii 1.0", "comment written by tests/foreign_bop.py",
             f"element vertex {len(vertices_mm)}", "property float x", "property float y",
             "property float z", "property uchar red", "property uchar green",
             "property uchar blue", f"element face {len(faces)}",
             "property list uchar int vertex_indices", "end_header"]
    r, g, b = colour
    lines += [f"{x:.6f} {y:.6f} {z:.6f} {r} {g} {b}" for x, y, z in vertices_mm]
    lines += [f"3 {i} {j} {k}" for i, j, k in faces]
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def ray_box(dirs, R, t_mm, extents_mm):
    """First hit of camera rays ``s * dirs`` (P, 3) with an oriented box: (P,) ray parameter
    (inf on a miss) and (P,) hit face index 0..5 (-x, +x, -y, +y, -z, +z)."""
    h = np.asarray(extents_mm, np.float64) / 2.0
    o = -R.T @ t_mm  # camera centre in the model frame
    d = dirs @ R  # (R^T d) per row
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-h - o) / d
        t2 = (h - o) / d
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    s_in, s_out = near.max(axis=1), far.min(axis=1)
    hit = (s_out >= s_in) & (s_in > 0)
    axis = near.argmax(axis=1)
    # entering through the face whose normal opposes the ray
    sign_pos = np.take_along_axis(d, axis[:, None], 1)[:, 0] < 0
    face = 2 * axis + sign_pos.astype(int)
    return np.where(hit, s_in, np.inf), face


def distance_to_box_surface_mm(points_m, R, t_mm, extents_mm) -> np.ndarray:
    """(P,) exact distance (mm) of camera-frame points (metres) to the posed box surface."""
    q = (np.asarray(points_m, np.float64) * 1000.0 - t_mm) @ R  # model frame, mm
    h = np.asarray(extents_mm, np.float64) / 2.0
    excess = np.abs(q) - h
    worst = excess.max(axis=1)
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1)
    return np.where(worst > 0, outside, -worst)


@dataclass
class ForeignBop:
    """What was written: root, split, scene_id, K, depth_scale, size (W, H), the objects
    (obj_id -> extents_mm, vertices_mm, faces, diameter_mm, symmetric) and the ground truth
    (list of dicts scene_id, im_id, gt_id, obj_id, R, t_m)."""

    root: str
    split: str
    scene_id: int
    K: np.ndarray
    depth_scale: float
    size: tuple
    objects: dict = field(default_factory=dict)
    gt: list = field(default_factory=list)

    def gt_pose(self, im_id: int, gt_id: int):
        for g in self.gt:
            if g["im_id"] == im_id and g["gt_id"] == gt_id:
                return g
        raise KeyError((im_id, gt_id))


def _bbox(mask):
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return [-1, -1, 0, 0]
    return [int(cols.min()), int(rows.min()), int(cols.max() - cols.min() + 1),
            int(rows.max() - rows.min() + 1)]


def _write_png(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(arr).save(path)


def _dump(path, obj):
    with open(path, "w") as fh:
        json.dump(obj, fh, indent=1)


def write_cube_bop_dataset(root, n_images: int = 3, depth_scale: float = 1.0,
                           size: tuple = (160, 120), split: str = "test", scene_id: int = 1,
                           holes: bool = True) -> ForeignBop:
    """Write the dataset under ``root`` and return what it holds.

    Args:
        n_images: images in the one scene; each shows both objects (image 1: the box in front
            of the cube).
        depth_scale: depth PNG value * depth_scale = mm (1.0 or 0.1 say).
        size: (W, H); the LineMOD intrinsics are rescaled to it.
        holes: zero the depth of a regular ~3 % of the pixels (missing measurements).
    """
    root = os.fspath(root)
    W, H = size
    K = scaled_intrinsics(W, H)
    info = ForeignBop(root, split, scene_id, K, float(depth_scale), (W, H))
    models_info = {}
    for obj_id, ext in EXTENTS_MM.items():
        v, f = box_mesh(ext)
        write_ascii_ply(os.path.join(root, "models", f"obj_{obj_id:06d}.ply"), v, f)
        diam = float(np.linalg.norm(ext))
        sym = obj_id == OBJ_CUBE
        entry = {"diameter": diam}
        for i, c in enumerate("xyz"):
            entry[f"min_{c}"] = -ext[i] / 2.0
            entry[f"size_{c}"] = ext[i]
        if sym:
            syms = [axis_angle((0, 0, 1), 90), axis_angle((0, 0, 1), 180),
                    axis_angle((0, 0, 1), 270), axis_angle((1, 0, 0), 90),
                    axis_angle((0, 1, 0), 90)]
            entry["symmetries_discrete"] = [
                np.block([[np.round(S), np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
                .ravel().tolist() for S in syms]
        models_info[str(obj_id)] = entry
        info.objects[obj_id] = {"extents_mm": np.array(ext), "vertices_mm": v, "faces": f,
                                "diameter_mm": diam, "symmetric": sym}
    _dump(os.path.join(root, "models", "models_info.json"), models_info)
    _dump(os.path.join(root, "camera.json"),
          {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": float(depth_scale), "fx": K[0, 0],
           "fy": K[1, 1], "height": H, "width": W})

    rows, cols = np.mgrid[0:H, 0:W]
    dirs = np.stack([(cols.ravel() - K[0, 2]) / K[0, 0], (rows.ravel() - K[1, 2]) / K[1, 1],
                     np.ones(H * W)], axis=1)  # z = 1: the ray parameter is the depth
    plane_z = PLANE_Z0_MM / (1.0 - PLANE_SLOPE * dirs[:, 1])
    hole = (rows * 7 + cols * 3) % 29 == 0 if holes else np.zeros((H, W), bool)
    sdir = os.path.join(root, split, f"{scene_id:06d}")
    cams, gts, infos = {}, {}, {}
    for im_id in range(n_images):
        poses = image_poses(im_id)
        hits = [ray_box(dirs, R, t, EXTENTS_MM[o]) for o, R, t in poses]
        z_all = np.stack([h[0] for h in hits])  # (objects, P)
        nearest = z_all.argmin(axis=0)
        z = np.minimum(z_all.min(axis=0), plane_z)
        rgb = np.empty((H * W, 3), np.uint8)
        rgb[:] = BACKGROUND_RGB
        masks_full, masks_visib = [], []
        for k, ((o, _, _), (zk, face)) in enumerate(zip(poses, hits, strict=True)):
            full = np.isfinite(zk)
            visib = full & (nearest == k)
            rgb[visib] = FACE_COLOURS[o][face[visib]]
            masks_full.append(full.reshape(H, W))
            masks_visib.append(visib.reshape(H, W))
        depth = np.round(z / depth_scale).reshape(H, W)
        assert depth.max() < 65536
        depth = depth.astype(np.uint16)
        depth[hole] = 0
        _write_png(os.path.join(sdir, "rgb", f"{im_id:06d}.png"), rgb.reshape(H, W, 3))
        _write_png(os.path.join(sdir, "depth", f"{im_id:06d}.png"), depth)
        cams[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": float(depth_scale)}
        gts[str(im_id)], infos[str(im_id)] = [], []
        for gt_id, (o, R, t) in enumerate(poses):
            gts[str(im_id)].append({"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(),
                                    "obj_id": o})
            full, visib = masks_full[gt_id], masks_visib[gt_id]
            assert visib.sum() > 20, "the hand-placed poses must keep every object visible"
            name = f"{im_id:06d}_{gt_id:06d}.png"
            _write_png(os.path.join(sdir, "mask", name), full.astype(np.uint8) * 255)
            _write_png(os.path.join(sdir, "mask_visib", name), visib.astype(np.uint8) * 255)
            n_all = int(full.sum())
            infos[str(im_id)].append({
                "bbox_obj": _bbox(full), "bbox_visib": _bbox(visib), "px_count_all": n_all,
                "px_count_valid": int((full & (depth > 0)).sum()),
                "px_count_visib": int(visib.sum()), "visib_fract": float(visib.sum() / n_all)})
            info.gt.append({"scene_id": scene_id, "im_id": im_id, "gt_id": gt_id, "obj_id": o,
                            "R": R, "t_m": t / 1000.0})
    _dump(os.path.join(sdir, "scene_camera.json"), cams)
    _dump(os.path.join(sdir, "scene_gt.json"), gts)
    _dump(os.path.join(sdir, "scene_gt_info.json"), infos)
    return info
