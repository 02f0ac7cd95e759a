"""Reader of LineMOD in the DenseFusion ``Linemod_preprocessed`` layout.

Layout (see notes/DATASETS.md)::

    root/data/XX/rgb/NNNN.png, depth/NNNN.png (uint16 mm), mask/NNNN.png (3-channel, 255 = object)
    root/data/XX/gt.yml      frame -> [{cam_R_m2c (9, row-major), cam_t_m2c (mm), obj_bb, obj_id}]
    root/data/XX/info.yml    frame -> {cam_K (9), depth_scale}
    root/data/XX/train.txt, test.txt   frame numbers, one per line
    root/models/obj_XX.ply (mm), models_info.yml (diameter mm, ...)
    root/segnet_results/XX_label/NNNN_label.png   predicted test masks (255 = object)

Folder ``02`` annotates several objects per frame; the annotation with ``obj_id == 2`` is used
(in general: the one whose obj_id equals the folder number). Problems raise
:class:`DatasetFormatError` naming the file.
"""

from __future__ import annotations

import os

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.linemod_meta import LINEMOD_13, LINEMOD_SYMMETRIC
from ssconv_jax.data.sample import (
    ObjectDataset,
    ObjectModelInfo,
    ObjectSample,
    as_matrix,
    check_choice,
    check_depth_scale,
    check_intrinsics,
    check_rotation,
    int_keyed,
    make_sample,
    read_ply_vertices_mm,
    read_png,
    read_yaml,
)


def read_frame_list(path: str) -> list[int]:
    """Frame numbers of a ``train.txt`` / ``test.txt``."""
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "frame list not found")
    out = []
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            s = line.strip()
            if not s:
                continue
            if not s.isdigit():
                raise DatasetFormatError(path, f"line {n}: {s!r} is not a frame number")
            out.append(int(s))
    return out


