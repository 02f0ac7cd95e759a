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

import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ssconv_jax.common.config import ConfigError, ConfigMixin
from ssconv_jax.common.inflight import DEFAULT_IN_FLIGHT
from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.readers.nocs import NOCS_SUBSETS
from ssconv_jax.data.readers.nocs_detections import detected_objects
from ssconv_jax.data.readers.nocs_results import write_result_npz
from ssconv_jax.metrics.nocs_map import evaluate_nocs
from ssconv_jax.metrics.pose import rotation_error_deg
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.models.configs import CategoryPoseConfig
from ssconv_jax.pipelines.category_task import (
    LENGTH_UNITS,
    NOCS_LOSSES,
    ORIGINAL_LOSS,
    ROTATION_LOSSES,
    CategoryBatches,
    category_task,
    class_mean_sizes,
    detection_samples,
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
from ssconv_jax.pipelines.sensor_noise import SensorNoise
from ssconv_jax.training.config import TrainConfig

__all__ = ["CategoryLoss", "CategoryRunConfig", "demo_category", "describe_category_eval",
           "evaluate_category", "load_category_model", "train_category"]

RESULTS_FILE = "results.json"
PLOT_FILE = "ap_curves.png"
PREDICTIONS_DIR = "predictions"


@dataclass
class CategoryLoss(ConfigMixin):
    """The loss options where ours departs from the original's (``category_task``'s
    arguments): rotation "sum" (ours) or "mean" (original) over the columns of the per-column
    L2 distance; lengths "grid" (ours: translation and size errors divided by the grid half
    width) or "metre" (original); nocs "l1" (ours) or "l2" (original, the per-point Euclidean
    distance). :meth:`original` gives the original's."""

    rotation: str = "sum"
    lengths: str = "grid"
    nocs: str = "l1"

    def __post_init__(self):
        for name, allowed in (("rotation", ROTATION_LOSSES), ("lengths", LENGTH_UNITS),
                              ("nocs", NOCS_LOSSES)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"CategoryLoss.{name}: expected one of {allowed}, got "
                                  f"{getattr(self, name)!r}")

    @classmethod
    def original(cls) -> CategoryLoss:
        return cls(**ORIGINAL_LOSS)


@dataclass
class CategoryRunConfig(ConfigMixin):
    """A category-level training run (saved in the run folder's ``config.json``).

    dataset: NOCS root; train_split / test_split: NOCS subsets, e.g. "real/train", "real/test".
    objects: NOCS class ids to train (None: every class of the train split). model: the network
    (object ids, per-class size priors and capacities left None are filled from the training
    data). max_points: pixels kept per instance in memory. augment_*: jitter of the observed
    cloud (the original uses none: 0, 0). vote_weight / nocs_weight: loss weights of the
    per-point votes (ours; the original has no vote term: 0) and the NOCS term. loss: the
    loss options that depart from the original's (:class:`CategoryLoss`). sensor_noise:
    training-time depth noise, holes and colour changes of a real sensor
    (:mod:`ssconv_jax.pipelines.sensor_noise`, as the instance runs; ``SensorNoise.off()``, the
    original's, trains on the clouds as read).
    capacity_margin: measured capacities are the largest occupancy times this (>= 1).
    val_fraction: instances held out of the train split to pick the best checkpoint (by
    ``val_10deg5cm``); eval_samples: how many of them are scored at each evaluation.
    train_subsets: a mix of training subsets with sampling weights instead of ``train_split``,
    e.g. ``[[camera/train, 3], [real/train, 1]]`` (each example's subset is drawn with
    probability weight / sum; :class:`~ssconv_jax.pipelines.category_task.CategoryBatches`).
    The original SS-Conv trains on CAMERA train + REAL train by drawing images uniformly from
    the two image lists concatenated (so in proportion to their sizes, about 275k : 4.3k);
    SPD draws CAMERA : REAL = 3 : 1, the weights above.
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
    train_subsets: tuple[tuple[str, float], ...] | None = None
    loss: CategoryLoss = field(default_factory=CategoryLoss)
    sensor_noise: SensorNoise = field(default_factory=SensorNoise)

    def __post_init__(self):
        check_run_fields(self)
        if self.train_subsets is not None:
            names = [n for n, _ in self.train_subsets]
            if not names or len(set(names)) != len(names):
                raise ConfigError(f"CategoryRunConfig.train_subsets: give distinct subsets, got "
                                  f"{names}")
            for n, w in self.train_subsets:
                if n not in NOCS_SUBSETS:
                    raise ConfigError(f"CategoryRunConfig.train_subsets: unknown subset {n!r}; "
                                      f"expected one of {NOCS_SUBSETS}")
                if not (w > 0 and math.isfinite(w)):
                    raise ConfigError(f"CategoryRunConfig.train_subsets: weight of {n} must be "
                                      f"> 0, got {w!r}")

    def subset_weights(self) -> dict:
        """{subset: weight} of the training data (``train_split`` alone: weight 1)."""
        return dict(self.train_subsets) if self.train_subsets else {self.train_split: 1.0}


# ----------------------------------------------------------------------------- training
def _load_samples(config: CategoryRunConfig, progress: bool):
    if config.dataset is None:
        raise ValueError("dataset: no dataset root given (and no samples passed)")
    samples = []
    for subset in config.subset_weights():
        part, _ = load_category_samples(config.dataset, subset, config.objects, config.max_points,
                                        seed=config.train.seed, progress=progress)
        samples += part
    return samples


def _build_model(config: CategoryRunConfig, model: CategoryPoseConfig, samples):
    means = dict(zip(model.object_ids, class_mean_sizes(samples, model.object_ids), strict=True))
    model = fill_size_priors(model, means.__getitem__)  # the class priors come from the data
    return fill_capacities(model, samples, margin=config.capacity_margin)


def _batches(config: CategoryRunConfig, model: CategoryPoseConfig, samples):
    return CategoryBatches(samples, model.object_ids, config.train.batch_size, model.encoder.n_points,
                           seed=config.train.seed,
                           weights=config.subset_weights() if config.train_subsets else None)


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
                         best_metric="val_10deg5cm" if val_samples else None,
                         rotation_loss=config.loss.rotation, length_unit=config.loss.lengths,
                         nocs_loss=config.loss.nocs, noise=config.sensor_noise)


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
                      iou_method: str = "exact", overwrite: bool = False, detections=None,
                      allow_pickle: bool = False, in_flight: int = DEFAULT_IN_FLIGHT) -> dict:
    """Score a trained category run on a NOCS split (default: the run's dataset and test split)
    with the NOCS protocol. Instances: the ground-truth masks and classes with score 1, or with
    ``detections`` (a folder of Mask R-CNN result pickles, ``results_*.pkl``: pickles, so only
    with ``allow_pickle=True``) the detector's masks, classes and scores, as the published
    tables (:mod:`~ssconv_jax.data.readers.nocs_detections`). ``objects``: a subset of the
    trained classes. Writes ``results.json`` (mAP table, per-class AP, the legacy-IoU mAP for
    comparison), ``ap_curves.png`` and ``predictions/results_<split>_<scene>_<frame>.npz`` (per
    image the NOCS result dict, which ``ssconv-jax score`` and other tools re-score) into
    ``out_dir`` (default: :func:`~ssconv_jax.pipelines.driver.eval_folder`); results already
    there are replaced only with ``overwrite`` (else FileExistsError, before anything is
    computed). ``in_flight``: batches predicted at once (1: one after the other). Returns
    {"eval", "legacy", "table", "legacy_table", "summary"}."""
    model, variables, config = load_category_model(run_dir, which)
    want = trained_objects(objects, model.object_ids, run_dir)
    dataset = dataset or config.dataset
    split = split or config.test_split
    if samples is None and dataset is None:
        raise ValueError("dataset: the run has no dataset; give one")
    if detections is not None and samples is not None:
        raise ValueError("detections: give detections or samples, not both")
    out_dir = results_folder(run_dir, dataset, split, (RESULTS_FILE, PLOT_FILE, PREDICTIONS_DIR),
                             out_dir=out_dir, overwrite=overwrite)
    frames, det_info = None, None
    if detections is not None:
        objs, frames, det_info = detected_objects(dataset, split, detections, allow_pickle,
                                                  tuple(sorted(want)), config.max_points)
        samples = detection_samples(objs)
    elif samples is None:
        samples, _ = load_category_samples(dataset, split, tuple(sorted(want)), config.max_points,
                                           progress=progress)
    samples = [s for s in samples if s.obj_id in want]
    if not samples:
        raise ValueError(f"dataset: no test instance of the classes {sorted(want)}")
    pred = make_category_predictor(model, variables, n_iter)
    results, seconds = predict_frames(pred, samples, model.object_ids, model.encoder.n_points, batch_size,
                                      progress=progress, frames=frames, in_flight=in_flight)
    ev = evaluate_nocs(results, iou_method=iou_method)
    legacy = evaluate_nocs(results, iou_method="legacy")
    timed = max(len(samples) - batch_size, 1)
    summary = {"n_images": len(results), "n_instances": len(samples),
               "instances": "detections" if detections is not None else "ground-truth masks",
               "instances_per_second": timed / max(seconds, 1e-9),
               "metrics": ev.to_dict(), "legacy_iou_metrics": legacy.to_dict()}
    if det_info is not None:
        summary["detections"] = {"path": str(detections), **det_info}
    _save_predictions(out_dir / PREDICTIONS_DIR, results, split)
    write_json(out_dir / RESULTS_FILE, summary)
    ev.plot(out_dir / PLOT_FILE)
    return {"eval": ev, "legacy": legacy, "table": ev.table(), "legacy_table": legacy.table(),
            "summary": summary}


def _save_predictions(folder: Path, results, split: str) -> None:
    """Per image ``results_<split>_<scene>_<frame>.npz`` (NOCS's file naming) of the result
    dict; a folder left by an earlier evaluation is replaced whole."""
    if folder.exists():
        shutil.rmtree(folder)
    name = split.split("/")[-1]
    for r in results:
        p = Path(r["image_path"])
        write_result_npz(folder / f"results_{name}_{p.parent.name}_{p.name}.npz",
                         {k: v for k, v in r.items() if k != "n_gt"})


def describe_category_eval(out: dict, title: str) -> str:
    """The printed evaluation: counts and speed, the mAP table, the legacy-IoU table."""
    ev = out["summary"]
    how = ev.get("instances", "ground-truth masks")
    how = "ground-truth masks and classes as detections" if how == "ground-truth masks" else \
        "Mask R-CNN detections: their masks, classes and scores"
    return "\n".join([
        f"\n{title}: {ev['n_instances']} instances in {ev['n_images']} images ({how}), "
        f"{ev['instances_per_second']:.1f} instances/s",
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

