"""Category-level pose and size: samples from NOCS frames, batches, the training task, prediction.

* :func:`load_category_samples` - every annotated instance of a NOCS subset as a
  :class:`CategorySample` (observed cloud, NOCS labels, pose with symmetric labels canonicalised),
* :class:`CategoryBatches` - fixed-shape batches as a pure function of the step (resumable),
* :func:`category_task` - the :class:`~ssconv_jax.training.trainer.TrainTask` (rotation + translation +
  size + NOCS of both stages, plus per-point votes),
* :func:`make_category_predictor` / :func:`predict_frames` - jitted prediction and the per-image
  result dicts that :func:`ssconv_jax.metrics.category.evaluate_nocs` scores.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from ssconv_jax.core.checks import CapacityOverflowError
from ssconv_jax.core.rotations import geodesic_distance
from ssconv_jax.data.batching import choose_indices, epoch_batch
from ssconv_jax.data.readers.nocs import NOCS_MUG, NOCS_SYMMETRIC, NocsDataset, instance_points, read_gt_json
from ssconv_jax.models.category import CategoryPoseConfig, CategoryPoseNet
from ssconv_jax.pipelines.capacity import measure_capacities
from ssconv_jax.pipelines.instance_task import augment, object_index
from ssconv_jax.training.losses import masked_mean
from ssconv_jax.training.trainer import TrainTask

__all__ = ["CategoryBatches", "CategorySample", "canonical_symmetric_rotation", "category_task",
           "decompose_srt", "is_symmetric", "load_category_samples", "make_category_predictor",
           "predict_frames", "category_capacities", "class_mean_sizes", "compose_srt"]

MODEL_KEYS = ("points", "rgb", "valid_points", "class_index")


@dataclass
class CategorySample:
    """One annotated instance of a frame.

    points (M, 3) camera-frame metres and colors (M, 3) in [0, 1] of its mask pixels with depth;
    nocs (M, 3) centred NOCS labels of those pixels (in the canonicalised frame); R (3, 3), t (3,)
    metres: camera point = |size| R nocs + t; size (3,) metres (the box extents);
    symmetric: the label was canonicalised about y (bottle, bowl, can; mug without handle).
    """

    points: np.ndarray
    colors: np.ndarray
    nocs: np.ndarray
    class_id: int
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    symmetric: bool
    handle_visible: bool
    prefix: str
    inst_id: int


def is_symmetric(class_id: int, handle_visible: bool = True) -> bool:
    """Bottle, bowl and can always; a mug when its handle is not visible."""
    return int(class_id) in NOCS_SYMMETRIC or (int(class_id) == NOCS_MUG and not handle_visible)


def decompose_srt(RT) -> tuple[np.ndarray, np.ndarray, float]:
    """sRT (4, 4) -> (R (3, 3), t (3,), s): the scale is the columns' common norm."""
    RT = np.asarray(RT, np.float64)
    s = float(np.cbrt(np.linalg.det(RT[:3, :3])))
    if not s > 0:
        raise ValueError(f"RT: its 3x3 block has determinant {s ** 3:.3g}; expected s R with s > 0")
    return RT[:3, :3] / s, RT[:3, 3].copy(), s


def compose_srt(R, t, s) -> np.ndarray:
    """(R (..., 3, 3), t (..., 3), s (...)) -> sRT (..., 4, 4)."""
    R, t, s = np.asarray(R), np.asarray(t), np.asarray(s)
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = s[..., None, None] * R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def canonical_symmetric_rotation(R, t) -> np.ndarray:
    """The rotation about the object's y axis that makes a symmetric label unique: keep the y
    axis, turn z towards the camera (the direction -t from the object to the camera centre),
    which is what the observed surface shows. Returns R' = R R_y (3, 3)."""
    R = np.asarray(R, np.float64)
    y = R[:, 1]
    v = -np.asarray(t, np.float64) / max(np.linalg.norm(t), 1e-9)
    z = v - np.dot(v, y) * y
    if np.linalg.norm(z) < 1e-6:  # looking straight along the axis: keep the given z
        z = R[:, 2]
    z = z / np.linalg.norm(z)
    return np.stack([np.cross(y, z), y, z], axis=1)


