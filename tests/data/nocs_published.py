"""A tiny copy of the published NOCS layout, written from scratch (nothing from ssconv_jax).

Layout and encodings as the NOCS download and as the original SS-Conv / SPD / DualPoseNet
read them (their loaders use OpenCV, which reads BGR; the rules below are in file order):

* ``Real/{train,test}/scene_<N>/<4 digits>_*`` and ``CAMERA/{train,val}/<5 digits>/<4 digits>_*``
  (the capitalised spelling of the original, SPD and DualPoseNet);
* ``_color.png`` RGB uint8; ``_coord.png`` RGB uint8, R = x * 255, G = y * 255,
  B = (1 - z) * 255 (OpenCV reads B, G, R and the loaders reorder to R, G, B, then flip z),
  0 outside objects; ``_mask.png`` uint8 instance ids, 255 background (REAL: one channel;
  CAMERA: three equal channels, of which the loaders take the third in OpenCV order, R);
* ``_depth.png``: REAL uint16 millimetres; CAMERA three channels uint8 with depth = G * 256 + R
  (OpenCV channels 1 and 2) and 32001 where there is no object;
  ``camera_full_depths/<split>/<scene>/<frame>_composed.png``: uint16 mm (objects + table);
* ``_meta.txt``: ``inst_id class_id model_name`` (REAL) / ``inst_id class_id synset model_id``
  (CAMERA), class 0 a distractor;
* ``obj_models/real_<split>/<model>.txt``: 3 metric box extents; CAMERA
  ``obj_models/<split>/<synset>/<model_id>/bbox.txt``: max corner row, min corner row of the
  unit-diagonal model;
* ``gts/real_test/results_real_test_scene_1_0000.pkl`` and ``gts/val/results_val_00000_0000.pkl``:
  dicts of gt_class_ids int32 (n,), gt_bboxes int32 (n, 4) [y1, x1, y2, x2], gt_RTs float64
  (n, 4, 4) sRT (s = box diagonal in metres), gt_scales float32 (n, 3) unit-diagonal extents,
  gt_handle_visibility int64 (n,), image_path;
* Mask R-CNN detections ``segmentation_results/REAL275/results_test_scene_1_0000.pkl``
  (DualPoseNet / the original): image_path, pred_class_ids int32, pred_scores float32,
  pred_masks bool (H, W, n), pred_bboxes int32 (n, 4), and the gt_* fields.

Objects are boxes ray-cast exactly; the truth of every instance is returned.
"""

from __future__ import annotations

import os
import pickle

import numpy as np
from PIL import Image

W, H = 640, 480
REAL_K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
CAMERA_K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
TABLE_MM = 1100
ENCODED_INVALID = 32001
SYNSET = {1: "02876657", 5: "03642806", 6: "03797390", 2: "02880940"}


def rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _ray_box(K, R, t, ext):
    """Depth (H, W) of the first hit of each pixel's ray (x = (col - cx) z / fx) with the box
    (inf where missed) and the hit points in the object frame (H, W, 3)."""
    rows, cols = np.mgrid[0:H, 0:W]
    d = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    o = -R.T @ t
    do = d @ R  # R^T d per pixel
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-ext / 2 - o) / do
        t2 = (ext / 2 - o) / do
    tmin = np.nanmax(np.minimum(t1, t2), -1)
    tmax = np.nanmin(np.maximum(t1, t2), -1)
    hit = (tmax >= tmin) & (tmin > 0)
    z = np.where(hit, tmin, np.inf)
    p = o + z[..., None] * do
    return z, p


def render(K, objects):
    """objects: list of dicts inst_id, R, t, ext (metric). Returns depth_m, mask, nocs (H, W, 3)."""
    depth = np.full((H, W), np.inf)
    mask = np.full((H, W), 255, np.uint8)
    nocs = np.zeros((H, W, 3))
    for ob in objects:
        z, p = _ray_box(K, ob["R"], ob["t"], ob["ext"])
        near = z < depth
        depth[near] = z[near]
        mask[near] = ob["inst_id"]
        nocs[near] = np.clip(p[near] / np.linalg.norm(ob["ext"]) + 0.5, 0.0, 1.0)
    return depth, mask, nocs


