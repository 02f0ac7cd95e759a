"""``convert-nocs``: our per-frame ``_gt.json`` from the published NOCS layout.

* **real/train, camera/train** (no poses are published): per annotated instance (meta.txt
  class > 0) the pose is fitted from its NOCS map and depth, as the original's, SPD's and
  DualPoseNet's data processing do: pixels of the instance mask with depth, NOCS coordinates
  ``coord - 0.5`` -> back-projected points, :func:`~ssconv_jax.data.convert.similarity.ransac_similarity`
  (Umeyama inside RANSAC). The fit uses ``_depth.png`` (the rendered depth for CAMERA, as their
  processing does; the composed depth of ``camera_full_depths`` only where ``_depth.png`` is
  missing). Box extents (``scales``, normalised to a unit diagonal) come from the meshes'
  size files: ``obj_models/real_<split>/<model_name>.txt`` (3 metric extents) for REAL and
  ``obj_models/<split>/<synset>/<model_id>/bbox.txt`` (rows: max corner, min corner) for CAMERA.
  REAL objects are scanned at metric size, so their scale is fixed to the size file's diagonal
  (``real_scale="model"``, as the original, which solves PnP with that scale); the freely fitted
  scale is reported beside it. Their rules kept: instances with fewer than 64 depth pixels are
  skipped, a frame with an object box wider than W - 40 or taller than H - 40 pixels (a CAMERA
  rendering error) is skipped whole, and the CAMERA mug model they exclude is excluded.
* **real/test, camera/val**: the published ``gts/{real_test,val}/results_*.pkl`` (pickles:
  opt-in ``allow_pickle``), matched to the meta.txt instances as SPD does (same class, mask box
  within 5 pixels in L1); the published pose is also checked against the NOCS map.

Per instance the report gives how well the similarity explains the NOCS map: the inlier ratio
(residual under 0.1 x the NOCS diameter x scale) and the RMS residual in millimetres (over the
inliers and over every pixel). Handle visibility is not annotated for training frames: True
(the mug is treated as asymmetric); ``visib_fract`` is unknown (null).
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.convert.similarity import SimilarityFitError, ransac_similarity
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.nocs import (
    COMPOSED_DEPTH_DIR,
    NOCS_SUBSETS,
    NocsDataset,
    composed_depth_path,
    instance_points,
    read_frame,
)
from ssconv_jax.data.readers.nocs_pickles import load_pickle, result_files

__all__ = ["EXCLUDED_MODELS", "FIT_SUBSETS", "GT_SPLIT_OF", "MIN_PIXELS", "REPORT_FILE",
           "convert_nocs", "mask_bbox", "model_size", "model_size_path", "normalise_subset"]

FIT_SUBSETS = ("real/train", "camera/train")
#: test subsets -> their folder of published ground truth under ``gts/``
GT_SPLIT_OF = {"real/test": "real_test", "camera/val": "val"}
MIN_PIXELS = 64
#: a box this close (pixels) to the full image width / height marks a CAMERA rendering error
FULL_IMAGE_MARGIN = 40
#: the CAMERA train mug the original's processing drops ("improper model")
EXCLUDED_MODELS = ("b9be7cfe653740eb7633a2dd89cec754",)
#: SPD's matching of published ground truth to mask instances: L1 distance of the boxes
BOX_MATCH_PX = 5
REPORT_FILE = "convert_nocs_report.json"
_FRAME_FILES = ("_color.png", "_coord.png", "_depth.png", "_mask.png", "_meta.txt")


def normalise_subset(name: str) -> str:
    """``"Real/train"``, ``"CAMERA/val"``, ... -> ``"real/train"``, ``"camera/val"``."""
    s = str(name).strip().strip("/").lower()
    if s not in NOCS_SUBSETS:
        raise ValueError(f"subsets: unknown subset {name!r}; expected one of {NOCS_SUBSETS} "
                         "(either spelling: real/ or Real/, camera/ or CAMERA/)")
    return s


def mask_bbox(mask: np.ndarray) -> np.ndarray:
    """[y1, x1, y2, x2] of a boolean mask (y2, x2 one past the last row / column, as NOCS)."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1])


def model_size_path(root, subset: str, inst) -> str:
    """The size file of a meta.txt instance (module docstring)."""
    source, split = subset.split("/")
    base = os.path.join(os.fspath(root), "obj_models")
    if source == "real":
        return os.path.join(base, f"real_{split}", inst.model_name + ".txt")
    return os.path.join(base, split, str(inst.synset), inst.model_name, "bbox.txt")