def load_category_samples(root, subset: str, classes=None, max_points: int = 2048,
                          min_pixels: int = 32, seed: int = 0, progress: bool = True):
    """Every annotated instance (class > 0) of a NOCS subset with our ``_gt.json``.

    Keeps at most ``max_points`` pixels per instance (drawn once, seeded) and skips instances
    with fewer than ``min_pixels`` valid pixels (counted in the returned info). Returns
    (samples, info) with info = {"frames", "instances", "skipped_small"}.
    """


    ds = NocsDataset(root, subset)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    want = None if classes is None else {int(c) for c in classes}
    out, small = [], 0
    for i in tqdm(range(len(ds)), desc=f"reading {subset}", disable=not progress, leave=False):
        frame = ds[i]
        if frame.gt is None:
            raise ValueError(f"dataset: {frame.prefix} has no _gt.json; category training needs "
                             "poses (published data: use load_published_gts for evaluation)")
        if frame.coord is None:
            raise ValueError(f"dataset: {frame.prefix} has no _coord.png (NOCS labels)")
        gt = frame.gt
        for k, inst_id in enumerate(gt.inst_ids):
            cid = int(gt.class_ids[k])
            if want is not None and cid not in want:
                continue
            valid_px = int(np.sum((frame.mask == inst_id) & (frame.depth_m > 0)))
            if valid_px < min_pixels:
                small += 1
                continue
            obs = instance_points(frame, int(inst_id), min(valid_px, max_points), rng)
            R, t, s = decompose_srt(gt.RTs[k])
            nocs = obs["nocs"].astype(np.float64)
            hv = bool(gt.handle_visible[k])
            sym = is_symmetric(cid, hv)
            if sym:
                Rc = canonical_symmetric_rotation(R, t)
                nocs = nocs @ (R.T @ Rc)  # row form of R_y^T n, R_y = R^T Rc
                R = Rc
            out.append(CategorySample(
                obs["points"], obs["colors"], nocs.astype(np.float32), cid, R.astype(np.float32),
                t.astype(np.float32), (s * gt.scales[k]).astype(np.float32), sym, hv,
                frame.prefix, int(inst_id)))
    return out, {"frames": len(ds), "instances": len(out), "skipped_small": small}


def make_category_example(sample: CategorySample, rng, n_points: int) -> dict:
    idx, _ = choose_indices(len(sample.points), n_points, rng)
    return {"points": sample.points[idx], "rgb": sample.colors[idx], "nocs": sample.nocs[idx],
            "class_id": np.int32(sample.class_id), "R": sample.R, "t": sample.t,
            "size": sample.size, "symmetric": np.bool_(sample.symmetric), "valid": np.bool_(True)}


def _collate(examples, class_ids) -> dict:
    b = {k: np.stack([e[k] for e in examples]) for k in examples[0]}
    b["class_index"] = object_index(b["class_id"], class_ids)
    b["valid_points"] = np.ones(b["points"].shape[:2], bool)
    return b


class CategoryBatches:
    """``batches(step) -> batch``: a pure function of the step (epoch-seeded shuffles), so a
    resumed run sees the same data. Keys: points, rgb, nocs (B, N, 3), class_id, class_index,
    R, t, size, symmetric, valid, valid_points."""

    def __init__(self, samples, class_ids, batch_size: int, n_points: int, seed: int = 0):
        if len(samples) < batch_size:
            raise ValueError(f"batch_size: {batch_size} exceeds the {len(samples)} training samples")
        self.samples, self.class_ids = samples, tuple(class_ids)
        object_index([s.class_id for s in samples], self.class_ids)  # validates
        self.batch_size, self.n_points, self.seed = batch_size, n_points, int(seed)
        self.steps_per_epoch = len(samples) // batch_size

    def __call__(self, step: int) -> dict:
        ids, rng = epoch_batch(self.seed, step, len(self.samples), self.batch_size)
        return _collate([make_category_example(self.samples[int(i)], rng, self.n_points)
                         for i in ids], self.class_ids)


