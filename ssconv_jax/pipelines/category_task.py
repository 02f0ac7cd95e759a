"""Category-level pose and size: samples from NOCS frames, batches, the training task, prediction.

* :func:`load_category_samples` - every annotated instance of a NOCS subset as a
  :class:`CategorySample` (observed cloud, NOCS labels, pose with symmetric labels canonicalised),
* :class:`CategoryBatches` - fixed-shape batches as a pure function of the step (resumable),
* :func:`category_task` - the :class:`~ssconv_jax.training.state.TrainTask` (rotation + translation +
  size + NOCS of both stages, plus per-point votes),
* :func:`make_category_predictor` / :func:`predict_frames` - jitted prediction and the per-image
  result dicts that :func:`ssconv_jax.metrics.nocs_map.evaluate_nocs` scores.
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from ssconv_jax.common.inflight import DEFAULT_IN_FLIGHT, in_flight_map, seconds_after_first
from ssconv_jax.core.reductions import masked_mean
from ssconv_jax.data.batching import choose_indices
from ssconv_jax.data.readers.nocs import NocsDataset, instance_points, is_nocs_symmetric, read_gt_json
from ssconv_jax.metrics.pose import rotation_error_deg_jnp
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.models.configs import CategoryPoseConfig
from ssconv_jax.models.heads import vote_axes
from ssconv_jax.pipelines.scaffold import (
    StepBatches,
    augment,
    checked_predictor,
    collate_examples,
    eval_apply,
)
from ssconv_jax.pipelines.sensor_noise import SensorNoise, sensor_noise
from ssconv_jax.training.state import TrainTask

__all__ = ["LENGTH_UNITS", "MODEL_KEYS", "NOCS_LOSSES", "ORIGINAL_LOSS", "ROTATION_LOSSES",
           "CategoryBatches", "CategorySample", "canonical_symmetric_rotation",
           "category_task", "class_mean_sizes", "compose_srt", "decompose_srt", "detection_samples",
           "load_category_samples", "make_category_example", "make_category_predictor",
           "predict_frames"]

MODEL_KEYS = ("points", "rgb", "valid_points", "obj_index")


@dataclass
class CategorySample:
    """One annotated instance of a frame.

    points (M, 3) camera-frame metres and colors (M, 3) in [0, 1] of its mask pixels with depth;
    nocs (M, 3) centred NOCS labels of those pixels (in the canonicalised frame); R (3, 3), t (3,)
    metres: camera point = |size| R nocs + t; size (3,) metres (the box extents); obj_id: the
    NOCS class id (categories are the objects of this task);
    symmetric: the label was canonicalised about y (bottle, bowl, can; mug without handle).
    score: the detection's confidence (1 for a ground-truth mask); subset: the NOCS subset it
    was read from; inst_id: negative for a detection (-1 - its index in the detection file).
    """

    points: np.ndarray
    colors: np.ndarray
    nocs: np.ndarray
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    symmetric: bool
    handle_visible: bool
    prefix: str
    inst_id: int
    score: float = 1.0
    subset: str = ""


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
    with fewer than ``min_pixels`` valid pixels (counted in the returned info). Frames without a
    ``_gt.json`` are skipped and counted (``convert-nocs`` writes none where no instance could
    be labelled); a subset with none at all is an error. Returns (samples, info) with info =
    {"frames", "instances", "skipped_small", "frames_without_gt"}.
    """


    ds = NocsDataset(root, subset)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    want = None if classes is None else {int(c) for c in classes}
    out, small, no_gt = [], 0, 0
    for i in tqdm(range(len(ds)), desc=f"reading {subset}", disable=not progress, leave=False):
        if not os.path.isfile(ds.index[i] + "_gt.json"):
            no_gt += 1
            continue
        frame = ds[i]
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
            sym = is_nocs_symmetric(cid, hv)
            if sym:
                Rc = canonical_symmetric_rotation(R, t)
                nocs = nocs @ (R.T @ Rc)  # row form of R_y^T n, R_y = R^T Rc
                R = Rc
            out.append(CategorySample(
                obs["points"], obs["colors"], nocs.astype(np.float32), cid, R.astype(np.float32),
                t.astype(np.float32), (s * gt.scales[k]).astype(np.float32), sym, hv,
                frame.prefix, int(inst_id), subset=subset))
    if no_gt == len(ds):
        raise ValueError(f"dataset: no frame of {ds.dir} has a _gt.json; category training and "
                         "evaluation need poses (published NOCS data: run `ssconv-jax "
                         "convert-nocs` first)")
    return out, {"frames": len(ds), "instances": len(out), "skipped_small": small,
                 "frames_without_gt": no_gt}


