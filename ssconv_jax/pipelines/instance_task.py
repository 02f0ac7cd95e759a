"""Instance-level pose: batches, augmentation, the training task, prediction and evaluation.

Everything the ``ssconv-jax train / evaluate / predict / demo`` commands do is a function here:

* :class:`InstanceBatches` - fixed-shape batches as a pure function of the step (resumable),
* :func:`augment` - rotation / translation jitter of the observed cloud (labels follow),
* :func:`instance_task` - the :class:`~ssconv_jax.training.trainer.TrainTask` (ADD(-S) of both stages),
* :func:`make_predictor` - a jitted ``batch -> (R, t)`` for :func:`~ssconv_jax.metrics.instance_eval.evaluate_predictor`.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.checks import CapacityOverflowError
from ssconv_jax.core.equivariance import grid_rotations
from ssconv_jax.core.rotations import geodesic_distance, random_jitter_rotation
from ssconv_jax.data.batching import collate, epoch_batch, make_example
from ssconv_jax.models.instance import InstancePoseConfig, InstancePoseNet
from ssconv_jax.pipelines.capacity import measure_capacities
from ssconv_jax.training.losses import masked_mean, point_matching_loss
from ssconv_jax.training.trainer import TrainTask

__all__ = ["InstanceBatches", "augment", "check_overflow", "default_capacities", "eval_apply",
           "instance_task",
           "make_predictor", "object_index", "pose_equivariance_error", "vote_loss"]

MODEL_KEYS = ("points", "rgb", "valid_points", "obj_index")


def object_index(obj_ids, object_ids) -> np.ndarray:
    """Positions of ``obj_ids`` in the network's ``object_ids`` (clear error for unknown ones)."""
    table = {int(o): i for i, o in enumerate(object_ids)}
    unknown = sorted({int(o) for o in np.ravel(obj_ids)} - set(table))
    if unknown:
        raise ValueError(f"obj_id: objects {unknown} are not among the network's object_ids "
                         f"{tuple(object_ids)}")
    return np.asarray([table[int(o)] for o in np.ravel(obj_ids)], np.int32).reshape(np.shape(obj_ids))


def add_model_inputs(batch: dict, object_ids) -> dict:
    """Add ``obj_index`` and ``valid_points`` (B, N) (all rows of a fixed-size cloud are real
    points: resampled duplicates are averaged into their voxel like any other point)."""
    b = dict(batch)
    b["obj_index"] = object_index(b["obj_id"], object_ids)
    b["valid_points"] = np.ones(b["points"].shape[:2], bool)
    return b


class InstanceBatches:
    """``batches(step) -> batch``: a pure function of the step, so a resumed run sees the same data.

    Epoch e = step // steps_per_epoch shuffles the samples with SeedSequence([seed, e]); batch
    b of it draws its points with SeedSequence([seed, e, b]).
    """

    def __init__(self, samples, object_ids, batch_size: int, n_points: int, n_model_points: int,
                 seed: int = 0):
        if len(samples) < batch_size:
            raise ValueError(f"batch_size: {batch_size} exceeds the {len(samples)} training samples")
        self.samples, self.object_ids = samples, tuple(object_ids)
        object_index([s.obj_id for s in samples], self.object_ids)  # validates
        self.batch_size, self.n_points, self.n_model_points = batch_size, n_points, n_model_points
        self.seed = int(seed)
        self.steps_per_epoch = len(samples) // batch_size

    def __call__(self, step: int) -> dict:
        ids, rng = epoch_batch(self.seed, step, len(self.samples), self.batch_size)
        ex = [make_example(self.samples[int(i)], rng, self.n_points, self.n_model_points) for i in ids]
        return add_model_inputs(collate(ex), self.object_ids)


def augment(batch: dict, key, rot_deg: float = 5.0, trans_m: float = 0.02, so3: bool = False):
    """Rigidly move each observed cloud about its centroid c: p' = Q (p - c) + c + d, with Q
    Euler jitter of +-rot_deg per angle (or uniform on SO(3) with ``so3``) and d uniform in
    +-trans_m per axis; the labels follow: R' = Q R, t' = Q (t - c) + c + d."""
    kq, kd = jax.random.split(key)
    n = batch["points"].shape[0]
    Q = e3nn.rand_matrix(kq, (n,)) if so3 else random_jitter_rotation(kq, (n,), rot_deg)
    d = jax.random.uniform(kd, (n, 3), minval=-trans_m, maxval=trans_m)
    c = jnp.mean(batch["points"], axis=1)
    pts = jnp.einsum("bij,bnj->bni", Q, batch["points"] - c[:, None]) + (c + d)[:, None]
    t = jnp.einsum("bij,bj->bi", Q, batch["t"] - c) + c + d
    return dict(batch, points=pts, R=Q @ batch["R"], t=t)