class LinemodDataset(ObjectDataset):
    """LineMOD objects (DenseFusion layout) as :class:`ObjectSample`.

    Args:
        root: the ``Linemod_preprocessed`` folder.
        split: ``"train"`` or ``"test"`` (frames listed in ``train.txt`` / ``test.txt``).
        obj_ids: object folders to read (default None: the objects of the 13-object protocol
            whose ``data/XX`` folder exists; bowl (3) and cup (7) only when asked for).
        mask_source: ``"gt"`` (data/XX/mask) or ``"segnet"`` (segnet_results, test masks
            predicted by DenseFusion's segmentation network).
        symmetric_ids: objects scored with ADD-S (default: eggbox and glue).
        on_empty: iteration over an annotation whose mask selects no valid depth: ``"raise"``
            (default) or ``"skip"``; indexing always raises :class:`EmptySampleError`.

    Attributes:
        obj_ids: the objects read. counts: {"annotations": frames listed in the split files of
        those objects, "read": in the index} (the BOP reader's keys; nothing is filtered here).
    """

    def __init__(self, root, split: str = "test", obj_ids=None, mask_source: str = "gt",
                 symmetric_ids=LINEMOD_SYMMETRIC, on_empty: str = "raise"):
        check_choice("split", split, ("train", "test"))
        check_choice("mask_source", mask_source, ("gt", "segnet"))
        check_choice("on_empty", on_empty, ("raise", "skip"))
        self.root = os.fspath(root)
        self.split = split
        self.mask_source = mask_source
        self.on_empty = on_empty
        self.symmetric_ids = frozenset(int(i) for i in symmetric_ids)
        info_path = os.path.join(self.root, "models", "models_info.yml")
        self.models_info = int_keyed(read_yaml(info_path), info_path, "models_info")
        if obj_ids is None:
            obj_ids = self.protocol_objects()
        self.obj_ids = tuple(int(o) for o in obj_ids)
        self.index: list[tuple[int, int, int]] = []  # (obj_id, frame, gt index)
        self._gt: dict[int, dict] = {}
        self._cam: dict[int, dict] = {}
        for obj_id in self.obj_ids:
            if obj_id not in self.models_info:
                raise DatasetFormatError(info_path, f"unknown object id {obj_id}; known: "
                                                    f"{sorted(self.models_info)}")
            entry = self.models_info[obj_id]
            if not isinstance(entry, dict) or "diameter" not in entry:
                raise DatasetFormatError(info_path, f"object {obj_id}: missing key 'diameter'")
            folder = self.folder(obj_id)
            if not os.path.isdir(folder):
                raise DatasetFormatError(folder, f"data folder of object {obj_id} not found")
            frames = read_frame_list(os.path.join(folder, f"{split}.txt"))
            gt_path = os.path.join(folder, "gt.yml")
            gt = int_keyed(read_yaml(gt_path), gt_path, "gt.yml")
            info_yml = os.path.join(folder, "info.yml")
            info = int_keyed(read_yaml(info_yml), info_yml, "info.yml")
            cams, poses = {}, {}
            for frame in frames:
                poses[frame] = self._pick(gt, frame, obj_id, gt_path)
                cams[frame] = self._camera(info, frame, info_yml)
                self.index.append((obj_id, frame, poses[frame][2]))
            self._gt[obj_id] = poses
            self._cam[obj_id] = cams
        self.counts = {"annotations": len(self.index), "read": len(self.index)}
        self._models: dict[int, ObjectModelInfo] = {}

    def protocol_objects(self) -> tuple[int, ...]:
        """The objects of the 13-object protocol (:data:`LINEMOD_13`) that have a ``data/XX``
        folder; DatasetFormatError naming ``data/`` when none has."""
        found = tuple(o for o in LINEMOD_13 if os.path.isdir(self.folder(o)))
        if not found:
            raise DatasetFormatError(os.path.join(self.root, "data"),
                                     "no object folder of the LineMOD protocol (01, 02, 04, ...) "
                                     "found")
        return found

    @staticmethod
    def _pick(gt: dict, frame: int, obj_id: int, path: str):
        if frame not in gt:
            raise DatasetFormatError(path, f"no annotation for frame {frame}")
        entries = gt[frame]
        if not isinstance(entries, list):
            raise DatasetFormatError(path, f"frame {frame}: expected a list of annotations")
        for gt_id, e in enumerate(entries):
            if not isinstance(e, dict) or "obj_id" not in e:
                raise DatasetFormatError(path, f"frame {frame}, annotation {gt_id}: "
                                               f"missing key 'obj_id'")
            if int(e["obj_id"]) != obj_id:
                continue
            where = f"frame {frame}, annotation {gt_id}"
            for key in ("cam_R_m2c", "cam_t_m2c"):
                if key not in e:
                    raise DatasetFormatError(path, f"{where}: missing key {key!r}")
            R = as_matrix(e["cam_R_m2c"], (3, 3), path, f"{where}: cam_R_m2c")
            check_rotation(R, path, f"{where}: cam_R_m2c")
            t = as_matrix(e["cam_t_m2c"], (3,), path, f"{where}: cam_t_m2c") / 1000.0
            return R, t, gt_id
        raise DatasetFormatError(path, f"frame {frame}: no annotation with obj_id {obj_id}")

    @staticmethod
    def _camera(info: dict, frame: int, path: str):
        e = info.get(frame)
        if not isinstance(e, dict) or "cam_K" not in e:
            raise DatasetFormatError(path, f"frame {frame}: missing key 'cam_K'")
        K = as_matrix(e["cam_K"], (3, 3), path, f"frame {frame}: cam_K")
        check_intrinsics(K, path, f"frame {frame}: cam_K")
        return K, check_depth_scale(e.get("depth_scale", 1.0), path, f"frame {frame}")

    def folder(self, obj_id: int) -> str:
        return os.path.join(self.root, "data", f"{int(obj_id):02d}")

    def model(self, obj_id: int) -> ObjectModelInfo:
        """Model vertices (metres), diameter (metres) and symmetry of an object."""
        obj_id = int(obj_id)
        if obj_id not in self._models:
            if obj_id not in self.models_info:
                raise DatasetFormatError(os.path.join(self.root, "models", "models_info.yml"),
                                         f"unknown object id {obj_id}")
            pts = read_ply_vertices_mm(os.path.join(self.root, "models", f"obj_{obj_id:02d}.ply"))
            pts.setflags(write=False)
            diameter = float(self.models_info[obj_id]["diameter"]) / 1000.0
            self._models[obj_id] = ObjectModelInfo(obj_id, pts, diameter,
                                                   obj_id in self.symmetric_ids)
        return self._models[obj_id]

    def mask_path(self, obj_id: int, frame: int) -> str:
        if self.mask_source == "segnet":
            return os.path.join(self.root, "segnet_results", f"{obj_id:02d}_label",
                                f"{frame:04d}_label.png")
        return os.path.join(self.folder(obj_id), "mask", f"{frame:04d}.png")

    def __getitem__(self, i: int) -> ObjectSample:
        obj_id, frame, gt_id = self.index[i]
        folder = self.folder(obj_id)
        rgb_path = os.path.join(folder, "rgb", f"{frame:04d}.png")
        depth_path = os.path.join(folder, "depth", f"{frame:04d}.png")
        rgb, depth = read_png(rgb_path, "rgb"), read_png(depth_path, "depth")
        mpath = self.mask_path(obj_id, frame)
        mask = read_png(mpath, "mask")
        R, t, _ = self._gt[obj_id][frame]
        K, scale = self._cam[obj_id][frame]
        return make_sample(rgb, depth, mask, K, scale, R, t, self.model(obj_id), obj_id, frame,
                           gt_id, mpath, rgb_path=rgb_path, depth_path=depth_path)