def make_category_example(sample: CategorySample, rng, n_points: int) -> dict:
    """One training example of ``sample``: ``n_points`` of its pixels drawn with ``rng``
    (resampled when it has fewer), their colours and NOCS labels, and its pose, size and class."""
    idx, _ = choose_indices(len(sample.points), n_points, rng)
    return {"points": sample.points[idx], "rgb": sample.colors[idx], "nocs": sample.nocs[idx],
            "obj_id": np.int32(sample.obj_id), "R": sample.R, "t": sample.t,
            "size": sample.size, "symmetric": np.bool_(sample.symmetric), "valid": np.bool_(True)}


class CategoryBatches(StepBatches):
    """:class:`~ssconv_jax.pipelines.scaffold.StepBatches` of :func:`make_category_example`.
    Keys: points, rgb, nocs (B, N, 3), obj_id, obj_index, R, t, size, symmetric, valid,
    valid_points.

    ``weights`` ({subset: weight}, the samples' ``subset``): a mix of subsets. Each example of
    step s draws its subset with probability weight / sum(weights), then one of that subset's
    samples uniformly (with replacement across steps, as the original draws its images), with
    SeedSequence([seed, 29, s]): still a pure function of the step.
    """

    def __init__(self, samples, object_ids, batch_size: int, n_points: int, seed: int = 0,
                 weights=None):
        super().__init__(samples, object_ids, batch_size,
                         functools.partial(make_category_example, n_points=n_points), seed)
        self.groups = None
        if weights:
            names = list(weights)
            groups = [np.flatnonzero([x.subset == n for x in samples]) for n in names]
            empty = [n for n, g in zip(names, groups, strict=True) if len(g) == 0]
            if empty:
                raise ValueError(f"train_subsets: no training sample of {empty}")
            w = np.asarray([float(weights[n]) for n in names])
            self.groups, self.probs = groups, w / w.sum()

    def __call__(self, step: int) -> dict:
        if self.groups is None:
            return super().__call__(step)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 29, int(step)]))
        which = rng.choice(len(self.groups), size=self.batch_size, p=self.probs)
        ids = [self.groups[k][rng.integers(len(self.groups[k]))] for k in which]
        return collate_examples([self.example(self.samples[int(i)], rng) for i in ids],
                                self.object_ids)


#: loss options: ours (the defaults) and the original SS-Conv's (``REAL275/model.py`` ``Loss``)
ROTATION_LOSSES = ("sum", "mean")  # over the 3 columns of the per-column L2 distance
LENGTH_UNITS = ("grid", "metre")  # translation / size L2 divided by the grid half-width, or not
NOCS_LOSSES = ("l1", "l2")  # per point: sum of |differences|, or the Euclidean distance
ORIGINAL_LOSS = {"rotation": "mean", "lengths": "metre", "nocs": "l2"}