def _rotation_error_deg(R_pred, R_gt, symmetric):
    """Geodesic angle, or for symmetric objects the angle between the y axes (degrees)."""
    full = jnp.rad2deg(geodesic_distance(R_pred, R_gt))
    cos_y = jnp.clip(jnp.sum(R_pred[..., :, 1] * R_gt[..., :, 1], -1), -1.0, 1.0)
    return jnp.where(symmetric, jnp.rad2deg(jnp.arccos(cos_y)), full)


def _pose_size_loss(R, t, s, b, unit: float):
    """Per-sample rotation (sum of per-column L2 distances) + translation + size L2 (in units
    of ``unit`` metres)."""
    rot = jnp.sum(jnp.linalg.norm(R - b["R"], axis=-2), -1)
    tr = jnp.linalg.norm(t - b["t"], axis=-1) / unit
    sz = jnp.linalg.norm(s - b["size"], axis=-1) / unit
    return rot, tr, sz


def _nocs_loss(nocs, b):
    per_point = jnp.sum(jnp.abs(nocs - b["nocs"]), -1)
    w = b["valid_points"].astype(per_point.dtype)
    return jnp.sum(per_point * w, 1) / jnp.maximum(jnp.sum(w, 1), 1.0)


def category_vote_loss(votes, b, scale: float):
    """Per-point stage-1 votes [offset, a, b] (B, N, 3, 3): the offset should reach the centre,
    a and b the label's x and y axes (the canonicalised label is unique for symmetric ones too)."""
    target_o = (b["t"][:, None, :] - b["points"]) / scale
    lo = jnp.sum((votes[:, :, 0] - target_o) ** 2, -1)
    unit = votes[:, :, 1:] / jnp.sqrt(jnp.sum(votes[:, :, 1:] ** 2, -1, keepdims=True) + 1e-12)
    axes = jnp.swapaxes(b["R"][:, :, :2], 1, 2)
    lr = jnp.sum((unit - axes[:, None]) ** 2, axis=(-1, -2))
    return jnp.mean(lo + lr, axis=1)


