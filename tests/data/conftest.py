"""Fixtures of the data tests: a small synthetic dataset (generated once per session) and
hand-written fixtures of the real BOP and DenseFusion layouts."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh
import yaml
from PIL import Image

# ---------------------------------------------------------------------------------------------
# the synthetic dataset

SYNTH_OBJECTS = (1, 2, 5)
SYNTH_SEED = 7
SYNTH_SIZE = (160, 120)


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    from ssconv_jax.data.synth.bop_scenes import generate_bop_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_bop_dataset(root, n_train=3, n_test=2, objects=SYNTH_OBJECTS, seed=SYNTH_SEED,
                         image_size=SYNTH_SIZE, progress=False, backend="numpy")
    return root


# ---------------------------------------------------------------------------------------------
# a real-spec BOP fixture (LM-O style: several objects per image), written without our writer

K_FIX = np.array([[150.0, 0.0, 40.0], [0.0, 152.0, 30.0], [0.0, 0.0, 1.0]])
W_FIX, H_FIX = 80, 60
DEPTH_SCALE_FIX = 0.1  # depth value * 0.1 = mm
PLANE_DEPTH_MM = 700.0


def rot_x(deg):
    a = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def write_png(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(arr).save(path)


def write_box_ply(path, extents_mm):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    mesh = trimesh.creation.box(extents=extents_mm)
    with open(path, "wb") as fh:
        fh.write(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))


#: rectangles (row0, row1, col0, col1) of the visible mask of each annotation, per image
FIX_RECTS = {0: [(10, 20, 10, 30), (30, 50, 40, 70)], 1: [(5, 15, 5, 15), (20, 25, 20, 25)]}
FIX_OBJS = {0: [1, 2], 1: [2, 1]}


def fixture_pose(im_id, gt_id):
    R = rot_x(10.0 * (im_id + 1) + gt_id)
    t = np.array([10.0 * gt_id - 5.0, 3.0 * im_id, PLANE_DEPTH_MM])
    return R, t


def write_bop_fixture(root):
    """Two objects, one scene (id 48, as in LM-O), two images with two annotations each."""
    root = str(root)
    write_box_ply(os.path.join(root, "models", "obj_000001.ply"), (40.0, 60.0, 80.0))
    write_box_ply(os.path.join(root, "models", "obj_000002.ply"), (100.0, 50.0, 20.0))
    info = {
        "1": {"diameter": float(np.linalg.norm([40, 60, 80])), "min_x": -20.0, "min_y": -30.0,
              "min_z": -40.0, "size_x": 40.0, "size_y": 60.0, "size_z": 80.0},
        "2": {"diameter": float(np.linalg.norm([100, 50, 20])), "min_x": -50.0, "min_y": -25.0,
              "min_z": -10.0, "size_x": 100.0, "size_y": 50.0, "size_z": 20.0,
              "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]},
    }
    with open(os.path.join(root, "models", "models_info.json"), "w") as fh:
        json.dump(info, fh)
    with open(os.path.join(root, "camera.json"), "w") as fh:
        json.dump({"cx": 40.0, "cy": 30.0, "depth_scale": DEPTH_SCALE_FIX, "fx": 150.0,
                   "fy": 152.0, "height": H_FIX, "width": W_FIX}, fh)
    sdir = os.path.join(root, "test", "000048")
    cams, gts, infos = {}, {}, {}
    for im_id, rects in FIX_RECTS.items():
        rgb = np.zeros((H_FIX, W_FIX, 3), np.uint8)
        rgb[..., 0] = np.arange(W_FIX, dtype=np.uint8)[None, :]
        rgb[..., 1] = np.arange(H_FIX, dtype=np.uint8)[:, None]
        rgb[..., 2] = 17 * im_id
        depth = np.full((H_FIX, W_FIX), PLANE_DEPTH_MM / DEPTH_SCALE_FIX, dtype=np.uint16)
        depth[0, :] = 0  # a missing row
        write_png(os.path.join(sdir, "rgb", f"{im_id:06d}.png"), rgb)
        write_png(os.path.join(sdir, "depth", f"{im_id:06d}.png"), depth)
        cams[str(im_id)] = {"cam_K": K_FIX.ravel().tolist(), "depth_scale": DEPTH_SCALE_FIX}
        gts[str(im_id)] = []
        infos[str(im_id)] = []
        for gt_id, (r0, r1, c0, c1) in enumerate(rects):
            R, t = fixture_pose(im_id, gt_id)
            gts[str(im_id)].append({"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(),
                                    "obj_id": FIX_OBJS[im_id][gt_id]})
            visib = np.zeros((H_FIX, W_FIX), np.uint8)
            visib[r0:r1, c0:c1] = 255
            full = visib.copy()
            full[max(r0 - 2, 0):r1, c0:c1] = 255
            name = f"{im_id:06d}_{gt_id:06d}.png"
            write_png(os.path.join(sdir, "mask_visib", name), visib)
            write_png(os.path.join(sdir, "mask", name), full)
            n_all, n_vis = int((full > 0).sum()), int((visib > 0).sum())
            infos[str(im_id)].append({
                "bbox_obj": [c0, max(r0 - 2, 0), c1 - c0, r1 - max(r0 - 2, 0)],
                "bbox_visib": [c0, r0, c1 - c0, r1 - r0], "px_count_all": n_all,
                "px_count_valid": n_all, "px_count_visib": n_vis,
                "visib_fract": n_vis / n_all})
    for name, obj in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
        with open(os.path.join(sdir, f"{name}.json"), "w") as fh:
            json.dump(obj, fh)
    return root


@pytest.fixture
def bop_fixture(tmp_path):
    return write_bop_fixture(tmp_path / "lmo")


# ---------------------------------------------------------------------------------------------
# a DenseFusion Linemod_preprocessed fixture: folders 01 and 02; 02 annotates several objects

DF_K = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]
DF_W, DF_H = 64, 48
DF_FRAMES = (0, 1, 2)


def df_pose(obj_id, frame):
    return rot_x(5.0 * frame + obj_id), np.array([obj_id * 1.0, -2.0 * frame, 800.0 + frame])


def write_densefusion_fixture(root):
    root = str(root)
    info_yml = {}
    for obj_id, ext in ((1, (30.0, 40.0, 50.0)), (2, (120.0, 60.0, 90.0)),
                        (5, (60.0, 60.0, 100.0)), (9, (50.0, 40.0, 40.0))):
        write_box_ply(os.path.join(root, "models", f"obj_{obj_id:02d}.ply"), ext)
        info_yml[obj_id] = {"diameter": float(np.linalg.norm(ext)), "min_x": -ext[0] / 2,
                            "min_y": -ext[1] / 2, "min_z": -ext[2] / 2, "size_x": ext[0],
                            "size_y": ext[1], "size_z": ext[2]}
    with open(os.path.join(root, "models", "models_info.yml"), "w") as fh:
        yaml.safe_dump(info_yml, fh)
    for obj_id in (1, 2):
        folder = os.path.join(root, "data", f"{obj_id:02d}")
        gt, info = {}, {}
        for frame in DF_FRAMES:
            rgb = np.full((DF_H, DF_W, 3), 40 * obj_id + frame, np.uint8)
            depth = np.full((DF_H, DF_W), 800 + frame, np.uint16)
            mask = np.zeros((DF_H, DF_W, 3), np.uint8)
            mask[10:20 + frame, 10:30] = 255
            write_png(os.path.join(folder, "rgb", f"{frame:04d}.png"), rgb)
            write_png(os.path.join(folder, "depth", f"{frame:04d}.png"), depth)
            write_png(os.path.join(folder, "mask", f"{frame:04d}.png"), mask)
            others = [5, obj_id, 9] if obj_id == 2 else [obj_id]
            entries = []
            for o in others:
                R, t = df_pose(o, frame)
                entries.append({"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(),
                                "obj_bb": [10, 10, 20, 10 + frame], "obj_id": o})
            gt[frame] = entries
            info[frame] = {"cam_K": DF_K, "depth_scale": 1.0}
            seg = np.zeros((DF_H, DF_W), np.uint8)
            seg[12:18, 12:20] = 255
            write_png(os.path.join(root, "segnet_results", f"{obj_id:02d}_label",
                                   f"{frame:04d}_label.png"), seg)
        with open(os.path.join(folder, "gt.yml"), "w") as fh:
            yaml.safe_dump(gt, fh)
        with open(os.path.join(folder, "info.yml"), "w") as fh:
            yaml.safe_dump(info, fh)
        with open(os.path.join(folder, "train.txt"), "w") as fh:
            fh.write("0001\n")
        with open(os.path.join(folder, "test.txt"), "w") as fh:
            fh.write("0000\n0002\n")
    return root


@pytest.fixture
def df_fixture(tmp_path):
    return write_densefusion_fixture(tmp_path / "Linemod_preprocessed")


# ---------------------------------------------------------------------------------------------
# exact point-to-surface distance (trimesh.proximity would need rtree)


def _distance_to_mesh(points, vertices, faces, k=16):
    """(P,) distance of each point to the triangle mesh (vertices (V, 3), faces (F, 3))."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    _, idx = cKDTree(tri.mean(axis=1)).query(points, k=k)
    rep = np.repeat(points, k, axis=0)
    cp = trimesh.triangles.closest_point(tri[idx.ravel()], rep)
    return np.linalg.norm(cp - rep, axis=1).reshape(len(points), k).min(axis=1)


@pytest.fixture(scope="session")
def distance_to_mesh():
    return _distance_to_mesh