def _pose_size_loss(R, t, s, b, unit: float, rotation: str = "sum"):
    """Per-sample rotation (per-column L2 distances, summed or averaged over the columns) +
    translation + size L2 (in units of ``unit`` metres)."""
    cols = jnp.linalg.norm(R - b["R"], axis=-2)
    rot = jnp.sum(cols, -1) if rotation == "sum" else jnp.mean(cols, -1)
    tr = jnp.linalg.norm(t - b["t"], axis=-1) / unit
    sz = jnp.linalg.norm(s - b["size"], axis=-1) / unit
    return rot, tr, sz


def _nocs_loss(nocs, b, kind: str = "l1"):
    diff = nocs - b["nocs"]
    per_point = jnp.sum(jnp.abs(diff), -1) if kind == "l1" else jnp.linalg.norm(diff, axis=-1)
    w = b["valid_points"].astype(per_point.dtype)
    return jnp.sum(per_point * w, 1) / jnp.maximum(jnp.sum(w, 1), 1.0)


def category_vote_loss(votes, voters, b, scale: float, mode: str = "unit"):
    """Per-point stage-1 votes [offset, a, b] (B, N, 3, 3) of the voting points ``voters``
    (B, N) bool: the offset should reach the centre, a and b the label's x and y axes (the
    canonicalised label is unique for symmetric ones too). Returns (B,)."""
    target_o = (b["t"][:, None, :] - b["points"]) / scale
    lo = jnp.sum((votes[:, :, 0] - target_o) ** 2, -1)
    axes = jnp.swapaxes(b["R"][:, :, :2], 1, 2)
    lr = jnp.sum((vote_axes(votes, mode) - axes[:, None]) ** 2, axis=(-1, -2))
    return masked_mean(lo + lr, voters, axis=1)


