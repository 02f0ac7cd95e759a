"""A DenseFusion ``Linemod_preprocessed`` tree written by test code that imports nothing from
``ssconv_jax`` (the box renderer and the PLY writer are :mod:`tests.foreign_bop`'s).

The layout, as DenseFusion's ``datasets/linemod/dataset.py`` and ``tools/eval_linemod.py`` read
it::

    models/obj_XX.ply                      mm (ASCII PLY: x y z, colours; DenseFusion reads the
                                           vertex lines after end_header)
    models/models_info.yml                 {id: {diameter, min_x, ..., size_z}} in mm (flow style)
    data/XX/rgb/NNNN.png                   uint8 RGB
    data/XX/depth/NNNN.png                 uint16, millimetres (DenseFusion's cam_scale 1.0)
    data/XX/mask/NNNN.png                  uint8, 3 channels, 255 = object (compared with
                                           [255, 255, 255], channel 0 kept)
    data/XX/gt.yml                         {frame: [{cam_R_m2c: 9 floats row-major, cam_t_m2c: mm,
                                           obj_bb: [x, y, w, h], obj_id}]}; folder 02 lists other
                                           objects too (obj_id 2 is not the first entry)
    data/XX/info.yml                       {frame: {cam_K: 9 floats, depth_scale: 1.0}}
    data/XX/train.txt, test.txt            zero-padded frame numbers, one per line (no newline
                                           after the last)
    segnet_results/XX_label/NNNN_label.png uint8, one channel, 255 = object (compared with 255);
                                           one per test frame

Eggbox (10) and glue (11) are symmetric in DenseFusion's protocol (``symmetry_obj_idx = [7, 8]``
of its 13-object list); its models_info.yml has no symmetry keys. A test frame whose segnet mask
is empty is a lost detection (``eval_linemod.py``: "Lost detection!", left out of the count).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

from tests.foreign_bop import axis_angle, box_mesh, ray_box, scaled_intrinsics, write_ascii_ply

#: LineMOD ids of the fixture (ape, benchvise, eggbox) and their box extents (mm)
EXTENTS_MM = {1: (40.0, 55.0, 75.0), 2: (110.0, 70.0, 60.0), 10: (70.0, 70.0, 70.0)}
#: the folder that annotates a second object (as LineMOD's 02 does), and that object
MULTI_FOLDER, MULTI_OTHER = 2, 10
PLANE_Z_MM = 900.0  # the table behind the objects: a fronto-parallel plane
FACE_RGB = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200], [200, 200, 40],
                     [200, 40, 200], [40, 200, 200]], np.uint8)


@dataclass
class ForeignDenseFusion:
    """What was written: root, K (3, 3), size (W, H), objects {id: extents_mm, vertices_mm,
    faces, diameter_mm}, gt {(folder, frame): [(obj_id, R, t_mm), ...] in gt.yml order},
    train / test {folder: [frames]}, lost [(folder, frame)] (empty segnet masks)."""

    root: str
    K: np.ndarray
    size: tuple
    objects: dict = field(default_factory=dict)
    gt: dict = field(default_factory=dict)
    train: dict = field(default_factory=dict)
    test: dict = field(default_factory=dict)
    lost: list = field(default_factory=list)

    def pose(self, folder: int, frame: int):
        """(R, t_mm) of the folder's own object in a frame."""
        for obj_id, R, t in self.gt[(folder, frame)]:
            if obj_id == folder:
                return R, t
        raise KeyError((folder, frame))


def _png(path, arr):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(arr).save(path)


def _floats(values) -> str:
    return "[" + ", ".join(f"{float(v):.8f}" for v in values) + "]"


def _bbox(mask):
    rows, cols = np.nonzero(mask)
    return [int(cols.min()), int(rows.min()), int(cols.max() - cols.min() + 1),
            int(rows.max() - rows.min() + 1)]


def _frame_poses(rng, folder: int):
    """[(obj_id, R, t_mm)]: the folder's object near the image centre; folder 02 also shows
    MULTI_OTHER beside it, listed first (so a reader must pick by obj_id)."""
    axis = rng.normal(size=3)
    own = (folder, axis_angle(axis, rng.uniform(0, 180)),
           np.array([rng.uniform(-25, 25), rng.uniform(-20, 20), rng.uniform(560, 660)]))
    if folder != MULTI_FOLDER:
        return [own]
    other = (MULTI_OTHER, axis_angle(rng.normal(size=3), rng.uniform(0, 180)),
             own[2] + np.array([-150.0, 0.0, 40.0]))
    return [other, own]