def vote_loss(votes, rel, batch, scale: float):
    """Per-point auxiliary loss on stage-1 votes (B, N, 3, 3) = [offset, a, b]: the offset should
    reach the object centre, (t - p) / scale, and for objects without a continuous symmetry the
    unit vectors a, b should be the model's x and y axes in the camera, R[:, 0] and R[:, 1].
    Dense supervision converges much faster than the averaged pose alone."""
    target_o = (batch["t"][:, None, :] - batch["points"]) / scale
    lo = jnp.sum((votes[:, :, 0] - target_o) ** 2, -1)
    unit = votes[:, :, 1:] / jnp.sqrt(jnp.sum(votes[:, :, 1:] ** 2, -1, keepdims=True) + 1e-12)
    axes = jnp.swapaxes(batch["R"][:, :, :2], 1, 2)  # (B, 2, 3): columns 0, 1
    lr = jnp.sum((unit - axes[:, None]) ** 2, axis=(-1, -2))
    lr = jnp.where(batch["symmetric"][:, None], 0.0, lr)
    per_sample = jnp.mean(lo + lr, axis=1)
    return masked_mean(per_sample, batch["valid"])


def instance_task(net: InstancePoseNet, rot_deg: float = 5.0, trans_m: float = 0.02,
                  so3: bool = False, vote_weight: float = 0.0, evaluate=None,
                  best_metric: str | None = None) -> TrainTask:
    """Training task: ADD(-S) point matching of stage 1 plus that of the final pose (the
    paper's loss), optionally plus ``vote_weight`` times :func:`vote_loss` on stage 1.

    Metrics: ``add1``, ``add2`` (metres), ``votes1``, ``rot_deg`` / ``trans_mm`` (final pose
    errors), ``overflow`` (fraction of samples whose clouds did not fit some capacity) and
    ``dropped`` (mean points outside the grid).
    """
    two = net.config.two_stage

    def init(rng, batch):
        kp, kd = jax.random.split(rng)
        return net.init({"params": kp, "dropout": kd}, *[batch[k] for k in MODEL_KEYS], train=False)

    def loss(params, batch_stats, batch, rng, train):
        ka, kd = jax.random.split(rng)
        b = augment(batch, ka, rot_deg, trans_m, so3) if train else batch
        out, upd = net.apply({"params": params, "batch_stats": batch_stats},
                             *[b[k] for k in MODEL_KEYS], train=train, rngs={"dropout": kd},
                             mutable=["batch_stats"])
        args = (b["R"], b["t"], b["model_points"], b["symmetric"], b["valid"])
        l1, _ = point_matching_loss(out["R1"], out["t1"], *args)
        total, metrics = l1, {"add1": l1}
        if vote_weight > 0:
            lv = vote_loss(out["votes1"], out["rel1"], b, net.config.scale)
            total, metrics["votes1"] = total + vote_weight * lv, lv
        if two:
            l2, _ = point_matching_loss(out["R"], out["t"], *args)
            total, metrics["add2"] = total + l2, l2
        metrics["rot_deg"] = masked_mean(jnp.rad2deg(geodesic_distance(out["R"], b["R"])), b["valid"])
        metrics["trans_mm"] = masked_mean(1000 * jnp.linalg.norm(out["t"] - b["t"], axis=-1), b["valid"])
        metrics["overflow"] = jnp.mean(out["overflow"].astype(jnp.float32))
        metrics["dropped"] = jnp.mean(out["n_dropped"].astype(jnp.float32))
        return total, (upd["batch_stats"], metrics)

    return TrainTask(init=init, loss=loss, evaluate=evaluate, best_metric=best_metric)