def _png(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(arr).save(path)


def _srt(ob):
    s = np.linalg.norm(ob["ext"])
    out = np.eye(4)
    out[:3, :3] = s * ob["R"]
    out[:3, 3] = ob["t"]
    return out


def _bbox(m):
    r, c = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    return [r[0], c[0], r[-1] + 1, c[-1] + 1]


def _scene_objects(rng, classes):
    """Boxes spread over the image, 0.55-0.8 m away, random rotations."""
    objs = []
    xs = np.linspace(-0.16, 0.16, len(classes))
    for k, cid in enumerate(classes):
        ext = rng.uniform([0.06, 0.08, 0.05], [0.12, 0.16, 0.10])
        t = np.array([xs[k], rng.uniform(-0.06, 0.06), rng.uniform(0.55, 0.8)])
        objs.append({"inst_id": k + 1, "class_id": cid, "R": rotation(rng), "t": t, "ext": ext})
    return objs


def write_frame(root, source, split, scene, frame, objs, with_distractor=False):
    folder = os.path.join(root, source, split, scene)
    prefix = os.path.join(folder, f"{frame:04d}")
    K = REAL_K if source == "Real" else CAMERA_K
    depth, mask, nocs = render(K, objs)
    color = np.zeros((H, W, 3), np.uint8)
    color[...] = (90, 110, 130)
    for ob in objs:
        color[mask == ob["inst_id"]] = (40 * ob["class_id"], 200 - 20 * ob["class_id"], 120)
    _png(prefix + "_color.png", color)
    coord = np.zeros((H, W, 3), np.uint8)
    fg = mask != 255
    coord[fg, 0] = np.round(nocs[fg, 0] * 255)
    coord[fg, 1] = np.round(nocs[fg, 1] * 255)
    coord[fg, 2] = np.round((1.0 - nocs[fg, 2]) * 255)
    _png(prefix + "_coord.png", coord)
    obj_mm = np.where(fg, np.round(depth * 1000), 0).astype(np.int64)
    if source == "Real":
        d = np.where(fg, obj_mm, TABLE_MM).astype(np.uint16)
        _png(prefix + "_depth.png", d)
        _png(prefix + "_mask.png", mask)
    else:
        enc = np.where(fg, obj_mm, ENCODED_INVALID)
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0] = enc & 255  # R: low byte (OpenCV channel 2)
        rgb[..., 1] = enc >> 8  # G: high byte (OpenCV channel 1)
        _png(prefix + "_depth.png", rgb)
        _png(prefix + "_mask.png", np.repeat(mask[..., None], 3, axis=2))
        comp = os.path.join(root, "camera_full_depths", split, scene, f"{frame:04d}_composed.png")
        _png(comp, np.where(fg, obj_mm, TABLE_MM).astype(np.uint16))
    lines = []
    for ob in objs:
        if source == "Real":
            lines.append(f"{ob['inst_id']} {ob['class_id']} {ob['model']}")
        else:
            lines.append(f"{ob['inst_id']} {ob['class_id']} {SYNSET[ob['class_id']]} {ob['model']}")
    if with_distractor:  # a class-0 object that is in meta.txt but not in the mask
        lines.append(f"{len(objs) + 1} 0 " + ("distractor_norm" if source == "Real"
                                               else "02999999 distractor0"))
    with open(prefix + "_meta.txt", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    truth = []
    for ob in objs:
        m = mask == ob["inst_id"]
        truth.append({"inst_id": ob["inst_id"], "class_id": ob["class_id"], "RT": _srt(ob),
                      "scales": ob["ext"] / np.linalg.norm(ob["ext"]), "bbox": _bbox(m),
                      "mask": m, "pixels": int(m.sum())})
    return prefix, truth


def _size_files(root, source, split, objs):
    for ob in objs:
        if source == "Real":
            path = os.path.join(root, "obj_models", f"real_{split}", ob["model"] + ".txt")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "w") as fh:
                fh.write(" ".join(f"{v:.6f}" for v in ob["ext"]) + "\n")
        else:
            half = ob["ext"] / np.linalg.norm(ob["ext"]) / 2
            path = os.path.join(root, "obj_models", split, SYNSET[ob["class_id"]], ob["model"],
                                "bbox.txt")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "w") as fh:
                fh.write(" ".join(f"{v:.6f}" for v in half) + "\n")
                fh.write(" ".join(f"{-v:.6f}" for v in half) + "\n")


