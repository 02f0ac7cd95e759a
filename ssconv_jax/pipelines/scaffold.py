"""The task scaffold: the pieces every task (instance, category, tracking) shares, written once.

* :func:`split_train_val` - the held-out validation part of a train split (seeded);
* :func:`objects_of` / :func:`object_index` - the object vocabulary (categories are objects
  too): which object ids a run trains, and their positions in the network's ``object_ids``;
* :func:`collate_examples` / :func:`add_model_inputs` - stack per-sample example dicts into a
  batch with the network's inputs (``obj_index``, ``valid_points``);
* :func:`augment` - rigid jitter of the observed cloud (the labels follow);
* :class:`StepBatches` - ``batches(step) -> batch``, a pure function of the step (resumable),
  with a per-task example builder;
* :func:`fill_capacities` / :func:`fill_size_priors` - the one place that reads a model
  config's geometry (n_points, voxel size, grid, level strides, steering normalisation, size
  priors) and fills its row capacities from the data
  (``ssconv_jax.pipelines.capacity.measure_capacities``) and its size priors;
* :func:`eval_apply` / :func:`checked_predictor` - the cached jitted eval apply of a network
  and a predictor around it with the ONE overflow check of predictions;
  :func:`check_overflow` is the training-loop callback of the same check.

A sample is any object with ``points`` (M, 3) metres and ``obj_id`` (int).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.checks import CapacityOverflowError
from ssconv_jax.core.rotations import random_jitter_rotation
from ssconv_jax.data.batching import epoch_batch
from ssconv_jax.pipelines.capacity import measure_capacities

__all__ = ["StepBatches", "add_model_inputs", "augment", "check_overflow", "checked_predictor",
           "collate_examples", "eval_apply", "fill_capacities", "fill_size_priors", "object_index",
           "objects_of", "split_train_val", "trained_objects"]


def split_train_val(samples: Sequence, fraction: float, seed: int) -> tuple[list, list]:
    """(train, val): ``round(fraction * n)`` samples (at least 1) held out, drawn with
    SeedSequence([seed, 7]); each part keeps the input order. No split for ``fraction`` 0 or
    fewer than 10 samples."""
    if fraction <= 0 or len(samples) < 10:
        return list(samples), []
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    order = rng.permutation(len(samples))
    n_val = max(1, int(round(fraction * len(samples))))
    val = [samples[i] for i in sorted(order[:n_val])]
    train = [samples[i] for i in sorted(order[n_val:])]
    return train, val


def objects_of(samples: Sequence, objects=None) -> tuple[tuple[int, ...], list]:
    """(object ids, the samples of those objects): ``objects`` when given (every id must occur in
    the samples), else every ``obj_id`` that occurs, sorted."""
    present = sorted({int(s.obj_id) for s in samples})
    if objects is None:
        return tuple(present), list(samples)
    missing = sorted(set(int(o) for o in objects) - set(present))
    if missing:
        raise ValueError(f"objects: {missing} have no sample in the data (present: {present})")
    keep = {int(o) for o in objects}
    return tuple(int(o) for o in objects), [s for s in samples if int(s.obj_id) in keep]


def object_index(obj_ids, object_ids) -> np.ndarray:
    """Positions (same shape as ``obj_ids``, int32) of ``obj_ids`` in the network's
    ``object_ids``; a clear error for ids the network does not know."""
    table = {int(o): i for i, o in enumerate(object_ids)}
    unknown = sorted({int(o) for o in np.ravel(obj_ids)} - set(table))
    if unknown:
        raise ValueError(f"obj_id: objects {unknown} are not among the network's object_ids "
                         f"{tuple(object_ids)}")
    return np.asarray([table[int(o)] for o in np.ravel(obj_ids)], np.int32).reshape(np.shape(obj_ids))


def add_model_inputs(batch: dict, object_ids) -> dict:
    """``batch`` (with ``obj_id`` (B,) and ``points`` (B, N, 3)) plus the network inputs
    ``obj_index`` (B,) and ``valid_points`` (B, N) (every row of a fixed-size cloud is a real
    point: resampled duplicates average into their voxel like any other)."""
    b = dict(batch)
    b["obj_index"] = object_index(b["obj_id"], object_ids)
    b["valid_points"] = np.ones(b["points"].shape[:2], bool)
    return b


def collate_examples(examples: Sequence[dict], object_ids) -> dict:
    """Stack example dicts (same keys, each with ``obj_id`` and ``points`` (N, 3)) into a batch
    with :func:`add_model_inputs`."""
    if not examples:
        raise ValueError("examples: empty")
    return add_model_inputs({k: np.stack([e[k] for e in examples]) for k in examples[0]}, object_ids)


def augment(batch: dict, key, rot_deg: float = 5.0, trans_m: float = 0.02, so3: bool = False) -> dict:
    """Rigidly move each observed cloud (B, N, 3) about its centroid c: p' = Q (p - c) + c + d,
    with Q an Euler jitter of +-rot_deg per angle (or uniform on SO(3) with ``so3``) and d
    uniform in +-trans_m per axis; the labels follow: R' = Q R, t' = Q (t - c) + c + d (NOCS
    and sizes are in the object frame and do not change)."""
    kq, kd = jax.random.split(key)
    n = batch["points"].shape[0]
    Q = e3nn.rand_matrix(kq, (n,)) if so3 else random_jitter_rotation(kq, (n,), rot_deg)
    d = jax.random.uniform(kd, (n, 3), minval=-trans_m, maxval=trans_m)
    c = jnp.mean(batch["points"], axis=1)
    pts = jnp.einsum("bij,bnj->bni", Q, batch["points"] - c[:, None]) + (c + d)[:, None]
    t = jnp.einsum("bij,bj->bi", Q, batch["t"] - c) + c + d
    return dict(batch, points=pts, R=Q @ batch["R"], t=t)


class StepBatches:
    """``batches(step) -> batch``: a pure function of the step, so a resumed run sees the same data.

    Epoch e = step // steps_per_epoch shuffles the samples with SeedSequence([seed, e]); batch
    b of it draws with SeedSequence([seed, e, b]) (:func:`ssconv_jax.data.batching.epoch_batch`).
    ``example(sample, rng) -> dict`` builds one example (the per-task part); the batch is
    :func:`collate_examples` of them.
    """

    def __init__(self, samples: Sequence, object_ids, batch_size: int,
                 example: Callable[[object, np.random.Generator], dict], seed: int = 0):
        if len(samples) < batch_size:
            raise ValueError(f"batch_size: {batch_size} exceeds the {len(samples)} training samples")
        self.samples, self.object_ids = samples, tuple(object_ids)
        object_index([s.obj_id for s in samples], self.object_ids)  # validates
        self.batch_size, self.example, self.seed = int(batch_size), example, int(seed)
        self.steps_per_epoch = len(samples) // batch_size

    def __call__(self, step: int) -> dict:
        ids, rng = epoch_batch(self.seed, step, len(self.samples), self.batch_size)
        return collate_examples([self.example(self.samples[int(i)], rng) for i in ids], self.object_ids)


@dataclasses.dataclass
class _Cloud:
    points: np.ndarray


def fill_capacities(model, clouds: Sequence, margin: float = 1.25):
    """``model`` (a pose-network config) with the row capacities it leaves None measured on
    ``clouds`` (objects with ``points`` (M, 3) in the network's input units and ``obj_id``),
    times ``margin``.

    For a network whose Feature-Steering re-voxelises the cloud divided by the predicted box
    diagonal (the category net: ``sigma_clip`` and ``size_refs``), the diagonal is clipped below
    at ``sigma_clip[0] * |size_ref[class]|`` (in the synthetic data the true diagonals lie
    within 0.70-1.25 x the class means): the steering levels and dilating convs are measured on
    clouds divided by that lower bound, the largest they can become. Otherwise the steering
    levels re-voxelise the metric cloud at the backbone's voxel sizes (and one-stage networks
    have no steering levels: their steering capacities are unused).

    This function, :func:`fill_size_priors` and :func:`eval_apply` are the only places of the
    pipelines that read the model config's fields (besides ``encoder.n_points`` and ``object_ids``).
    """
    enc, st = model.encoder, model.steering
    if enc.input_capacity is not None and enc.level_capacities is not None and (
            st is None or (st.capacities is not None and st.dilate_capacities is not None)):
        return model
    strides = enc.level_strides
    cap = measure_capacities(clouds, enc.n_points, enc.voxel_size, enc.grid, strides, margin=margin)
    steer = cap
    if st is not None and getattr(model, "sigma_clip", None) is not None:
        refs = np.linalg.norm(model.size_refs, axis=-1)
        index = {int(c): i for i, c in enumerate(model.object_ids)}
        normed = [_Cloud(np.asarray(c.points) / (model.sigma_clip[0] * refs[index[int(c.obj_id)]]))
                  for c in clouds]
        v0 = model.steer_voxel_sizes[0] / strides[0]  # measure_capacities applies the strides
        steer = measure_capacities(normed, enc.n_points, v0, enc.grid, strides, margin=margin)
    return model.with_capacities(cap["input"], cap["levels"], steer["steer"], steer["dilate"])


def fill_size_priors(model, size_of: Callable[[int], tuple]):
    """A size-predicting config (``size_ref``) whose prior is one float with one (x, y, z) prior
    per object instead, ``size_of(obj_id)`` (e.g. the class's mean training size); unchanged
    when it has per-object priors already."""
    if not isinstance(model.size_ref, float):
        return model
    return dataclasses.replace(model, size_ref=tuple(size_of(int(o)) for o in model.object_ids))


@functools.lru_cache(maxsize=32)
def eval_apply(net_class, config, n_iter: int | None = None):
    """The jitted eval-mode ``apply(variables, *inputs)`` of ``net_class(config)``, cached per
    (class, config, n_iter) so that periodic validation, the final evaluation, equivariance
    checks and predictions in one process compile it once per batch shape."""
    net = net_class(config)
    return jax.jit(lambda v, *inputs: net.apply(v, *inputs, train=False, n_iter=n_iter))


def checked_predictor(apply, variables, input_keys: Sequence[str], output_keys: Sequence[str]):
    """``predict(batch) -> {key: np.ndarray}`` of the jitted ``apply(variables, *inputs)`` (eval
    mode) for ``batch[input_keys]``; raises CapacityOverflowError when a valid cloud (``batch
    ["valid"]``, all when absent) needed more rows than the network's capacities."""

    def predict(batch):
        out = apply(variables, *[jnp.asarray(batch[k]) for k in input_keys])
        ovf = np.asarray(out["overflow"]) & np.asarray(batch.get("valid", True))
        if ovf.any():
            raise CapacityOverflowError(
                f"{int(ovf.sum())} cloud(s) of this batch need more rows than the network's "
                "capacities; retrain with larger capacities (capacity_margin) or give them in "
                "the model config")
        return {k: np.asarray(out[k]) for k in output_keys}

    return predict


def check_overflow(step: int, metrics) -> None:
    """Training callback: stop with a clear error when a capacity overflowed."""
    if float(metrics.get("overflow", 0.0)) > 0:
        raise CapacityOverflowError(
            f"step {step}: a cloud needed more rows than a level capacity of the network; "
            "rerun with larger capacities (model.encoder.level_capacities / model.steering.capacities / "
            "dilate_capacities) or a larger capacity margin")


def trained_objects(objects, known, run_dir) -> tuple[int, ...]:
    """The object (class) ids an evaluation asks for: ``objects`` (None: every trained one,
    sorted), each of which the run in ``run_dir`` must know (``known``), else ValueError naming
    the missing ones."""
    known = set(known)
    want = tuple(objects) if objects else tuple(sorted(known))
    missing = sorted(set(want) - known)
    if missing:
        raise ValueError(f"objects: {missing} were not trained in {run_dir} ({sorted(known)})")
    return want