def check_overflow(step: int, metrics) -> None:
    """Training callback: stop with a clear error when a capacity overflowed."""
    if float(metrics.get("overflow", 0.0)) > 0:
        raise CapacityOverflowError(
            f"step {step}: a cloud needed more rows than a level capacity of the network; "
            "rerun with larger capacities (model.level_capacities / steer_capacities / "
            "dilate_capacities) or a larger capacity margin")


@functools.lru_cache(maxsize=32)
def eval_apply(config: InstancePoseConfig, n_iter: int | None = None):
    """The jitted eval-mode ``apply(variables, points, rgb, valid, obj_index)`` of a network
    config, cached per (config, n_iter) so that periodic validation, the final evaluation,
    equivariance checks and predictions in one process compile it once per batch shape."""
    net = InstancePoseNet(config)
    return jax.jit(lambda v, p, c, m, o: net.apply(v, p, c, m, o, train=False, n_iter=n_iter))


def make_predictor(net: InstancePoseNet, variables, n_iter: int | None = None):
    """Jitted ``predict(batch) -> (R (B, 3, 3), t (B, 3))`` in eval mode; raises
    CapacityOverflowError when a cloud did not fit the network's capacities."""
    object_ids = net.config.object_ids
    run = eval_apply(net.config, n_iter)

    def predict(batch):
        b = add_model_inputs(batch, object_ids) if "obj_index" not in batch else batch
        out = run(variables, *[jnp.asarray(b[k]) for k in MODEL_KEYS])
        ovf = np.asarray(out["overflow"]) & np.asarray(b.get("valid", True))
        if ovf.any():
            raise CapacityOverflowError(
                f"{int(ovf.sum())} cloud(s) of this batch need more rows than the network's "
                "capacities; retrain (or re-export) with larger capacities")
        return np.asarray(out["R"]), np.asarray(out["t"])

    return predict


def default_capacities(config: InstancePoseConfig, samples, margin: float = 1.25) -> InstancePoseConfig:
    """``config`` with capacities measured on ``samples`` where it leaves them None."""


    cap = measure_capacities(samples, config.n_points, config.voxel_size, config.grid,
                             config.spec.level_strides(), margin=margin)
    return replace(
        config,
        input_capacity=config.input_capacity or cap["input"],
        level_capacities=config.level_capacities or cap["levels"],
        steer_capacities=config.steer_capacities or cap["steer"],
        dilate_capacities=config.dilate_capacities or cap["dilate"],
    )


def pose_equivariance_error(net: InstancePoseNet, variables, batch: dict, rotations=None,
                            n_iter: int | None = None) -> dict:
    """How far the predicted pose is from rotating with the input: for each rotation Q (default:
    the 23 non-identity grid rotations) the cloud is rotated about the camera origin and
    (R, t) compared with (Q R, Q t). Returns {"R_abs": max |R_Q - Q R| (entries of the
    matrices), "rot_deg": the largest angle between R_Q and Q R (arccos-limited: ~0.1 deg
    floor in float32), "trans_mm": max |t_Q - Q t|, "per_rotation": [(R_abs, rot_deg,
    trans_mm), ...]}: ~0 for the equivariant head; the MLP head's deviation is what the
    original's non-equivariant heads cost."""

    rotations = grid_rotations()[1:] if rotations is None else np.asarray(rotations)
    b = add_model_inputs(batch, net.config.object_ids) if "obj_index" not in batch else batch
    run = eval_apply(net.config, n_iter)
    args = [jnp.asarray(b[k]) for k in MODEL_KEYS]
    base = run(variables, *args)
    per = []
    for Q in rotations:
        Q = jnp.asarray(Q, jnp.float32)
        out = run(variables, jnp.einsum("ij,bnj->bni", Q, args[0]), *args[1:])
        r_abs = jnp.max(jnp.abs(out["R"] - Q @ base["R"]))
        rot = jnp.rad2deg(geodesic_distance(out["R"], Q @ base["R"]))
        tr = 1000 * jnp.linalg.norm(out["t"] - base["t"] @ Q.T, axis=-1)
        per.append((float(r_abs), float(jnp.max(rot)), float(jnp.max(tr))))
    per = np.asarray(per)
    return {"R_abs": float(per[:, 0].max()), "rot_deg": float(per[:, 1].max()),
            "trans_mm": float(per[:, 2].max()), "per_rotation": per.tolist()}
