"""Run-level API of category-level tracking (the 6-PACK protocol, see
:mod:`ssconv_jax.pipelines.tracking_task`).

=====================  =======================================================================
``train_tracking``     NOCS dataset -> trained one-stage tracking net (perturbed previous poses)
``evaluate_tracking``  run folder + NOCS videos -> 5deg5cm, IoU25, r_err, t_err, FPS under
                       our protocol and 6-PACK's ``benchmark.py`` side by side
                       (in ``<run>/eval/<dataset>-<split>/``)
``demo_tracking``      synthetic videos (generated if absent) -> train -> track -> table
=====================  =======================================================================
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ssconv_jax.common.config import ConfigMixin
from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.readers.nocs import NocsDataset
from ssconv_jax.data.readers.nocs_results import write_result_npz
from ssconv_jax.metrics.tracking import PROTOCOLS, TrackingEval, protocols_table, tracking_metrics
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.models.configs import CategoryPoseConfig, tracking_config
from ssconv_jax.pipelines.category_task import category_task, make_category_predictor
from ssconv_jax.pipelines.driver import Report, TaskHooks, fit, results_folder
from ssconv_jax.pipelines.driver import demo as run_demo
from ssconv_jax.pipelines.run_config import check_run_fields, restore_run
from ssconv_jax.pipelines.scaffold import fill_capacities, trained_objects
from ssconv_jax.pipelines.tracking_task import (
    TrackingBatches,
    load_tracking_samples,
    track_dataset,
    tracking_example,
)
from ssconv_jax.training.config import TrainConfig

__all__ = ["EVAL_PROTOCOLS", "TrackingRunConfig", "demo_tracking", "describe_tracking_eval",
           "evaluate_tracking", "load_tracking_model", "score_tracks", "tracking_table",
           "train_tracking"]

RESULTS_FILE = "tracking_results.json"
SEQUENCES_DIR = "sequences"
#: what ``evaluate_tracking(protocol=...)`` takes: one of the metric protocols, or both
EVAL_PROTOCOLS = ("both", *PROTOCOLS)


@dataclass
class TrackingRunConfig(ConfigMixin):
    """A tracking training run. The model is a one-stage CategoryPoseNet on clouds normalised by
    the previous box (:func:`~ssconv_jax.models.configs.tracking_config`).

    dataset, train_split / test_split, objects (NOCS class ids): as for the category run.
    perturb_*: how far the simulated previous estimate is from the truth in training (angle up
    to perturb_rot_deg about a random axis, +-perturb_trans_m per axis, per-axis size factor
    exp(+-perturb_size_log)). enlarge: crop cube side / longest box side (6-PACK: 1.3).
    init_noise_m: uniform noise per axis on the first frame's translation (6-PACK: 0.02).
    track_batch: rows of the network call per frame (the most objects a frame can hold).
    """

    dataset: str | None = None
    train_split: str = "real/train"
    test_split: str = "real/test"
    objects: tuple[int, ...] | None = None
    model: CategoryPoseConfig = field(default_factory=tracking_config)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(out_dir=None))
    perturb_rot_deg: float = 15.0
    perturb_trans_m: float = 0.03
    perturb_size_log: float = 0.15
    enlarge: float = 1.3
    init_noise_m: float = 0.02
    vote_weight: float = 1.0
    capacity_margin: float = 1.25
    track_batch: int = 8

    def __post_init__(self):
        check_run_fields(self)


# ----------------------------------------------------------------------------- training
def _load_samples(config: TrackingRunConfig, progress: bool):
    if config.dataset is None:
        raise ValueError("dataset: no dataset root given (and no samples passed)")
    return load_tracking_samples(config.dataset, config.train_split, seed=config.train.seed,
                                 progress=progress)


def _example(config: TrackingRunConfig, model, sample, rng) -> dict:
    return tracking_example(sample, rng, model.encoder.n_points, config.perturb_rot_deg,
                            config.perturb_trans_m, config.perturb_size_log, config.enlarge)


@dataclass
class _Crop:
    points: np.ndarray
    obj_id: int


def _build_model(config: TrackingRunConfig, model: CategoryPoseConfig, samples):
    # the network sees crops around perturbed estimates: measure the capacities on such crops
    rng = np.random.default_rng(np.random.SeedSequence([config.train.seed, 3]))
    pick = rng.choice(len(samples), min(len(samples), 300), replace=False)
    crops = [_Crop(_example(config, model, samples[int(i)], rng)["points"], samples[int(i)].obj_id)
             for i in pick]
    return fill_capacities(model, crops, margin=config.capacity_margin)


def _batches(config: TrackingRunConfig, model: CategoryPoseConfig, samples):
    return TrackingBatches(samples, model.object_ids, config.train.batch_size, model.encoder.n_points,
                           config.train.seed, config.perturb_rot_deg, config.perturb_trans_m,
                           config.perturb_size_log, config.enlarge)


def _task(config: TrackingRunConfig, val_samples):
    return category_task(CategoryPoseNet(config.model), 0.0, 0.0, config.vote_weight,
                         nocs_weight=0.0, relative=True)


HOOKS = TaskHooks("tracking", TrackingRunConfig, _load_samples, _build_model, _batches, _task)


def train_tracking(config: TrackingRunConfig, out_dir, *, resume: bool = True, progress: bool = True,
                   stop_after: int | None = None, samples=None) -> dict:
    """Train the one-stage tracking net on perturbed previous estimates into the run folder
    ``out_dir`` (:func:`ssconv_jax.pipelines.driver.fit`); ``samples``: TrackingSample list
    instead of reading the dataset. Returns {"state", "summary"}."""
    return fit(HOOKS, config, out_dir, resume=resume, progress=progress, stop_after=stop_after,
               samples=samples)


def load_tracking_model(run_dir, which: str = "latest"):
    """(CategoryPoseConfig, variables, TrackingRunConfig) of a tracking run folder."""
    meta, variables = restore_run(run_dir, "tracking", which)
    config = TrackingRunConfig.from_dict(meta["run"])
    return config.model, variables, config


# ----------------------------------------------------------------------------- evaluation
def score_tracks(tracks, protocol: str = "both") -> dict[str, TrackingEval]:
    """The tracks scored under ``protocol`` (:data:`EVAL_PROTOCOLS`): {protocol name:
    :class:`~ssconv_jax.metrics.tracking.TrackingEval`}, "exact" first when both."""
    if protocol not in EVAL_PROTOCOLS:
        raise ValueError(f"protocol: expected one of {EVAL_PROTOCOLS}, got {protocol!r}")
    names = PROTOCOLS if protocol == "both" else (protocol,)
    return {name: tracking_metrics(tracks, protocol=name) for name in names}


def tracking_table(evals: dict[str, TrackingEval]) -> str:
    """The printed table of :func:`score_tracks`: one protocol's table, or the protocols side by
    side (the frame counts are the first protocol's; 6pack also scores each first frame)."""
    if len(evals) == 1:
        (name, ev), = evals.items()
        return f"protocol {name}:\n{ev.table()}"
    return (protocols_table(evals) + "\n(exact: ours, inclusive thresholds, predicted box; 6pack: "
            "6-PACK benchmark.py, legacy IoU with the ground-truth box for both, strict <, mug "
            "never symmetric, first frames scored)")


def evaluate_tracking(run_dir, *, dataset=None, split: str | None = None, objects=None,
                      out_dir=None, progress: bool = True, which: str = "latest",
                      seed: int = 0, overwrite: bool = False, protocol: str = "both") -> dict:
    """Track every object of every video of a NOCS split (6-PACK protocol: the first frame's
    ground truth plus +-init_noise_m) and score the tracks of the trained classes (or of
    ``objects``) under ``protocol`` ("exact": ours, "6pack": 6-PACK's benchmark.py, "both":
    side by side; :mod:`ssconv_jax.metrics.tracking`). Writes ``tracking_results.json`` (its
    "metrics": {protocol: metrics}) and ``sequences/<scene>_inst<id>.npz`` (each track's poses,
    which ``ssconv-jax score`` re-scores under either protocol) into ``out_dir`` (default:
    :func:`~ssconv_jax.pipelines.driver.eval_folder`; results already there are replaced only
    with ``overwrite``, else FileExistsError before anything is computed); returns {"metrics":
    {protocol: TrackingEval}, "table", "summary"}.
    ``which`` defaults to "latest": a tracking run has no validation to pick a best one."""
    if protocol not in EVAL_PROTOCOLS:  # before the tracking, not after it
        raise ValueError(f"protocol: expected one of {EVAL_PROTOCOLS}, got {protocol!r}")
    model, variables, config = load_tracking_model(run_dir, which)
    want = trained_objects(objects, model.object_ids, run_dir)
    dataset = dataset or config.dataset
    split = split or config.test_split
    if dataset is None:
        raise ValueError("dataset: the run has no dataset; give one")
    out_dir = results_folder(run_dir, dataset, split, (RESULTS_FILE, SEQUENCES_DIR),
                             out_dir=out_dir, overwrite=overwrite)
    ds = NocsDataset(dataset, split)
    pred = make_category_predictor(model, variables)
    res = track_dataset(pred, ds, model.object_ids, model.encoder.n_points, config.track_batch, seed=seed,
                        progress=progress, init_noise_m=config.init_noise_m, enlarge=config.enlarge)
    tracks = [t for t in res["tracks"] if t["class_id"] in want]
    evals = score_tracks(tracks, protocol)
    summary = {"fps": res["fps"], "objects_per_second": res["objects_per_second"],
               "frames": res["frames"], "tracks": len(tracks),
               "metrics": {name: ev.to_dict() for name, ev in evals.items()}}
    _save_sequences(out_dir / SEQUENCES_DIR, tracks)
    write_json(out_dir / RESULTS_FILE, summary)
    return {"metrics": evals, "table": tracking_table(evals), "summary": summary}


def _save_sequences(folder: Path, tracks) -> None:
    """One ``.npz`` per track (:mod:`~ssconv_jax.data.readers.nocs_results`' tracking keys); a
    folder of an earlier evaluation is replaced whole."""
    if folder.exists():
        shutil.rmtree(folder)
    for t in tracks:
        init = t.get("init") or {}
        write_result_npz(folder / f"{t['scene']}_inst{int(t['inst_id'])}.npz", {
            "class_id": np.asarray(t["class_id"]), "pred_RTs": t["pred_RTs"],
            "pred_scales": t["pred_scales"], "gt_RTs": t["gt_RTs"], "gt_scales": t["gt_scales"],
            "handle_visible": t["handle_visible"], "init_pred_RT": init.get("pred_RT"),
            "init_gt_RT": init.get("gt_RT"), "init_gt_scales": init.get("gt_scales")})


def describe_tracking_eval(out: dict, title: str) -> str:
    """The printed evaluation: track count, the tracking table, the speed."""
    s = out["summary"]
    return "\n".join([
        f"\n{title}: {s['tracks']} tracks over {s['frames']} timed frames", out["table"],
        f"speed: {s['fps']:.1f} frames/s ({s['objects_per_second']:.1f} objects/s; crop + "
        "network + compose, all objects of a frame in one batch, first call excluded)"])


# ----------------------------------------------------------------------------- demo
def _demo_evaluate(run_dir, test_root, progress: bool) -> Report:
    out = evaluate_tracking(run_dir, dataset=test_root, progress=progress, overwrite=True)  # its own
    return Report(describe_tracking_eval(out, "held-out synthetic videos (unseen shapes, 6-PACK "
                                              "tracking; our and 6-PACK's metrics)"),
                  {"evaluation": out["summary"]}, out)


def demo_tracking(out_dir, config, *, progress: bool = True, overrides=None,
                  resume: bool = True) -> Report:
    """The tracking demo of a :class:`~ssconv_jax.pipelines.driver.DemoConfig` (preset:
    :func:`ssconv_jax.pipelines.presets.tracking_cpu`): synthetic NOCS videos (generated if
    absent) -> train the tracking net -> track the held-out test videos from their first frame
    (+-2 cm noise) -> the tracking table and FPS. Writes ``demo_summary.json``."""
    return run_demo(config, out_dir, train=train_tracking, evaluate=_demo_evaluate,
                    progress=progress, overrides=overrides, resume=resume)