def model_size(path: str, source: str) -> np.ndarray:
    """Metric (REAL) or normalised (CAMERA) box extents (3,) from a size file."""
    if not os.path.isfile(path):
        raise DatasetFormatError(path, "model size file not found")
    try:
        with open(path) as fh:
            rows = [[float(x) for x in line.split()] for line in fh if line.strip()]
    except ValueError:
        raise DatasetFormatError(path, "expected whitespace-separated numbers") from None
    vals = np.asarray(rows, np.float64)
    if source == "real":
        ok = vals.size == 3
        ext = vals.reshape(-1)[:3] if ok else None
    else:  # bbox.txt: the max corner, then the min corner
        ok = vals.shape == (2, 3)
        ext = vals[0] - vals[1] if ok else None
    if not ok:
        raise DatasetFormatError(path, f"expected {'3 extents' if source == 'real' else '2 rows of 3'}"
                                       f" (got {vals.shape})")
    if not np.all(np.isfinite(ext)) or np.any(ext <= 0):
        raise DatasetFormatError(path, f"box extents must be finite and > 0, got {ext.tolist()}")
    return ext


def _fit_report(fit, n_px: int) -> dict:
    return {"pixels": n_px, "inlier_ratio": fit.inlier_ratio, "ransac_ratio": fit.ransac_ratio,
            "rms_mm": 1000 * fit.rms_inliers, "rms_all_mm": 1000 * fit.rms_all,
            "iterations": fit.iterations}