def write_densefusion_dataset(root, n_frames: int = 6, test_every: int = 3,
                              size: tuple = (160, 120), folders=(1, 2, 10),
                              lost=((1, 5),), seed: int = 0) -> ForeignDenseFusion:
    """Write the tree under ``root`` (a folder named like the real one is up to the caller).

    Args:
        n_frames: frames per object folder (0000, 0001, ...); frame f is a test frame when
            ``f % test_every == test_every - 1``, else a train frame.
        size: (W, H); the LineMOD intrinsics are rescaled to it (info.yml's cam_K).
        folders: object folders written (ids of EXTENTS_MM).
        lost: (folder, test frame) pairs whose segnet mask is empty.
    """
    root = os.fspath(root)
    W, H = size
    K = scaled_intrinsics(W, H)
    out = ForeignDenseFusion(root, K, (W, H))
    info_lines = []
    for obj_id, ext in sorted(EXTENTS_MM.items()):
        v, f = box_mesh(ext)
        write_ascii_ply(os.path.join(root, "models", f"obj_{obj_id:02d}.ply"), v, f)
        diam = float(np.linalg.norm(ext))
        out.objects[obj_id] = {"extents_mm": np.array(ext), "vertices_mm": v, "faces": f,
                               "diameter_mm": diam}
        lo = -np.asarray(ext) / 2.0
        info_lines.append(f"{obj_id}: {{diameter: {diam:.8f}, min_x: {lo[0]:.8f}, min_y: "
                          f"{lo[1]:.8f}, min_z: {lo[2]:.8f}, size_x: {ext[0]:.8f}, size_y: "
                          f"{ext[1]:.8f}, size_z: {ext[2]:.8f}}}")
    with open(os.path.join(root, "models", "models_info.yml"), "w") as fh:
        fh.write("\n".join(info_lines) + "\n")

    rows, cols = np.mgrid[0:H, 0:W]
    dirs = np.stack([(cols.ravel() - K[0, 2]) / K[0, 0], (rows.ravel() - K[1, 2]) / K[1, 1],
                     np.ones(H * W)], axis=1)  # z = 1: the ray parameter is the depth
    hole = ((rows * 5 + cols * 11) % 31 == 0).ravel()  # missing depth measurements
    for folder in folders:
        fdir = os.path.join(root, "data", f"{folder:02d}")
        rng = np.random.default_rng([seed, folder])
        gt_lines, info_yml, train, test = [], [], [], []
        for frame in range(n_frames):
            poses = _frame_poses(rng, folder)
            hits = [ray_box(dirs, R, t, EXTENTS_MM[o]) for o, R, t in poses]
            z_all = np.stack([h[0] for h in hits])
            nearest = z_all.argmin(axis=0)
            z = np.minimum(z_all.min(axis=0), PLANE_Z_MM)
            rgb = np.full((H * W, 3), 110, np.uint8)
            masks = []
            for k, (obj_id, (zk, face)) in enumerate(zip([p[0] for p in poses], hits, strict=True)):
                visib = np.isfinite(zk) & (nearest == k)
                rgb[visib] = (FACE_RGB[face[visib]].astype(int) * (0.6 + 0.04 * obj_id)).astype(np.uint8)
                masks.append(visib.reshape(H, W))
            depth = np.round(z).astype(np.uint16)
            depth[hole] = 0
            name = f"{frame:04d}"
            _png(os.path.join(fdir, "rgb", f"{name}.png"), rgb.reshape(H, W, 3))
            _png(os.path.join(fdir, "depth", f"{name}.png"), depth.reshape(H, W))
            own = [p[0] for p in poses].index(folder)
            own_mask = masks[own]
            assert own_mask.sum() > 50, "the fixture's poses must keep the object visible"
            _png(os.path.join(fdir, "mask", f"{name}.png"),
                 np.repeat(own_mask[..., None], 3, axis=2).astype(np.uint8) * 255)
            gt_lines.append(f"{frame}:")
            for (obj_id, R, t), m in zip(poses, masks, strict=True):
                gt_lines += [f"- cam_R_m2c: {_floats(R.ravel())}", f"  cam_t_m2c: {_floats(t)}",
                             f"  obj_bb: {_bbox(m)}", f"  obj_id: {obj_id}"]
            info_yml += [f"{frame}:", f"  cam_K: {_floats(K.ravel())}", "  depth_scale: 1.0"]
            out.gt[(folder, frame)] = poses
            if frame % test_every == test_every - 1:
                test.append(frame)
                # DenseFusion's segmentation is not exact: its mask here is the true one moved
                # by a pixel; a lost frame's mask is empty
                seg = np.zeros((H, W), np.uint8)
                if (folder, frame) not in lost:
                    seg[:, 1:] = own_mask[:, :-1] * 255
                else:
                    out.lost.append((folder, frame))
                _png(os.path.join(root, "segnet_results", f"{folder:02d}_label",
                                  f"{name}_label.png"), seg)
            else:
                train.append(frame)
        for fname, lines in (("gt.yml", gt_lines), ("info.yml", info_yml)):
            with open(os.path.join(fdir, fname), "w") as fh:
                fh.write("\n".join(lines) + "\n")
        for fname, frames in (("train.txt", train), ("test.txt", test)):
            with open(os.path.join(fdir, fname), "w") as fh:
                fh.write("\n".join(f"{fr:04d}" for fr in frames))
        out.train[folder], out.test[folder] = train, test
    return out