def category_task(net: CategoryPoseNet, rot_deg: float = 5.0, trans_m: float = 0.02,
                  vote_weight: float = 1.0, nocs_weight: float = 1.0, evaluate=None,
                  best_metric: str | None = None, relative: bool = False) -> TrainTask:
    """Training task: for stage 1 and the final pose, rotation + translation + size + NOCS
    losses (weights 1, translation and size in units of the grid's half width), plus
    ``vote_weight`` x :func:`category_vote_loss`. Augmentation: the observed cloud is jittered
    (+-rot_deg per Euler angle, +-trans_m), labels follow (NOCS and size do not change).

    Metrics: loss terms, ``rot_deg`` (symmetric: y-axis angle), ``trans_mm``, ``size_mm``,
    ``nocs_cm`` (mean NOCS error x the object's diagonal), ``overflow``, ``dropped``. With
    ``relative`` (the tracking net, whose inputs are in units of the previous box diagonal) the
    length metrics are ``trans_rel`` / ``size_rel`` in those units and there is no NOCS metric.
    """
    cfg = net.config
    two = cfg.two_stage

    def init(rng, batch):
        kp, kd = jax.random.split(rng)
        return net.init({"params": kp, "dropout": kd}, *[batch[k] for k in MODEL_KEYS], train=False)

    def loss(params, batch_stats, batch, rng, train):
        ka, kd = jax.random.split(rng)
        b = augment(batch, ka, rot_deg, trans_m) if train else batch
        out, upd = net.apply({"params": params, "batch_stats": batch_stats},
                             *[b[k] for k in MODEL_KEYS], train=train, rngs={"dropout": kd},
                             mutable=["batch_stats"])
        v = b["valid"]
        stages = [("1", out["R1"], out["t1"], out["s1"], out["nocs1"])]
        if two:
            stages.append(("2", out["R"], out["t"], out["s"], out["nocs"]))
        total, metrics = 0.0, {}
        for tag, R, t, s, nocs in stages:
            rot, tr, sz = _pose_size_loss(R, t, s, b, cfg.scale)
            for name, x in (("rot", rot), ("trans", tr), ("size", sz)):
                metrics[f"{name}{tag}"] = masked_mean(x, v)
            total = total + masked_mean(rot + tr + sz, v)
            if nocs_weight > 0:
                ln = masked_mean(_nocs_loss(nocs, b), v)
                total, metrics[f"nocs{tag}"] = total + nocs_weight * ln, ln
        if vote_weight > 0:
            lv = masked_mean(category_vote_loss(out["votes1"], b, cfg.scale), v)
            total, metrics["votes1"] = total + vote_weight * lv, lv
        diag = jnp.linalg.norm(b["size"], axis=-1)
        metrics["rot_deg"] = masked_mean(_rotation_error_deg(out["R"], b["R"], b["symmetric"]), v)
        unit, suffix = (1.0, "rel") if relative else (1000.0, "mm")
        metrics[f"trans_{suffix}"] = masked_mean(unit * jnp.linalg.norm(out["t"] - b["t"], axis=-1), v)
        metrics[f"size_{suffix}"] = masked_mean(unit * jnp.linalg.norm(out["s"] - b["size"], axis=-1), v)
        if nocs_weight > 0:
            metrics["nocs_cm"] = masked_mean(100 * diag * _nocs_loss(out["nocs"], b) / 3, v)
        metrics["overflow"] = jnp.mean(out["overflow"].astype(jnp.float32))
        metrics["dropped"] = jnp.mean(out["n_dropped"].astype(jnp.float32))
        return total, (upd["batch_stats"], metrics)

    return TrainTask(init=init, loss=loss, evaluate=evaluate, best_metric=best_metric)


@functools.lru_cache(maxsize=32)
def category_eval_apply(config: CategoryPoseConfig, n_iter: int | None = None):
    """Jitted eval-mode apply of a config, cached per (config, n_iter) (one compile per shape)."""
    net = CategoryPoseNet(config)
    return jax.jit(lambda v, p, c, m, o: net.apply(v, p, c, m, o, train=False, n_iter=n_iter))


def make_category_predictor(config: CategoryPoseConfig, variables, n_iter: int | None = None):
    """Jitted ``predict(batch) -> dict(R (B, 3, 3), t (B, 3), s (B, 3), R1, t1, s1)`` in eval
    mode; raises CapacityOverflowError when a valid cloud did not fit the capacities."""
    run = category_eval_apply(config, n_iter)

    def predict(batch):
        out = run(variables, *[jnp.asarray(batch[k]) for k in MODEL_KEYS])
        ovf = np.asarray(out["overflow"]) & np.asarray(batch.get("valid", True))
        if ovf.any():
            raise CapacityOverflowError(
                f"{int(ovf.sum())} cloud(s) of this batch need more rows than the network's "
                "capacities; retrain with larger capacities")
        return {k: np.asarray(out[k]) for k in ("R", "t", "s", "R1", "t1", "s1")}

    return predict


