"""Run-level API of category-level pose + size.

=====================  =======================================================================
``train_category``     NOCS dataset -> trained CategoryPoseNet run folder
``evaluate_category``  run folder + NOCS split -> per-class AP / mAP table (IoU, n deg m cm),
                       in ``<run>/eval/<dataset>-<split>/``
``demo_category``      synthetic data (generated if absent) -> train -> table
=====================  =======================================================================

The objects of this task are the NOCS classes (``objects`` are NOCS class ids).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ssconv_jax.common.config import ConfigMixin
from ssconv_jax.common.jsonio import write_json
from ssconv_jax.metrics.nocs_map import evaluate_nocs
from ssconv_jax.metrics.pose import rotation_error_deg
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.models.configs import CategoryPoseConfig
from ssconv_jax.pipelines.category_task import (
    CategoryBatches,
    category_task,
    class_mean_sizes,
    load_category_samples,
    make_category_example,
    make_category_predictor,
    predict_frames,
)
from ssconv_jax.pipelines.driver import Report, TaskHooks, fit, results_folder
from ssconv_jax.pipelines.driver import demo as run_demo
from ssconv_jax.pipelines.run_config import check_run_fields, restore_run
from ssconv_jax.pipelines.scaffold import (
    collate_examples,
    fill_capacities,
    fill_size_priors,
    trained_objects,
)
from ssconv_jax.training.config import TrainConfig

__all__ = ["CategoryRunConfig", "demo_category", "describe_category_eval", "evaluate_category",
           "load_category_model", "train_category"]

RESULTS_FILE = "results.json"
PLOT_FILE = "ap_curves.png"


@dataclass
class CategoryRunConfig(ConfigMixin):
    """A category-level training run (saved in the run folder's ``config.json``).

    dataset: NOCS root; train_split / test_split: NOCS subsets, e.g. "real/train", "real/test".
    objects: NOCS class ids to train (None: every class of the train split). model: the network
    (object ids, per-class size priors and capacities left None are filled from the training
    data). max_points: pixels kept per instance in memory. augment_*: jitter of the observed
    cloud. vote_weight / nocs_weight: loss weights of the per-point votes and the NOCS term.
    capacity_margin: measured capacities are the largest occupancy times this (>= 1).
    val_fraction: instances held out of the train split to pick the best checkpoint (by
    ``val_10deg5cm``); eval_samples: how many of them are scored at each evaluation.
    """

    dataset: str | None = None
    train_split: str = "real/train"
    test_split: str = "real/test"
    objects: tuple[int, ...] | None = None
    model: CategoryPoseConfig = field(default_factory=CategoryPoseConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(out_dir=None))
    max_points: int = 2048
    augment_rot_deg: float = 5.0
    augment_trans_m: float = 0.02
    vote_weight: float = 1.0
    nocs_weight: float = 1.0
    capacity_margin: float = 1.25
    val_fraction: float = 0.1
    eval_samples: int = 128

    def __post_init__(self):
        check_run_fields(self)


# ----------------------------------------------------------------------------- training
def _load_samples(config: CategoryRunConfig, progress: bool):
    if config.dataset is None:
        raise ValueError("dataset: no dataset root given (and no samples passed)")
    samples, _ = load_category_samples(config.dataset, config.train_split, config.objects,
                                       config.max_points, seed=config.train.seed, progress=progress)
    return samples


def _build_model(config: CategoryRunConfig, model: CategoryPoseConfig, samples):
    means = dict(zip(model.object_ids, class_mean_sizes(samples, model.object_ids), strict=True))
    model = fill_size_priors(model, means.__getitem__)  # the class priors come from the data
    return fill_capacities(model, samples, margin=config.capacity_margin)


def _batches(config: CategoryRunConfig, model: CategoryPoseConfig, samples):
    return CategoryBatches(samples, model.object_ids, config.train.batch_size, model.encoder.n_points,
                           seed=config.train.seed)


def _task(config: CategoryRunConfig, val_samples):
    model = config.model
    evaluate = None
    if val_samples:
        val_eval = val_samples[: config.eval_samples]
        bs = min(16, len(val_eval))

        def evaluate(state):
            pred = make_category_predictor(model, {"params": state.params,
                                                   "batch_stats": state.batch_stats})
            rng = np.random.default_rng(0)
            r_err, t_err, s_err = [], [], []
            for i in range(0, len(val_eval) - bs + 1, bs):
                chunk = val_eval[i:i + bs]
                out = pred(collate_examples([make_category_example(s, rng, model.encoder.n_points)
                                             for s in chunk], model.object_ids))
                r_err += list(rotation_error_deg(out["R"], np.stack([s.R for s in chunk]),
                                                 np.asarray([s.symmetric for s in chunk])))
                t_err += list(np.linalg.norm(out["t"] - np.stack([s.t for s in chunk]), axis=-1))
                s_err += list(np.linalg.norm(out["s"] - np.stack([s.size for s in chunk]), axis=-1))
            r_err, t_err = np.asarray(r_err), np.asarray(t_err)
            return {"val_10deg5cm": float(np.mean((r_err <= 10) & (t_err <= 0.05))),
                    "val_rot_deg": float(np.median(r_err)),
                    "val_trans_mm": float(1000 * np.median(t_err)),
                    "val_size_mm": float(1000 * np.median(s_err))}

    return category_task(CategoryPoseNet(model), config.augment_rot_deg, config.augment_trans_m,
                         config.vote_weight, config.nocs_weight, evaluate=evaluate,
                         best_metric="val_10deg5cm" if val_samples else None)


HOOKS = TaskHooks("category", CategoryRunConfig, _load_samples, _build_model, _batches, _task)


def train_category(config: CategoryRunConfig, out_dir, *, resume: bool = True, progress: bool = True,
                   stop_after: int | None = None, samples=None) -> dict:
    """Train a CategoryPoseNet into the run folder ``out_dir`` (:func:`ssconv_jax.pipelines.driver.fit`);
    ``samples``: CategorySample list instead of reading the dataset. Returns {"state", "summary"}."""
    return fit(HOOKS, config, out_dir, resume=resume, progress=progress, stop_after=stop_after,
               samples=samples)


def load_category_model(run_dir, which: str = "best"):
    """(CategoryPoseConfig, variables, CategoryRunConfig) of a category run folder."""
    meta, variables = restore_run(run_dir, "category", which)
    config = CategoryRunConfig.from_dict(meta["run"])
    return config.model, variables, config


# ----------------------------------------------------------------------------- evaluation
def evaluate_category(run_dir, *, dataset=None, split: str | None = None, objects=None,
                      out_dir=None, progress: bool = True, which: str = "best",
                      n_iter: int | None = None, batch_size: int = 16, samples=None,
                      iou_method: str = "exact", overwrite: bool = False) -> dict:
    """Score a trained category run on a NOCS split (default: the run's dataset and test split)
    with the NOCS protocol (ground-truth masks and classes as the detections; ``objects``: a
    subset of the trained classes). Writes ``results.json`` (mAP table, per-class AP, the
    legacy-IoU mAP for comparison) and ``ap_curves.png`` into ``out_dir`` (default:
    :func:`~ssconv_jax.pipelines.driver.eval_folder`); results already there are replaced only
    with ``overwrite`` (else FileExistsError, before anything is computed). Returns {"eval",
    "legacy", "table", "legacy_table", "summary"}."""
    model, variables, config = load_category_model(run_dir, which)
    want = trained_objects(objects, model.object_ids, run_dir)
    dataset = dataset or config.dataset
    split = split or config.test_split
    if samples is None and dataset is None:
        raise ValueError("dataset: the run has no dataset; give one")
    out_dir = results_folder(run_dir, dataset, split, (RESULTS_FILE, PLOT_FILE), out_dir=out_dir,
                             overwrite=overwrite)
    if samples is None:
        samples, _ = load_category_samples(dataset, split, tuple(sorted(want)), config.max_points,
                                           progress=progress)
    samples = [s for s in samples if s.obj_id in want]
    if not samples:
        raise ValueError(f"dataset: no test instance of the classes {sorted(want)}")
    pred = make_category_predictor(model, variables, n_iter)
    results, seconds = predict_frames(pred, samples, model.object_ids, model.encoder.n_points, batch_size,
                                      progress=progress)
    ev = evaluate_nocs(results, iou_method=iou_method)
    legacy = evaluate_nocs(results, iou_method="legacy")
    timed = max(len(samples) - batch_size, 1)
    summary = {"n_images": len(results), "n_instances": len(samples),
               "instances_per_second": timed / max(seconds, 1e-9),
               "metrics": ev.to_dict(), "legacy_iou_metrics": legacy.to_dict()}
    write_json(out_dir / RESULTS_FILE, summary)
    ev.plot(out_dir / PLOT_FILE)
    return {"eval": ev, "legacy": legacy, "table": ev.table(), "legacy_table": legacy.table(),
            "summary": summary}


def describe_category_eval(out: dict, title: str) -> str:
    """The printed evaluation: counts and speed, the mAP table, the legacy-IoU table."""
    ev = out["summary"]
    return "\n".join([
        f"\n{title}: {ev['n_instances']} instances in {ev['n_images']} images (ground-truth "
        f"masks and classes as detections), {ev['instances_per_second']:.1f} instances/s",
        "mAP (%), exact oriented-box 3D IoU:", out["table"],
        "\nthe same predictions with the legacy NOCS IoU (its axis bug; for comparison with "
        "published tables only):", out["legacy_table"]])


# ----------------------------------------------------------------------------- demo
def _demo_evaluate(run_dir, test_root, progress: bool) -> Report:
    out = evaluate_category(run_dir, dataset=test_root, progress=progress, overwrite=True)  # its own
    return Report(describe_category_eval(out, "held-out synthetic scenes (unseen shapes)"),
                  {"evaluation": out["summary"]}, out)


def demo_category(out_dir, config, *, progress: bool = True, overrides=None,
                  resume: bool = True) -> Report:
    """The category demo of a :class:`~ssconv_jax.pipelines.driver.DemoConfig` (preset:
    :func:`ssconv_jax.pipelines.presets.category_cpu`): synthetic NOCS scenes (generated if
    absent) -> train a CategoryPoseNet -> the mAP table on the held-out test scenes (unseen
    shapes). Writes ``demo_summary.json``."""
    return run_demo(config, out_dir, train=train_category, evaluate=_demo_evaluate,
                    progress=progress, overrides=overrides, resume=resume)