def _gt_pickle(truth, image_path, handle=None):
    n = len(truth)
    return {"image_path": image_path,
            "gt_class_ids": np.array([t["class_id"] for t in truth], np.int32),
            "gt_bboxes": np.array([t["bbox"] for t in truth], np.int32).reshape(n, 4),
            "gt_RTs": np.array([t["RT"] for t in truth], np.float64).reshape(n, 4, 4),
            "gt_scales": np.array([t["scales"] for t in truth], np.float32).reshape(n, 3),
            "gt_handle_visibility": np.array(handle if handle is not None else [1] * n, np.int64)}


def _dump(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(obj, fh)


def write_published_nocs(root, seed=0):
    """Write the fixture under ``root``; returns {prefix: [truth per instance]} and the
    detection file's path (one real/test frame)."""
    rng = np.random.default_rng(seed)
    truth = {}
    # REAL train: 2 frames of one scene, models named as NOCS's (..._norm)
    ext = {}
    for f in range(2):
        objs = _scene_objects(rng, (1, 6, 5))
        for ob, name in zip(objs, ("bottle_red_stanford_norm", "mug_brown_starbucks_norm",
                                   "laptop_air_xin_norm"), strict=True):
            ob["model"] = name
            ob["ext"] = ext.setdefault(name, ob["ext"])  # a model keeps its size across frames
        _size_files(root, "Real", "train", objs)
        p, t = write_frame(root, "Real", "train", "scene_1", f, objs, with_distractor=f == 0)
        truth[p] = t
    # CAMERA train: 1 frame (encoded depth + composed depth)
    objs = _scene_objects(rng, (2, 6))
    for k, ob in enumerate(objs):
        ob["model"] = f"model{k:02d}abc"
    _size_files(root, "CAMERA", "train", objs)
    p, t = write_frame(root, "CAMERA", "train", "00000", 0, objs)
    truth[p] = t
    # REAL test: 1 frame, published gts (the mug's handle not visible) + detections
    objs = _scene_objects(rng, (1, 6))
    for ob, name in zip(objs, ("bottle_shampoo_norm", "mug_white_green_norm"), strict=True):
        ob["model"] = name
    p, t = write_frame(root, "Real", "test", "scene_1", 0, objs)
    truth[p] = t
    hv = [1, 0]
    for ti, h in zip(t, hv, strict=True):
        ti["handle_visible"] = bool(h)
    gts = _gt_pickle(t, "data/real/test/scene_1/0000", hv)
    _dump(os.path.join(root, "gts", "real_test", "results_real_test_scene_1_0000.pkl"), gts)
    det = dict(gts)
    masks = np.stack([ti["mask"] for ti in t] + [np.zeros((H, W), bool)], -1)
    masks[200:230, 20:60, -1] = True  # a false positive on the background
    det.update(pred_class_ids=np.array([1, 6, 4], np.int32),
               pred_scores=np.array([0.98, 0.91, 0.40], np.float32), pred_masks=masks,
               pred_bboxes=np.array([ti["bbox"] for ti in t] + [[200, 20, 230, 60]], np.int32))
    det_path = os.path.join(root, "segmentation_results", "REAL275", "results_test_scene_1_0000.pkl")
    _dump(det_path, det)
    # CAMERA val: 1 frame with published gts
    objs = _scene_objects(rng, (5,))
    objs[0]["model"] = "valmodel00"
    p, t = write_frame(root, "CAMERA", "val", "00000", 0, objs)
    truth[p] = t
    _dump(os.path.join(root, "gts", "val", "results_val_00000_0000.pkl"),
          _gt_pickle(t, "data/camera/val/00000/0000"))
    return truth, det_path