def category_task(net: CategoryPoseNet, rot_deg: float = 5.0, trans_m: float = 0.02,
                  vote_weight: float = 1.0, nocs_weight: float = 1.0, evaluate=None,
                  best_metric: str | None = None, relative: bool = False,
                  rotation_loss: str = "sum", length_unit: str = "grid",
                  nocs_loss: str = "l1", noise: SensorNoise | None = None) -> TrainTask:
    """Training task: for stage 1 and the final pose, rotation + translation + size + NOCS
    losses (weights 1), plus ``vote_weight`` x :func:`category_vote_loss`. Augmentation: the
    observed cloud is jittered (+-rot_deg per Euler angle, +-trans_m), labels follow (NOCS and
    size do not change); with ``noise`` it is then degraded like a real sensor's cloud
    (:func:`~ssconv_jax.pipelines.sensor_noise.sensor_noise`: depth noise along the camera rays,
    holes, colour; the NOCS labels of the points that stay are unchanged). ``noise`` needs
    camera-frame clouds, so not ``relative`` ones.

    Loss options (defaults: ours; the original's: :data:`ORIGINAL_LOSS`, no votes, no
    augmentation): ``rotation_loss`` "sum" or "mean" over the columns of the per-column L2
    distance (the original's mean is a third of the sum); ``length_unit`` "grid" (translation
    and size errors in units of the grid's half width) or "metre"; ``nocs_loss`` "l1" or "l2"
    (the per-point Euclidean distance, the original's).

    Metrics: loss terms, ``rot_deg`` (symmetric: y-axis angle), ``trans_mm``, ``size_mm``,
    ``nocs_cm`` (mean NOCS error x the object's diagonal), ``overflow``, ``dropped``. With
    ``relative`` (the tracking net, whose inputs are in units of the previous box diagonal) the
    length metrics are ``trans_rel`` / ``size_rel`` in those units and there is no NOCS metric.
    """
    cfg = net.config
    two = cfg.two_stage
    for name, v, allowed in (("rotation_loss", rotation_loss, ROTATION_LOSSES),
                             ("length_unit", length_unit, LENGTH_UNITS),
                             ("nocs_loss", nocs_loss, NOCS_LOSSES)):
        if v not in allowed:
            raise ValueError(f"{name}: expected one of {allowed}, got {v!r}")
    if relative and noise is not None and noise.active:
        raise ValueError("noise: the sensor degradations need camera-frame clouds (the camera at "
                         "the origin); relative (tracking) inputs are in the previous box's frame")
    unit_m = cfg.encoder.scale if length_unit == "grid" else 1.0

    def init(rng, batch):
        kp, kd = jax.random.split(rng)
        return net.init({"params": kp, "dropout": kd}, *[batch[k] for k in MODEL_KEYS], train=False)

    def loss(params, batch_stats, batch, rng, train):
        ka, kd = jax.random.split(rng)
        b = augment(batch, ka, rot_deg, trans_m) if train else batch
        if train and noise is not None:
            b = sensor_noise(b, jax.random.fold_in(rng, 2), noise)
        out, upd = net.apply({"params": params, "batch_stats": batch_stats},
                             *[b[k] for k in MODEL_KEYS], train=train, rngs={"dropout": kd},
                             mutable=["batch_stats"])
        v = b["valid"]
        stages = [("1", out["R1"], out["t1"], out["s1"], out["nocs1"])]
        if two:
            stages.append(("2", out["R"], out["t"], out["s"], out["nocs"]))
        total, metrics = 0.0, {}
        for tag, R, t, s, nocs in stages:
            rot, tr, sz = _pose_size_loss(R, t, s, b, unit_m, rotation_loss)
            for name, x in (("rot", rot), ("trans", tr), ("size", sz)):
                metrics[f"{name}{tag}"] = masked_mean(x, v)
            total = total + masked_mean(rot + tr + sz, v)
            if nocs_weight > 0:
                ln = masked_mean(_nocs_loss(nocs, b, nocs_loss), v)
                total, metrics[f"nocs{tag}"] = total + nocs_weight * ln, ln
        if vote_weight > 0:
            lv = masked_mean(category_vote_loss(out["votes1"], out["voters1"], b, cfg.encoder.scale,
                                                 cfg.head.votes), v)
            total, metrics["votes1"] = total + vote_weight * lv, lv
        diag = jnp.linalg.norm(b["size"], axis=-1)
        metrics["rot_deg"] = masked_mean(rotation_error_deg_jnp(out["R"], b["R"], b["symmetric"]), v)
        unit, suffix = (1.0, "rel") if relative else (1000.0, "mm")
        metrics[f"trans_{suffix}"] = masked_mean(unit * jnp.linalg.norm(out["t"] - b["t"], axis=-1), v)
        metrics[f"size_{suffix}"] = masked_mean(unit * jnp.linalg.norm(out["s"] - b["size"], axis=-1), v)
        if nocs_weight > 0:
            metrics["nocs_cm"] = masked_mean(100 * diag * _nocs_loss(out["nocs"], b) / 3, v)
        metrics["overflow"] = jnp.mean(out["overflow"].astype(jnp.float32))
        metrics["dropped"] = jnp.mean(out["n_dropped"].astype(jnp.float32))
        return total, (upd["batch_stats"], metrics)

    return TrainTask(init=init, loss=loss, evaluate=evaluate, best_metric=best_metric)


def make_category_predictor(config: CategoryPoseConfig, variables, n_iter: int | None = None):
    """Jitted ``predict(batch) -> dict(R (B, 3, 3), t (B, 3), s (B, 3), R1, t1, s1)`` in eval
    mode; raises CapacityOverflowError when a valid cloud did not fit the capacities."""
    return checked_predictor(eval_apply(CategoryPoseNet, config, n_iter), variables, MODEL_KEYS,
                             ("R", "t", "s", "R1", "t1", "s1"))


def detection_samples(objects) -> list[CategorySample]:
    """:class:`CategorySample` of detected objects
    (:func:`~ssconv_jax.data.readers.nocs_detections.detected_objects`) for prediction: their
    clouds and classes; a detection has no label, so nocs, R, t and size are NaN (prediction
    reads only the cloud and the class) and ``score`` is the detector's."""
    out = []
    for d in objects:
        nan3 = np.full(3, np.nan, np.float32)
        out.append(CategorySample(d.points, d.colors, np.full_like(d.points, np.nan), d.class_id,
                                  np.full((3, 3), np.nan, np.float32), nan3, nan3.copy(), False,
                                  True, d.prefix, -1 - d.index, score=d.score))
    return out