def _published_check(sRT, src, dst) -> dict:
    """How well a published sRT explains the NOCS map (the same measures as a fit)."""
    res = np.linalg.norm(dst - (src @ sRT[:3, :3].T + sRT[:3, 3]), axis=1)
    s = float(np.cbrt(np.linalg.det(sRT[:3, :3])))
    thr = 0.1 * 2.0 * np.linalg.norm(src - src.mean(0), axis=1).max() * s
    inl = res < thr
    return {"pixels": len(src), "inlier_ratio": float(inl.mean()),
            "rms_mm": float(1000 * np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else None,
            "rms_all_mm": float(1000 * np.sqrt(np.mean(res ** 2)))}


def _frame_problem(frame) -> str | None:
    h, w = frame.mask.shape
    for inst in frame.instances:
        m = frame.mask == inst.inst_id
        if inst.class_id > 0 and m.any():
            y1, x1, y2, x2 = mask_bbox(m)
            if x2 - x1 > w - FULL_IMAGE_MARGIN or y2 - y1 > h - FULL_IMAGE_MARGIN:
                return "full_image_object"
    return None


def _candidates(frame, skipped: Counter):
    """(inst, pixel mask) of the annotated instances present in the mask with enough depth."""
    for inst in frame.instances:
        if inst.class_id == 0:
            continue
        m = frame.mask == inst.inst_id
        if not m.any():
            skipped["not_in_mask"] += 1
        elif inst.model_name in EXCLUDED_MODELS:
            skipped["excluded_model"] += 1
        elif int(np.sum(m & (frame.depth_m > 0))) < MIN_PIXELS:
            skipped["few_depth_pixels"] += 1
        else:
            yield inst, m


def _fit_frame(frame, root, subset, rng, real_scale, skipped: Counter):
    source = subset.split("/")[0]
    rows, reports = [], []
    for inst, _ in _candidates(frame, skipped):
        ext = model_size(model_size_path(root, subset, inst), source)
        obs = instance_points(frame, inst.inst_id)
        src, dst = obs["nocs"].astype(np.float64), obs["points"].astype(np.float64)
        fixed = float(np.linalg.norm(ext)) if source == "real" and real_scale == "model" else None
        try:
            fit = ransac_similarity(src, dst, rng, fixed_scale=fixed)
            free = fit if fixed is None else ransac_similarity(src, dst, rng)
        except SimilarityFitError as exc:
            skipped["fit_failed"] += 1
            reports.append({"inst_id": inst.inst_id, "class_id": inst.class_id, "error": str(exc)})
            continue
        rep = {"inst_id": inst.inst_id, "class_id": inst.class_id, **_fit_report(fit, len(src)),
               "scale_m": fit.scale, "fitted_scale_m": free.scale}
        if source == "real":
            rep["model_scale_m"] = float(np.linalg.norm(ext))
        reports.append(rep)
        rows.append((inst, fit.sRT, ext / np.linalg.norm(ext), True))
    return rows, reports


def _gts_frame(frame, gts: dict, path: str, skipped: Counter):
    need = ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales")
    missing = [k for k in need if k not in gts]
    if missing:
        raise DatasetFormatError(path, f"missing keys {missing}")
    ids = np.asarray(gts["gt_class_ids"]).reshape(-1).astype(np.int64)
    n = len(ids)
    boxes = np.asarray(gts["gt_bboxes"], np.float64).reshape(n, 4)
    RTs = np.asarray(gts["gt_RTs"], np.float64).reshape(n, 4, 4)
    scales = np.asarray(gts["gt_scales"], np.float64).reshape(n, 3)
    hv = np.asarray(gts.get("gt_handle_visibility", np.ones(n)), np.float64).reshape(n)
    used, rows, reports = set(), [], []
    for inst, m in _candidates(frame, skipped):
        box = mask_bbox(m)
        j = next((j for j in range(n) if j not in used and ids[j] == inst.class_id
                  and np.abs(boxes[j] - box).sum() <= BOX_MATCH_PX), None)
        if j is None:
            skipped["no_published_gt"] += 1
            continue
        used.add(j)
        obs = instance_points(frame, inst.inst_id)
        rep = {"inst_id": inst.inst_id, "class_id": inst.class_id, "gt_index": j,
               **_published_check(RTs[j], obs["nocs"].astype(np.float64),
                                  obs["points"].astype(np.float64)),
               "scale_m": float(np.cbrt(np.linalg.det(RTs[j][:3, :3])))}
        reports.append(rep)
        rows.append((inst, RTs[j], scales[j], bool(hv[j])))
    skipped["published_gt_unmatched"] += n - len(used)
    return rows, reports


def _gt_doc(frame, rows) -> dict:
    return {"inst_ids": [r[0].inst_id for r in rows], "class_ids": [r[0].class_id for r in rows],
            "model_names": [r[0].model_name for r in rows],
            "RTs": [np.asarray(r[1]).tolist() for r in rows],
            "scales": [np.asarray(r[2]).tolist() for r in rows],
            "handle_visible": [bool(r[3]) for r in rows], "visib_fract": [None for _ in rows],
            "intrinsics": frame.K.tolist(), "depth_unit_m": 0.001,
            "source": "ssconv-jax convert-nocs"}


def _target(ds_dir: str, out: Path | None, subset: str, prefix: str) -> Path:
    if out is None:
        return Path(prefix)
    return out.joinpath(*subset.split("/"), Path(prefix).relative_to(Path(ds_dir)))


def _mirror(prefix: str, target: Path, root: Path, out: Path, subset: str) -> None:
    """Link the frame's files into the output tree (lower-case spelling), so that the output
    is a dataset root of its own."""
    target.parent.mkdir(parents=True, exist_ok=True)
    for suffix in _FRAME_FILES:
        src = Path(prefix + suffix)
        dst = Path(str(target) + suffix)
        if src.exists() and not dst.exists():
            os.symlink(os.path.abspath(src), dst)
    split = subset.split("/")[1]
    scene, frame = Path(prefix).parent.name, Path(prefix).name
    comp = root / COMPOSED_DEPTH_DIR / split / scene / f"{frame}_composed.png"
    if comp.exists():
        dst = out / COMPOSED_DEPTH_DIR / split / scene / comp.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not dst.exists():
            os.symlink(comp.resolve(), dst)


def _present_subsets(root) -> list[str]:
    found = []
    for s in NOCS_SUBSETS:
        try:
            NocsDataset(root, s)
            found.append(s)
        except DatasetFormatError:
            continue
    return found


def _summary(subset: str, frames: int, written: int, inst: list, skipped: Counter) -> dict:
    ok = [r for r in inst if "error" not in r]
    ratios = np.asarray([r["inlier_ratio"] for r in ok])
    rms = np.asarray([r["rms_mm"] for r in ok if r["rms_mm"] is not None])
    s = {"frames": frames, "frames_written": written, "instances": len(ok),
         "skipped": dict(sorted(skipped.items()))}
    if len(ok):
        s.update(inlier_ratio_median=float(np.median(ratios)), inlier_ratio_min=float(ratios.min()),
                 rms_mm_median=float(np.median(rms)) if len(rms) else None,
                 rms_mm_max=float(rms.max()) if len(rms) else None)
    return s


def summary_line(subset: str, s: dict) -> str:
    """One printed line of a subset's conversion summary."""
    text = f"{subset}: {s['frames_written']}/{s['frames']} frames, {s['instances']} instances"
    if s["instances"]:
        text += (f", inlier ratio median {s['inlier_ratio_median']:.3f} (min "
                 f"{s['inlier_ratio_min']:.3f})")
        if s.get("rms_mm_median") is not None:
            text += f", RMS residual median {s['rms_mm_median']:.2f} mm (max {s['rms_mm_max']:.2f} mm)"
    skipped = s["skipped"]
    if any(skipped.values()):
        text += "; skipped: " + ", ".join(f"{k} {v}" for k, v in skipped.items() if v)
    return text


def convert_nocs(root, out=None, subsets=None, *, allow_pickle: bool = False,
                 real_scale: str = "model", overwrite: bool = False, seed: int = 0,
                 progress: bool = True) -> dict:
    """Write ``<frame>_gt.json`` for the frames of ``subsets`` of the NOCS root ``root``.

    Args:
        out: None: next to the frames; else a new dataset root (lower-case ``real/``,
            ``camera/``) with links to the frame files and the ``_gt.json`` files.
        subsets: default every subset found; ``real/test`` and ``camera/val`` need the
            published pickles, so ``allow_pickle=True``.
        real_scale: "model" (REAL scale = the size file's diagonal, as the original) or "fit".
        overwrite: replace ``_gt.json`` files already there (else FileExistsError up front).
        seed: seed of the RANSAC draws.

    Returns the report (also written to ``<out or root>/convert_nocs_report.json``):
    {"subsets": {subset: summary}, "frames": [{"prefix", "written", "instances": [...]}]}.
    """
    root = Path(root)
    if real_scale not in ("model", "fit"):
        raise ValueError(f"real_scale: expected 'model' or 'fit', got {real_scale!r}")
    subsets = [normalise_subset(s) for s in subsets] if subsets else _present_subsets(root)
    if not subsets:
        raise DatasetFormatError(str(root), f"no NOCS subset found (looked for {NOCS_SUBSETS} "
                                            "in either spelling)")
    out = None if out is None else Path(out)
    datasets = {s: NocsDataset(root, s) for s in subsets}  # every folder checked up front
    gts = {}
    for s in subsets:
        if s in GT_SPLIT_OF:
            if allow_pickle is not True:
                raise ValueError(f"allow_pickle: {s} takes its poses from "
                                 f"{root / 'gts' / GT_SPLIT_OF[s]}/results_*.pkl, Python pickles "
                                 "whose unpickling runs arbitrary code; pass --allow-pickle "
                                 "(allow_pickle=True) only if you trust their source")
            gts[s] = result_files(root / "gts" / GT_SPLIT_OF[s])
    if not overwrite:
        for s, ds in datasets.items():
            targets = (Path(str(_target(ds.dir, out, s, p)) + "_gt.json") for p in ds.index)
            there = [t for t in targets if t.exists()]
            if there:
                raise FileExistsError(f"{there[0]} exists ({len(there)} _gt.json files in {s}); "
                                      "pass overwrite=True (--overwrite) to replace them")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 19]))
    report = {"root": str(root), "out": str(out or root), "subsets": {}, "frames": []}
    for s, ds in datasets.items():
        skipped, inst_reports, written = Counter(), [], 0
        for prefix in tqdm(ds.index, desc=f"convert {s}", disable=not progress, leave=False):
            has_depth = os.path.isfile(prefix + "_depth.png")
            frame = read_frame(prefix, source=s.split("/")[0], depth_path=None if has_depth
                               else composed_depth_path(root, s, prefix))
            if frame.coord is None:
                raise DatasetFormatError(prefix + "_coord.png", "coord image not found (the NOCS "
                                                                "map is needed)")
            problem = _frame_problem(frame)
            if problem:
                skipped[f"frame_{problem}"] += 1
                report["frames"].append({"prefix": prefix, "written": False, "reason": problem})
                continue
            if s in gts:
                key = (frame.scene, frame.frame_id)
                if key not in gts[s]:
                    skipped["frame_without_published_gt"] += 1
                    report["frames"].append({"prefix": prefix, "written": False,
                                             "reason": "no published gt file"})
                    continue
                rows, reps = _gts_frame(frame, load_pickle(gts[s][key], allow_pickle),
                                        gts[s][key], skipped)
            else:
                rows, reps = _fit_frame(frame, root, s, rng, real_scale, skipped)
            inst_reports += reps
            report["frames"].append({"prefix": prefix, "written": bool(rows), "instances": reps})
            if not rows:
                continue
            target = _target(ds.dir, out, s, prefix)
            if out is not None:
                _mirror(prefix, target, root, out, s)
            write_json(str(target) + "_gt.json", _gt_doc(frame, rows))
            written += 1
        report["subsets"][s] = _summary(s, len(ds), written, inst_reports, skipped)
    dest = out or root
    dest.mkdir(parents=True, exist_ok=True)
    write_json(dest / REPORT_FILE, report)
    return report
