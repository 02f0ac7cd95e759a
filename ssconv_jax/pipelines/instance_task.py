"""Instance-level pose: batches, the training task, prediction and the object names of a dataset.

* :class:`InstanceBatches` - fixed-shape batches as a pure function of the step (resumable),
* :func:`instance_task` - the :class:`~ssconv_jax.training.state.TrainTask` (ADD(-S) of both stages),
* :func:`make_predictor` - a jitted ``batch -> (R, t)`` for
  :func:`~ssconv_jax.metrics.instance_eval.evaluate_predictor`,
* :func:`dataset_object_names` - object names of a BOP dataset (synthetic, LineMOD or ids).

The shared pieces (augmentation, split, object index, capacities) are in
:mod:`ssconv_jax.pipelines.scaffold`.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.equivariance import grid_rotations
from ssconv_jax.core.reductions import masked_mean
from ssconv_jax.core.rotations import geodesic_distance
from ssconv_jax.data.batching import make_example
from ssconv_jax.data.readers.bop import read_models_info
from ssconv_jax.data.readers.linemod_meta import LINEMOD_NAMES, is_linemod_models
from ssconv_jax.data.synth.meshes import SYNTH_OBJECT_IDS, get_object
from ssconv_jax.models.configs import InstancePoseConfig
from ssconv_jax.models.heads import vote_axes
from ssconv_jax.models.instance import InstancePoseNet
from ssconv_jax.pipelines.pose_refine import IcpRefine, refiner
from ssconv_jax.pipelines.pose_views import ViewConsensus, consensus_apply
from ssconv_jax.pipelines.scaffold import StepBatches, add_model_inputs, augment, checked_predictor
from ssconv_jax.pipelines.scaffold import eval_apply as cached_eval_apply
from ssconv_jax.pipelines.sensor_noise import SensorNoise, sensor_noise
from ssconv_jax.training.losses import point_matching_loss
from ssconv_jax.training.state import TrainTask

__all__ = ["MODEL_KEYS", "InstanceBatches", "dataset_object_names", "eval_apply", "instance_apply",
           "instance_task", "make_predictor", "pose_equivariance_error", "vote_loss"]

MODEL_KEYS = ("points", "rgb", "valid_points", "obj_index")


class InstanceBatches(StepBatches):
    """:class:`~ssconv_jax.pipelines.scaffold.StepBatches` of
    :func:`ssconv_jax.data.batching.make_example` (N points, M model points per sample)."""

    def __init__(self, samples, object_ids, batch_size: int, n_points: int, n_model_points: int,
                 seed: int = 0):
        super().__init__(samples, object_ids, batch_size, functools.partial(
            make_example, n_points=n_points, n_model_points=n_model_points), seed)


def vote_loss(votes, voters, batch, scale: float, mode: str = "unit"):
    """Per-point auxiliary loss on stage-1 votes (B, N, 3, 3) = [offset, a, b] of the voting
    points ``voters`` (B, N) bool: the offset should reach the object centre, (t - p) / scale,
    and for objects without a continuous symmetry the unit vectors a, b should be the model's x
    and y axes in the camera, R[:, 0] and R[:, 1]. Dense supervision converges much faster than
    the averaged pose alone."""
    target_o = (batch["t"][:, None, :] - batch["points"]) / scale
    lo = jnp.sum((votes[:, :, 0] - target_o) ** 2, -1)
    axes = jnp.swapaxes(batch["R"][:, :, :2], 1, 2)  # (B, 2, 3): columns 0, 1
    lr = jnp.sum((vote_axes(votes, mode) - axes[:, None]) ** 2, axis=(-1, -2))
    lr = jnp.where(batch["symmetric"][:, None], 0.0, lr)
    per_sample = masked_mean(lo + lr, voters, axis=1)
    return masked_mean(per_sample, batch["valid"])


def instance_task(net: InstancePoseNet, rot_deg: float = 5.0, trans_m: float = 0.02,
                  so3: bool = False, vote_weight: float = 0.0, evaluate=None,
                  best_metric: str | None = None, noise: SensorNoise | None = None) -> TrainTask:
    """Training task: ADD(-S) point matching of stage 1 plus that of the final pose (the
    paper's loss), optionally plus ``vote_weight`` times :func:`vote_loss` on stage 1.
    Training batches are rigidly jittered (:func:`augment`) and, with ``noise``, degraded like
    a real sensor's clouds (:func:`sensor_noise`; None: not at all).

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
        if train and noise is not None:
            b = sensor_noise(b, jax.random.fold_in(rng, 2), noise)
        out, upd = net.apply({"params": params, "batch_stats": batch_stats},
                             *[b[k] for k in MODEL_KEYS], train=train, rngs={"dropout": kd},
                             mutable=["batch_stats"])
        args = (b["R"], b["t"], b["model_points"], b["symmetric"], b["valid"])
        l1, _ = point_matching_loss(out["R1"], out["t1"], *args)
        total, metrics = l1, {"add1": l1}
        if vote_weight > 0:
            lv = vote_loss(out["votes1"], out["voters1"], b, net.config.encoder.scale,
                           net.config.head.votes)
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


def eval_apply(config: InstancePoseConfig, n_iter: int | None = None):
    """The jitted eval-mode ``apply(variables, points, rgb, valid, obj_index)`` of a network
    config (cached: :func:`ssconv_jax.pipelines.scaffold.eval_apply`)."""
    return cached_eval_apply(InstancePoseNet, config, n_iter)


def instance_apply(config: InstancePoseConfig, n_iter: int | None = None,
                   views: ViewConsensus | None = None):
    """:func:`eval_apply`, or with ``views`` its :func:`~ssconv_jax.pipelines.pose_views.consensus_apply`
    (the same call and outputs, R and t the views' consensus)."""
    apply = eval_apply(config, n_iter)
    return consensus_apply(apply, views) if views is not None else apply


def make_predictor(net: InstancePoseNet, variables, n_iter: int | None = None,
                   refine: IcpRefine | None = None, views: ViewConsensus | None = None):
    """Jitted ``predict(batch) -> (R (B, 3, 3), t (B, 3))`` in eval mode (``batch`` of
    :func:`ssconv_jax.data.batching.collate`); raises CapacityOverflowError when a cloud did not
    fit the network's capacities. With ``views`` the pose is the consensus of the network on
    turned copies of each cloud (:mod:`ssconv_jax.pipelines.pose_views`); with ``refine`` the
    poses are then refined by ICP against ``batch["model_points"]``
    (:mod:`ssconv_jax.pipelines.pose_refine`)."""
    object_ids = net.config.object_ids
    run = checked_predictor(instance_apply(net.config, n_iter, views), variables, MODEL_KEYS,
                            ("R", "t"))
    icp = refiner(refine) if refine is not None else None

    def predict(batch):
        batch = add_model_inputs(batch, object_ids) if "obj_index" not in batch else batch
        out = run(batch)
        if icp is None:
            return out["R"], out["t"]
        if "model_points" not in batch:
            raise ValueError("refine: ICP needs the batch's model_points (the object's model)")
        model = jnp.asarray(batch["model_points"])
        R, t, _, _ = icp(jnp.asarray(batch["points"]), jnp.asarray(batch["valid_points"]), model,
                      jnp.ones(model.shape[:2], bool), out["R"], out["t"])
        return np.asarray(R), np.asarray(t)

    return predict


def _is_synthetic(info: dict) -> bool:
    """Whether models_info entries are those of :mod:`ssconv_jax.data.synth.meshes` (the
    generator writes its library's diameters; a real dataset matching all of them is unlikely)."""
    return all(o in SYNTH_OBJECT_IDS and abs(info[o]["diameter"] - 1000 * get_object(o).diameter) < 1e-3
               for o in info)


def dataset_object_names(root) -> dict[int, str]:
    """Object names of a BOP dataset, from its ``models/models_info.json``: the synthetic
    library's names for a dataset written by :func:`ssconv_jax.data.synth.bop_scenes.generate_bop_dataset`
    (recognised by its model diameters), LineMOD names for LineMOD (diameters within 1 %),
    otherwise a ``name`` key of the entries or ``obj_<id>``."""
    info = read_models_info(os.path.join(os.fspath(root), "models", "models_info.json"))
    if _is_synthetic(info):
        return {o: get_object(o).name for o in info}
    if is_linemod_models(info):
        return {o: LINEMOD_NAMES[o] for o in info}
    return {o: str(e.get("name", f"obj_{o:06d}")) for o, e in info.items()}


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