def predict_frames(predict, samples, object_ids, n_points: int, batch_size: int = 16,
                   seed: int = 0, progress: bool = True, frames=None,
                   in_flight: int = DEFAULT_IN_FLIGHT):
    """Predict every sample (padding the last batch) and group them per image into the NOCS
    result dicts: gt_* from the frame's ``_gt.json``, pred_* with the sample's ``score`` (1
    for ground-truth masks; the detector's for :func:`detection_samples`). ``frames``: image
    prefixes to include even without a sample (their ground truth is then missed).
    ``in_flight``: batches predicted at once (:func:`~ssconv_jax.common.inflight.in_flight_map`;
    ``predict`` must be thread-safe). Returns (results, seconds of prediction after the first
    batch: :func:`~ssconv_jax.common.inflight.seconds_after_first`)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 5]))

    def batches():  # built in order on this thread: the draws do not depend on in_flight
        for i in range(0, len(samples), batch_size):
            chunk = samples[i:i + batch_size]
            ex = [make_category_example(s, rng, n_points) for s in chunk]
            ex = ex + [dict(ex[0], valid=np.bool_(False)) for _ in range(batch_size - len(ex))]
            yield len(chunk), collate_examples(ex, object_ids)

    preds, calls = [], []
    bar = tqdm(total=len(samples), desc="predicting", unit="object", disable=not progress,
               leave=False)
    try:
        with contextlib.closing(in_flight_map(lambda b: predict(b[1]), batches(), in_flight)) as done:
            for call in done:
                calls.append(call._replace(item=None, value=None))  # the timings only
                preds += [{k: v[j] for k, v in call.value.items()} for j in range(call.item[0])]
                bar.update(call.item[0])
    finally:
        bar.close()
    seconds = seconds_after_first(calls, in_flight)
    by_image: dict[str, list] = {p: [] for p in frames or ()}
    for s, p in zip(samples, preds, strict=True):
        by_image.setdefault(s.prefix, []).append((s, p))
    results = []
    for prefix, items in by_image.items():
        gt = read_gt_json(prefix + "_gt.json")
        pr = [p for _, p in items]
        sizes = np.stack([p["s"] for p in pr]).astype(np.float64) if pr else np.zeros((0, 3))
        diag = np.linalg.norm(sizes, axis=-1)
        RTs = compose_srt(np.stack([p["R"] for p in pr]), np.stack([p["t"] for p in pr]), diag) \
            if pr else np.zeros((0, 4, 4))
        results.append({
            "image_path": prefix,
            "gt_class_ids": np.asarray(gt.class_ids, np.int64), "gt_RTs": np.asarray(gt.RTs),
            "gt_scales": np.asarray(gt.scales), "gt_handle_visibility": np.asarray(gt.handle_visible),
            "pred_class_ids": np.asarray([s.obj_id for s, _ in items], np.int64),
            "pred_RTs": RTs, "pred_scales": sizes / np.maximum(diag, 1e-12)[:, None],
            "pred_scores": np.asarray([s.score for s, _ in items], np.float64),
            "n_gt": len(gt.inst_ids),
        })
    return results, seconds


def class_mean_sizes(samples, object_ids) -> tuple:
    """Mean box size (x, y, z) in metres of each class of ``object_ids`` over ``samples``."""
    out = []
    for c in object_ids:
        sizes = [s.size for s in samples if s.obj_id == c]
        if not sizes:
            raise ValueError(f"samples: no training instance of class {c}")
        out.append(tuple(float(x) for x in np.mean(sizes, axis=0)))
    return tuple(out)
