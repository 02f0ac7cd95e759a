"""Run-level API of instance-level pose: configs, training, loading, evaluation, prediction.

Each ``ssconv-jax`` command is one function here:

=====================  =======================================================================
``train_instance``     BOP dataset -> trained run folder (checkpoints, log, plot, config)
``evaluate_instance``  run folder + any BOP dataset -> per-object ADD(-S) table, JSON, BOP CSV
``predict_instance``   run folder + one cloud -> pose
``run_demo``           synthetic data (generated if absent) -> train -> evaluate
=====================  =======================================================================
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from ssconv_jax.data.batching import choose_indices, collate, make_example
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.data.sample import EmptySampleError
from ssconv_jax.data.synth.bop_scenes import SynthConfig, generate_bop_dataset
from ssconv_jax.data.synth.meshes import object_library
from ssconv_jax.metrics.instance_eval import evaluate_predictor
from ssconv_jax.models.instance import InstancePoseConfig, InstancePoseNet
from ssconv_jax.pipelines.instance_task import (
    InstanceBatches,
    check_overflow,
    default_capacities,
    eval_apply,
    instance_task,
    make_predictor,
    object_index,
    pose_equivariance_error,
)
from ssconv_jax.pipelines.run_config import RunConfigMixin, apply_overrides, restore_run
from ssconv_jax.training.trainer import TrainConfig, load_run_config
from ssconv_jax.training.trainer import train as run_training

__all__ = ["InstanceRunConfig", "PRESETS", "evaluate_instance", "load_instance_model",
           "predict_instance", "run_demo", "train_instance"]

RESULTS_FILE = "results.json"


@dataclass
class InstanceRunConfig(RunConfigMixin):
    """Everything a training run needs (saved as ``config.json`` in the run folder).

    Attributes:
        dataset: BOP dataset root. train_split / test_split: split folder names.
        objects: object ids to train on (None: every annotated object of the train split).
        mask: "visib" or "full" (which BOP mask segments the cloud).
        model: the network (object_ids are filled from ``objects``; capacities left None
            are measured on the training clouds with ``capacity_margin``).
        train: optimiser and loop settings (``decay_steps`` 0 = one epoch).
        n_model_points: model points of the ADD(-S) loss.
        augment_rot_deg, augment_trans_m: jitter of the observed cloud (paper: 5 deg, 2 cm);
            augment_so3: rotate uniformly instead (for the MLP head, which must learn every
            orientation; the equivariant head does not need it).
        vote_weight: weight of the per-point auxiliary vote loss (0 = the paper's loss only).
        val_fraction: held out of the train split to select the best checkpoint.
        eval_samples: validation samples scored at each evaluation (at most).
    """

    dataset: str | None = None
    train_split: str = "train"
    test_split: str = "test"
    objects: tuple[int, ...] | None = None
    mask: str = "visib"
    model: InstancePoseConfig = field(default_factory=InstancePoseConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(out_dir=None))
    n_model_points: int = 256
    augment_rot_deg: float = 5.0
    augment_trans_m: float = 0.02
    augment_so3: bool = False
    vote_weight: float = 1.0
    capacity_margin: float = 1.25
    val_fraction: float = 0.1
    eval_samples: int = 128

    model_class: ClassVar[type] = InstancePoseConfig
    int_tuple_fields: ClassVar[tuple[str, ...]] = ("objects",)


# ----------------------------------------------------------------------------- presets
#: Demo presets.
#: "cpu" (<= 15 min on 2 cores): 4 objects (a symmetric can, camera, duck, stapler),
#: LineMOD-like views (camera above the object, in-plane rotation +-30 deg, as on a table),
#: 256-point clouds on a 32^3 grid of 1 cm voxels, the MLP head (it exploits the view prior and
#: learns fastest in this budget; see the README for the measured comparison with the
#: equivariant head), two stages with Feature-Steering refining the two finest levels.
#: "gpu": all 12 objects over the full view sphere, the paper's clouds (1024 points, 64^3 grid
#: of 5 mm voxels), the equivariant head, all levels steered, 30k steps.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu": dict(
        synth=dict(objects=(2, 4, 8, 11), n_train=250, n_test=40, workers=2,
                   elevation_deg=(10.0, 80.0), inplane_deg=(-30.0, 30.0)),
        run=dict(
            model=dict(n_points=256, grid=32, voxel_size=0.01, head="mlp", steer_levels=(0, 1),
                       bn_momentum=0.9, n_iter=2),
            train=dict(steps=1000, batch_size=16, lr=0.01, decay_steps=300, log_every=25,
                       checkpoint_every=250, eval_every=250),
            eval_samples=64,
        ),
    ),
    "gpu": dict(
        synth=dict(objects=None, n_train=1000, n_test=100, workers=8),
        run=dict(
            model=dict(n_points=1024, head="equivariant"),
            train=dict(steps=30000, batch_size=32, lr=0.01, decay_steps=3000, log_every=100,
                       checkpoint_every=2000, eval_every=2000),
            eval_samples=512,
        ),
    ),
}


# ----------------------------------------------------------------------------- data
def load_split(root, split: str, objects=None, mask: str = "visib", progress: bool = True):
    """All samples of one BOP split (objects filtered), read into memory with a progress bar."""


    ds = BopDataset(root, split, obj_ids=objects, mask=mask)
    out, empty = [], 0
    for i in tqdm(range(len(ds)), desc=f"reading {split}", disable=not progress, leave=False):
        try:
            out.append(ds[i])
        except EmptySampleError:
            empty += 1
    if not out:
        raise ValueError(f"dataset: split {split!r} of {root} has no usable samples")
    if empty and progress:
        print(f"{split}: skipped {empty} annotations whose masks hold no valid depth")
    return out


def _split_val(samples, fraction: float, seed: int):
    if fraction <= 0 or len(samples) < 10:
        return samples, []
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    order = rng.permutation(len(samples))
    n_val = max(1, int(round(fraction * len(samples))))
    val = [samples[i] for i in sorted(order[:n_val])]
    train = [samples[i] for i in sorted(order[n_val:])]
    return train, val


# ----------------------------------------------------------------------------- training
def train_instance(config: InstanceRunConfig, out_dir, resume: bool = True, progress: bool = True,
                   stop_after: int | None = None, samples=None) -> dict:
    """Train an InstancePoseNet; returns the trainer's summary plus the resolved config.

    ``samples`` (optional) is a list of ObjectSample to train on instead of reading
    ``config.dataset``. The run folder gets checkpoints/, best/, log.jsonl, training.png and
    config.json (``meta["run"]`` is the resolved InstanceRunConfig: measured capacities and
    object ids included, so ``load_instance_model`` rebuilds the identical network).
    """

    out_dir = Path(out_dir)
    if resume and (out_dir / "config.json").exists():
        # a resumed run rebuilds exactly the network it started with
        _, meta = load_run_config(out_dir)
        config = InstanceRunConfig.from_dict(meta["run"])
    if samples is None:
        if config.dataset is None:
            raise ValueError("config.dataset: no dataset root given (and no samples passed)")
        samples = load_split(config.dataset, config.train_split, config.objects, config.mask, progress)
    objects = config.objects or tuple(sorted({s.obj_id for s in samples}))
    keep = set(objects)
    samples = [s for s in samples if s.obj_id in keep]
    train_s, val_s = _split_val(samples, config.val_fraction, config.train.seed)
    model = dataclasses.replace(config.model, object_ids=tuple(objects))
    model = default_capacities(model, train_s, margin=config.capacity_margin)
    batches = InstanceBatches(train_s, objects, config.train.batch_size, model.n_points,
                              config.n_model_points, seed=config.train.seed)
    tcfg = dataclasses.replace(config.train, out_dir=os.fspath(out_dir), progress=progress,
                               decay_steps=config.train.decay_steps or batches.steps_per_epoch)
    config = dataclasses.replace(config, objects=tuple(objects), model=model, train=tcfg)
    net = InstancePoseNet(model)
    evaluate = None
    if val_s:
        val_eval = val_s[: config.eval_samples]

        def evaluate(state):
            from ssconv_jax.metrics.instance_eval import evaluate_predictor

            pred = make_predictor(net, {"params": state.params, "batch_stats": state.batch_stats})
            res = evaluate_predictor(pred, val_eval, batch_size=min(16, len(val_eval)),
                                     n_points=model.n_points, progress=False)
            return {"val_accuracy": res.mean_accuracy,
                    "val_rot_deg": float(np.median(res.column("r_err_deg"))),
                    "val_trans_mm": float(1000 * np.median(res.column("t_err_m")))}

    task = instance_task(net, config.augment_rot_deg, config.augment_trans_m, config.augment_so3,
                         config.vote_weight, evaluate=evaluate,
                         best_metric="val_accuracy" if val_s else None)
    t0 = time.time()
    state, summary = run_training(task, tcfg, batches, resume=resume,
                                  meta={"run": config.to_dict(), "task": "instance"},
                                  stop_after=stop_after, callback=check_overflow)
    summary["train_seconds"] = time.time() - t0
    summary["config"] = config.to_dict()
    summary["n_train"], summary["n_val"] = len(train_s), len(val_s)
    return {"state": state, "summary": summary}


def load_instance_model(run_dir, which: str = "best"):
    """(net, variables, InstanceRunConfig) of a run folder; ``which`` = "best" (falls back to
    the latest checkpoint when the run has no best/) or "latest"."""

    meta, variables = restore_run(run_dir, "instance", which)
    config = InstanceRunConfig.from_dict(meta["run"])
    return InstancePoseNet(config.model), variables, config


# ----------------------------------------------------------------------------- evaluation
def evaluate_instance(run_dir, dataset=None, split: str | None = None, objects=None,
                      n_iter: int | None = None, out_dir=None, progress: bool = True,
                      which: str = "best", batch_size: int = 16, samples=None, names=None):
    """Score a trained run on a BOP split (default: the run's dataset and test split).

    Writes ``results.json`` (summary + per-sample rows) and ``results_bop.csv`` into
    ``out_dir`` (default: the run folder). ``names`` maps object ids to names for the table.
    Returns the EvalResult.
    """

    net, variables, config = load_instance_model(run_dir, which)
    known = set(config.model.object_ids)
    if samples is None:
        dataset = dataset or config.dataset
        split = split or config.test_split
        want = objects or tuple(sorted(known))
        missing = sorted(set(want) - known)
        if missing:
            raise ValueError(f"objects: {missing} were not trained in {run_dir} ({sorted(known)})")
        samples = load_split(dataset, split, want, config.mask, progress)
    pred = make_predictor(net, variables, n_iter=n_iter)
    res = evaluate_predictor(pred, samples, batch_size=batch_size, n_points=config.model.n_points,
                             progress=progress, names=names)
    out_dir = Path(out_dir or run_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res.to_json(out_dir / RESULTS_FILE)
    res.write_bop_csv(out_dir / "results_bop.csv")
    return res


# ----------------------------------------------------------------------------- prediction
def predict_instance(run_dir, points, rgb=None, obj_id: int | None = None, n_iter=None,
                     which: str = "best", seed: int = 0) -> dict:
    """Pose of one segmented cloud: points (P, 3) metres (camera frame), rgb (P, 3) in [0, 1]
    (grey when None). The cloud is resampled to the network's N points. Returns
    {"R", "t", "R1", "t1", "obj_id", "n_points_in", "time_s"} (time_s includes compilation)."""


    net, variables, config = load_instance_model(run_dir, which)
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points: expected a non-empty (P, 3) cloud, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points: contains NaN or inf")
    rgb = np.full_like(points, 0.5) if rgb is None else np.asarray(rgb, np.float32)
    if rgb.shape != points.shape:
        raise ValueError(f"rgb: shape {rgb.shape} differs from points {points.shape}")
    ids = config.model.object_ids
    if obj_id is None:
        if len(ids) != 1:
            raise ValueError(f"obj_id: the network knows several objects {ids}; say which one")
        obj_id = ids[0]
    oi = object_index([obj_id], ids)
    idx, _ = choose_indices(len(points), config.model.n_points, np.random.default_rng(seed))
    run = eval_apply(config.model, n_iter)
    t0 = time.time()
    out = run(variables, jnp.asarray(points[idx][None]), jnp.asarray(rgb[idx][None]),
              jnp.ones((1, len(idx)), bool), jnp.asarray(oi))
    out = {k: np.asarray(v)[0] for k, v in out.items() if k in ("R", "t", "R1", "t1", "overflow")}
    if out.pop("overflow"):
        from ssconv_jax.core.checks import CapacityOverflowError

        raise CapacityOverflowError("points: this cloud needs more rows than the network's capacities")
    out.update(obj_id=int(obj_id), n_points_in=int(len(points)), time_s=time.time() - t0)
    return out


def trained_equivariance(run_dir, n_samples: int = 16, split: str | None = None, which: str = "best",
                         samples=None):
    """:func:`~ssconv_jax.pipelines.instance_task.pose_equivariance_error` of a trained run on the
    first ``n_samples`` clouds of its test split (or of ``samples``), under the 23
    non-identity grid rotations."""

    net, variables, config = load_instance_model(run_dir, which)
    if samples is None:
        samples = load_split(config.dataset, split or config.test_split, config.model.object_ids,
                             config.mask, progress=False)
    samples = samples[:n_samples]
    rng = np.random.default_rng(0)
    batch = collate([make_example(s, rng, config.model.n_points, 16) for s in samples])
    return pose_equivariance_error(net, variables, batch)


# ----------------------------------------------------------------------------- demo
def run_demo(out_dir="ssconv_demo", preset: str = "cpu", progress: bool = True, overrides=None,
             resume: bool = True) -> dict:
    """Generate the preset's synthetic BOP dataset (if absent), train, evaluate on the held-out
    test split, print the per-object ADD(-S) table. Returns a summary dict (also results.json)."""

    if preset not in PRESETS:
        raise ValueError(f"preset: unknown {preset!r}; choose one of {sorted(PRESETS)}")
    p = PRESETS[preset]
    out_dir = Path(out_dir)
    data_dir = out_dir / "data"
    t0 = time.time()
    synth = dict(p["synth"])
    views = {k: tuple(synth[k]) for k in ("elevation_deg", "inplane_deg") if k in synth}
    if not (data_dir / "models" / "models_info.json").exists() or not (data_dir / "test").exists():
        print(f"generating the synthetic dataset in {data_dir} ...")
        info = generate_bop_dataset(data_dir, synth["n_train"], synth["n_test"], synth["objects"],
                                    seed=0, config=SynthConfig(**views), workers=synth["workers"],
                                    progress=progress)
        print(f"  {info['frames']} in {info['seconds']:.0f} s")
    t_data = time.time() - t0
    run = InstanceRunConfig.from_dict({**p["run"], "dataset": os.fspath(data_dir),
                                       "objects": synth["objects"]})
    run = apply_overrides(run, overrides)
    run_dir = out_dir / "run"
    t1 = time.time()
    trained = train_instance(run, run_dir, resume=resume, progress=progress)
    t_train = time.time() - t1
    t2 = time.time()

    names = {k: v.name for k, v in object_library().items()}
    cfg = trained["summary"]["config"]
    test = load_split(cfg["dataset"], cfg["test_split"], cfg["objects"], cfg["mask"], progress)
    res = evaluate_instance(run_dir, progress=progress, names=names, samples=test)
    t_eval = time.time() - t2
    # 16 clouds = the evaluation batch shape: no recompilation; the test split is read once
    equi = trained_equivariance(run_dir, n_samples=16, samples=test)
    summary = {
        "preset": preset, "mean_accuracy": res.mean_accuracy, "per_object": res.per_object,
        "n_test": len(res.rows), "seconds": {"data": t_data, "train": t_train, "eval": t_eval,
                                              "total": time.time() - t0},
        "throughput": res.throughput, "run_dir": os.fspath(run_dir),
        "equivariance": {k: v for k, v in equi.items() if k != "per_rotation"},
        "train": {k: v for k, v in trained["summary"].items() if k not in ("config",)},
    }
    with open(out_dir / "demo_summary.json", "w") as f:
        json.dump(summary, f, indent=2, default=str)
    return {"summary": summary, "table": res.table, "result": res}