def predict_frames(predict, samples, class_ids, n_points: int, batch_size: int = 16,
                   seed: int = 0, progress: bool = True):
    """Predict every sample (padding the last batch) and group them per image into the NOCS
    result dicts (gt_* from the labels, pred_* with score 1: the instances are the ground-truth
    masks, as no detector is part of this pipeline). Returns (results, seconds of prediction)."""



    rng = np.random.default_rng(np.random.SeedSequence([seed, 5]))
    preds, seconds = [], 0.0
    for i in tqdm(range(0, len(samples), batch_size), desc="predicting", disable=not progress,
                  leave=False):
        chunk = samples[i:i + batch_size]
        ex = [make_category_example(s, rng, n_points) for s in chunk]
        pad = batch_size - len(ex)
        ex = ex + [dict(ex[0], valid=np.bool_(False)) for _ in range(pad)]
        t0 = time.perf_counter()
        out = predict(_collate(ex, class_ids))
        seconds += time.perf_counter() - t0 if i else 0.0  # the first batch compiles
        preds += [{k: v[j] for k, v in out.items()} for j in range(len(chunk))]
    by_image: dict[str, list] = {}
    for s, p in zip(samples, preds, strict=True):
        by_image.setdefault(s.prefix, []).append((s, p))
    results = []
    for prefix, items in by_image.items():
        gt = read_gt_json(prefix + "_gt.json")
        n = len(gt.inst_ids)
        pr = [p for _, p in items]
        sizes = np.stack([p["s"] for p in pr]).astype(np.float64)
        diag = np.linalg.norm(sizes, axis=-1)
        results.append({
            "image_path": prefix,
            "gt_class_ids": np.asarray(gt.class_ids, np.int64), "gt_RTs": np.asarray(gt.RTs),
            "gt_scales": np.asarray(gt.scales), "gt_handle_visibility": np.asarray(gt.handle_visible),
            "pred_class_ids": np.asarray([s.class_id for s, _ in items], np.int64),
            "pred_RTs": compose_srt(np.stack([p["R"] for p in pr]), np.stack([p["t"] for p in pr]), diag),
            "pred_scales": sizes / diag[:, None],
            "pred_scores": np.ones(len(items)),
            "n_gt": n,
        })
    return results, seconds


def category_capacities(config: CategoryPoseConfig, samples, margin: float = 1.25) -> CategoryPoseConfig:
    """``config`` with capacities measured on ``samples`` where it leaves them None.

    The backbone levels are measured on the metric clouds. Feature-Steering re-voxelises the
    cloud divided by the predicted diagonal, clipped below at ``sigma_clip[0] * |size_ref|``
    (in the synthetic data the true diagonals lie within 0.70-1.25 x the class means): its levels
    and dilating convs are measured on clouds divided by that lower bound, the largest they can
    become.
    """


    strides = config.spec.level_strides()
    cap = measure_capacities(samples, config.n_points, config.voxel_size, config.grid, strides,
                             margin=margin)
    refs = np.linalg.norm(config.size_refs, axis=-1)
    index = {c: i for i, c in enumerate(config.object_ids)}
    normed = [SimpleNamespace(points=s.points / (config.sigma_clip[0] * refs[index[s.class_id]]))
              for s in samples]
    v0 = config.steer_voxel_sizes[0] / strides[0]  # measure_capacities applies the strides
    st = measure_capacities(normed, config.n_points, v0, config.grid, strides, margin=margin)
    return dataclasses.replace(
        config,
        input_capacity=config.input_capacity or cap["input"],
        level_capacities=config.level_capacities or cap["levels"],
        steer_capacities=config.steer_capacities or st["steer"],
        dilate_capacities=config.dilate_capacities or st["dilate"],
    )


def class_mean_sizes(samples, class_ids) -> tuple:
    """Mean box size (x, y, z) in metres of each class of ``class_ids`` over ``samples``."""
    out = []
    for c in class_ids:
        sizes = [s.size for s in samples if s.class_id == c]
        if not sizes:
            raise ValueError(f"samples: no training instance of class {c}")
        out.append(tuple(float(x) for x in np.mean(sizes, axis=0)))
    return tuple(out)
