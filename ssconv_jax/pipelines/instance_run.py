"""Run-level API of instance-level pose: the run config, training, loading, evaluation, prediction.

=====================  =======================================================================
``train_instance``     BOP dataset -> trained run folder (checkpoints, log, plot, config)
``evaluate_instance``  run folder + any BOP dataset -> per-object ADD(-S) table, JSON, BOP CSV
                       (``<method>_<dataset>-<split>.csv``, in ``<run>/eval/<dataset>-<split>/``)
``predict_instance``   run folder + one cloud -> pose
``demo_instance``      synthetic data (generated if absent) -> train -> evaluate
=====================  =======================================================================

The steps shared with the other tasks (resume, split, capacities, the trainer call, the demo
flow) are :mod:`ssconv_jax.pipelines.driver` and :mod:`ssconv_jax.pipelines.scaffold`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from ssconv_jax.common.config import ConfigMixin
from ssconv_jax.common.inflight import DEFAULT_IN_FLIGHT
from ssconv_jax.data.batching import choose_indices, collate, make_example
from ssconv_jax.data.readers.layout import LAYOUTS, MASK_SOURCES, open_object_dataset, resolve_layout
from ssconv_jax.data.readers.linemod_meta import LINEMOD_NAMES
from ssconv_jax.data.sample import EmptySampleError, check_choice
from ssconv_jax.metrics.instance_eval import bop_csv_name, evaluate_predictor
from ssconv_jax.models.configs import InstancePoseConfig
from ssconv_jax.models.instance import InstancePoseNet
from ssconv_jax.pipelines.batch_predict import MAX_DROPPED_FRACTION
from ssconv_jax.pipelines.driver import Report, TaskHooks, fit, results_folder
from ssconv_jax.pipelines.driver import demo as run_demo
from ssconv_jax.pipelines.instance_task import (
    MODEL_KEYS,
    InstanceBatches,
    dataset_object_names,
    instance_apply,
    instance_task,
    make_predictor,
    pose_equivariance_error,
)
from ssconv_jax.pipelines.pose_refine import IcpRefine
from ssconv_jax.pipelines.pose_views import ViewConsensus
from ssconv_jax.pipelines.run_config import check_run_fields, restore_run
from ssconv_jax.pipelines.scaffold import checked_predictor, fill_capacities, object_index, trained_objects
from ssconv_jax.pipelines.sensor_noise import SensorNoise
from ssconv_jax.training.config import TrainConfig
from ssconv_jax.training.run_files import load_run_config

__all__ = ["BOP_METHOD", "MAX_DROPPED_FRACTION", "InstanceRunConfig", "demo_instance",
           "describe_instance_eval", "evaluate_instance", "layout_object_names",
           "load_instance_model", "load_split",
           "predict_instance", "train_instance", "trained_equivariance"]

RESULTS_FILE = "results.json"
#: the method name of the BOP results file (``ssconvjax_<dataset>-<split>.csv``)
BOP_METHOD = "ssconvjax"


@dataclass
class InstanceRunConfig(ConfigMixin):
    """Everything a training run needs (saved in the run folder's ``config.json``).

    Attributes:
        dataset: dataset root (BOP, or DenseFusion's ``Linemod_preprocessed``).
        layout: "auto" (detected from the root's files), "bop" or "densefusion"
            (:mod:`ssconv_jax.data.readers.layout`).
        train_split / test_split: split folder names (DenseFusion: "train" / "test", the frames of
            ``train.txt`` / ``test.txt``).
        objects: object ids to train on (None: every annotated object of the train split; for
            DenseFusion the 13-object protocol's folders present).
        mask: BOP: "visib" or "full" (which BOP mask segments the cloud).
        test_mask: DenseFusion: the masks of the test split, "gt" (data/XX/mask) or "segnet"
            (segnet_results/, the paper's protocol); training always reads the gt masks.
        model: the network (object_ids are filled from ``objects``; capacities left None
            are measured on the training clouds with ``capacity_margin``).
        train: optimiser and loop settings (the schedule is in steps; ``decay_steps`` 0 = constant).
        n_model_points: model points of the ADD(-S) loss.
        augment_rot_deg, augment_trans_m: jitter of the observed cloud (paper: 5 deg, 2 cm);
            augment_so3: rotate uniformly instead (for the MLP head, which must learn every
            orientation; the equivariant head does not need it).
        sensor_noise: training-time depth noise, holes and colour changes of a real sensor
            (:mod:`ssconv_jax.pipelines.sensor_noise`; ``SensorNoise.off()`` to train on the
            clouds as read).
        vote_weight: weight of the per-point auxiliary vote loss (0 = the paper's loss only).
        capacity_margin: measured capacities are the largest occupancy times this (>= 1).
        val_fraction: held out of the train split to select the best checkpoint (in [0, 1)).
        eval_samples: validation samples scored at each evaluation (at most).
        refine: test-time ICP of the network's poses against the object model
            (:class:`~ssconv_jax.pipelines.pose_refine.IcpRefine`; None: the network's poses
            as they are, the paper's protocol). Training and the validation that picks the best
            checkpoint never use it.
        views: test-time view consensus (:class:`~ssconv_jax.pipelines.pose_views.ViewConsensus`:
            the network on turned copies of each cloud, the medoid pose kept; before ``refine``;
            None: one pass on the cloud as observed, the paper's protocol). Training and
            validation never use it.
    """

    dataset: str | None = None
    layout: str = "auto"
    train_split: str = "train"
    test_split: str = "test"
    objects: tuple[int, ...] | None = None
    mask: str = "visib"
    test_mask: str = "gt"
    model: InstancePoseConfig = field(default_factory=InstancePoseConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(out_dir=None))
    n_model_points: int = 256
    augment_rot_deg: float = 5.0
    augment_trans_m: float = 0.02
    augment_so3: bool = False
    sensor_noise: SensorNoise = field(default_factory=SensorNoise)
    vote_weight: float = 1.0
    capacity_margin: float = 1.25
    val_fraction: float = 0.1
    eval_samples: int = 128
    refine: IcpRefine | None = None
    views: ViewConsensus | None = None

    def __post_init__(self):
        check_run_fields(self)
        if self.mask not in ("visib", "full"):
            raise ValueError(f"InstanceRunConfig.mask: expected 'visib' or 'full', got {self.mask!r}")
        if self.layout not in ("auto", *LAYOUTS):
            raise ValueError(f"InstanceRunConfig.layout: expected 'auto', 'bop' or 'densefusion', "
                             f"got {self.layout!r}")
        if self.test_mask not in MASK_SOURCES:
            raise ValueError(f"InstanceRunConfig.test_mask: expected 'gt' or 'segnet', got "
                             f"{self.test_mask!r}")


# ----------------------------------------------------------------------------- data
def load_split(root, split: str, objects=None, mask: str = "visib", progress: bool = True,
               layout: str = "auto", mask_source: str = "gt"):
    """All samples (ObjectSample) of one split (objects filtered), read into memory; the
    dataset's ``layout`` and masks as in :func:`~ssconv_jax.data.readers.layout.open_object_dataset`
    (``mask``: BOP's, ``mask_source``: DenseFusion's). Samples whose mask selects no valid
    depth are left out (and counted in a printed line)."""
    ds, _ = open_object_dataset(root, split, layout, objects, mask=mask, mask_source=mask_source)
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


# ----------------------------------------------------------------------------- training
def _load_samples(config: InstanceRunConfig, progress: bool):
    if config.dataset is None:
        raise ValueError("dataset: no dataset root given (and no samples passed)")
    layout = resolve_layout(config.dataset, config.layout)
    if layout == "bop" and config.test_mask != "gt":  # refused before anything is built
        raise ValueError(f"test_mask (--mask): {config.test_mask!r} applies to DenseFusion's "
                         f"Linemod_preprocessed layout; {config.dataset} is a BOP dataset")
    # training reads the annotated masks whatever test_mask says (DenseFusion's protocol)
    return load_split(config.dataset, config.train_split, config.objects, config.mask, progress,
                      layout=layout)


def _build_model(config: InstanceRunConfig, model: InstancePoseConfig, samples):
    return fill_capacities(model, samples, margin=config.capacity_margin)


def _batches(config: InstanceRunConfig, model: InstancePoseConfig, samples):
    return InstanceBatches(samples, model.object_ids, config.train.batch_size, model.encoder.n_points,
                           config.n_model_points, seed=config.train.seed)


def _task(config: InstanceRunConfig, val_samples):
    net = InstancePoseNet(config.model)
    evaluate = None
    if val_samples:
        val_eval = val_samples[: config.eval_samples]

        def evaluate(state):
            pred = make_predictor(net, {"params": state.params, "batch_stats": state.batch_stats})
            res = evaluate_predictor(pred, val_eval, batch_size=min(16, len(val_eval)),
                                     n_points=config.model.encoder.n_points, progress=False,
                                     names={}, in_flight=DEFAULT_IN_FLIGHT)
            return {"val_accuracy": res.mean_accuracy,
                    "val_rot_deg": float(np.median(res.column("r_err_deg"))),
                    "val_trans_mm": float(1000 * np.median(res.column("t_err_m")))}

    return instance_task(net, config.augment_rot_deg, config.augment_trans_m, config.augment_so3,
                         config.vote_weight, evaluate=evaluate, noise=config.sensor_noise,
                         best_metric="val_accuracy" if val_samples else None)


HOOKS = TaskHooks("instance", InstanceRunConfig, _load_samples, _build_model, _batches, _task)


def train_instance(config: InstanceRunConfig, out_dir, *, resume: bool = True, progress: bool = True,
                   stop_after: int | None = None, samples=None) -> dict:
    """Train an InstancePoseNet into the run folder ``out_dir`` (:func:`ssconv_jax.pipelines.driver.fit`):
    checkpoints/, best/, log.jsonl, training.png and config.json, whose ``meta["run"]`` is the
    resolved config (measured capacities and object ids included, so ``load_instance_model``
    rebuilds the identical network). ``samples``: ObjectSample list instead of ``config.dataset``.
    Returns {"state", "summary"}."""
    return fit(HOOKS, config, out_dir, resume=resume, progress=progress, stop_after=stop_after,
               samples=samples)


def load_instance_model(run_dir, which: str = "best"):
    """(net, variables, InstanceRunConfig) of a run folder; ``which`` = "best" (falls back to
    the latest checkpoint when the run has no best/) or "latest"."""
    meta, variables = restore_run(run_dir, "instance", which)
    config = InstanceRunConfig.from_dict(meta["run"])
    return InstancePoseNet(config.model), variables, config


# ----------------------------------------------------------------------------- evaluation
def evaluate_instance(run_dir, *, dataset=None, split: str | None = None, objects=None,
                      out_dir=None, progress: bool = True, which: str = "best",
                      n_iter: int | None = None, batch_size: int = 16, samples=None, names=None,
                      overwrite: bool = False, lost: str = "exclude", method: str = BOP_METHOD,
                      layout: str | None = None, test_mask: str | None = None,
                      refine: bool | None = None, views: bool | None = None,
                      in_flight: int = DEFAULT_IN_FLIGHT):
    """Score a trained run on a split (default: the run's dataset and test split).

    Writes ``results.json`` (summary + per-sample rows) and the BOP results CSV
    ``<method>_<dataset>-<split>.csv`` (:func:`~ssconv_jax.metrics.instance_eval.bop_csv_name`;
    its path is in ``results.json``'s ``config.bop_csv``) into ``out_dir`` (default:
    :func:`~ssconv_jax.pipelines.driver.eval_folder`, one folder per dataset and split);
    results already there are replaced only with ``overwrite`` (else FileExistsError, before
    anything is computed). Object names come from the dataset (:func:`dataset_object_names`)
    unless ``names`` maps ids to names. ``samples`` are scored instead of reading the split.

    ``lost``: samples whose mask selects no valid depth are rows with ``predicted`` False and
    counted in ``n_lost``; "exclude" (default, the DenseFusion / SS-Conv protocol) leaves them
    out of the accuracy, "fail" (BOP) counts them as wrong. They are never in the CSV (a
    missing line is what BOP counts as wrong). Returns the EvalResult.

    ``layout``: the dataset's layout (default: the run's for its own dataset, else "auto":
    detected). ``test_mask``: DenseFusion only, "gt" or "segnet" (default: the run's
    ``test_mask``); segnet results go to a folder of their own (``<dataset>-<split>-segnet``).
    A DenseFusion dataset's objects get the LineMOD names.

    ``refine``: refine the network's poses by ICP (the run's ``refine`` setting, or the default
    :class:`~ssconv_jax.pipelines.pose_refine.IcpRefine` if the run has none); False: the
    network's poses as they are; None (default): as the run's config says. ``views`` likewise
    for the test-time view consensus (:func:`run_views`). ``in_flight``: batches predicted at
    once (:func:`~ssconv_jax.metrics.instance_eval.evaluate_predictor`; 1: one after the other).
    """
    check_choice("lost", lost, ("exclude", "fail"))
    if layout is not None:
        check_choice("layout", layout, ("auto", *LAYOUTS))
    if test_mask is not None:
        check_choice("test_mask", test_mask, MASK_SOURCES)
    net, variables, config = load_instance_model(run_dir, which)
    known = set(config.model.object_ids)
    dataset = dataset or config.dataset
    split = split or config.test_split
    want = trained_objects(objects, known, run_dir)
    if samples is None and dataset is None:
        raise ValueError("dataset: the run has no dataset; give one")
    csv_name = bop_csv_name(method, dataset if dataset is not None else "samples", split)
    found = None  # the dataset's layout, when it is read from disk
    if samples is None:
        if layout is None:  # the run's own dataset keeps the run's layout; another is detected
            layout = config.layout if dataset == config.dataset else "auto"
        found = resolve_layout(dataset, layout)
        if found == "bop" and test_mask not in (None, "gt"):
            raise ValueError(f"test_mask (--mask): {test_mask!r} applies to DenseFusion's "
                             f"Linemod_preprocessed layout; {dataset} is a BOP dataset")
    mask_source = (test_mask or config.test_mask) if found == "densefusion" else "gt"
    label = split if mask_source == "gt" else f"{split}-{mask_source}"
    out_dir = results_folder(run_dir, dataset, label, (RESULTS_FILE, csv_name),
                             out_dir=out_dir, overwrite=overwrite)
    counts = None
    if samples is None:
        # the reader itself, not load_split: lost samples must reach evaluate_predictor to be
        # counted (load_split drops them)
        samples, _ = open_object_dataset(dataset, split, found, want, mask=config.mask,
                                         mask_source=mask_source)
        counts = dict(samples.counts)
    if names is None:
        names = layout_object_names(dataset, found) if dataset is not None else {}
    icp, consensus = run_refinement(config, refine), run_views(config, views)
    pred = make_predictor(net, variables, n_iter=n_iter, refine=icp, views=consensus)
    res = evaluate_predictor(pred, samples, batch_size=batch_size, n_points=config.model.encoder.n_points,
                             progress=progress, names={int(o): names.get(int(o), str(o)) for o in known},
                             on_empty=lost, in_flight=in_flight, **_model_draw(icp))
    res.config.update(refine=icp.to_dict() if icp else None,
                      views=consensus.to_dict() if consensus else None, bop_csv=str(out_dir / csv_name),
                      dataset_counts=counts, layout=found,
                      masks=mask_source if found == "densefusion" else None)
    res.to_json(out_dir / RESULTS_FILE)
    res.write_bop_csv(out_dir / csv_name)
    return res


def _model_draw(icp: IcpRefine | None) -> dict:
    """evaluate_predictor's ``n_model_points`` for an evaluation with ``icp``: ICP matches
    against the batch's model points; otherwise its default. The batches draw each cloud's
    points and then its model points from one generator, so scores meant for the same clouds
    must draw the same number of model points."""
    return {"n_model_points": icp.model_points} if icp else {}


def _switched(saved, on: bool | None, default):
    """A test-time step as a call asks for it: ``on`` None = the run's ``saved`` setting,
    False = off (None), True = the saved setting or ``default()``."""
    if on is None:
        return saved
    return (saved or default()) if on else None


def run_refinement(config: InstanceRunConfig, refine: bool | None) -> IcpRefine | None:
    """The refinement an evaluation applies: ``refine`` None = the run's own setting, False =
    none, True = the run's setting or the default :class:`IcpRefine`."""
    return _switched(config.refine, refine, IcpRefine)


def run_views(config: InstanceRunConfig, views: bool | None) -> ViewConsensus | None:
    """The view consensus an evaluation or prediction applies: ``views`` None = the run's own
    setting, False = one pass, True = the run's setting or the default :class:`ViewConsensus`."""
    return _switched(config.views, views, ViewConsensus)


def layout_object_names(root, layout: str | None) -> dict[int, str]:
    """Object names of a dataset: LineMOD's for DenseFusion's layout, else (BOP, or ``layout``
    None: not known) :func:`~ssconv_jax.pipelines.instance_task.dataset_object_names`."""
    if layout == "densefusion":
        return dict(LINEMOD_NAMES)
    return dataset_object_names(root)


def describe_instance_eval(res, title: str) -> str:
    """The printed evaluation: title line, per-object ADD(-S) table, inference speed."""
    tp = res.throughput
    n_lost = res.summary()["n_lost"]
    lost = (f" ({n_lost} lost: no valid depth under the mask; --lost {res.config['on_empty']})"
            if n_lost else "")
    if res.config.get("masks"):  # DenseFusion: which masks segmented the test clouds
        title = f"{title} ({res.config['masks']} masks)"
    lines = [f"\n{title}: {len(res.rows)} samples{lost}, mean ADD(-S) accuracy "
             f"{100 * res.mean_accuracy:.1f} %", res.table]
    counts = res.config.get("dataset_counts") or {}
    skipped = {k: v for k, v in counts.items() if k not in ("annotations", "read") and v}
    if skipped:  # the reader's filters (objects, visibility, BOP test targets) left these out
        lines.append(f"annotations read: {counts['read']} of {counts['annotations']} ("
                     + ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in skipped.items()) + ")")
    if res.config.get("bop_csv"):
        lines.append(f"BOP results file: {res.config['bop_csv']}")
    icp, views = res.config.get("refine"), res.config.get("views")
    if views:
        before = res.config.get("before_icp")
        lines.append(f"poses: the consensus of the network on {views['n_views']} views of each "
                     f"cloud (turned by {views['angle_deg']:g} deg; --views none: one pass)"
                     + (f": {100 * before:.1f} % before ICP" if before is not None else ""))
    if icp:
        lines.append(f"poses refined by ICP ({icp['iters']} iterations, best {icp['keep']:.0%} of "
                     f"the matches); --refine none scores the poses before ICP")
    alone = res.config.get("network_alone")
    if alone is not None:
        lines.append(f"the network alone (one pass, no ICP): {100 * alone:.1f} %")
    if tp.get("samples_per_s"):
        alone = res.config.get("network_alone_samples_per_s")
        lines.append(f"inference: {tp['samples_per_s']:.1f} samples/s after the first batch "
                     f"(first batch incl. compilation {tp['first_batch_s']:.1f} s)"
                     + (f"; the network alone: {alone:.1f} samples/s" if alone else ""))
    return "\n".join(lines)


def evaluation_summary(res) -> dict:
    """The JSON summary of an EvalResult (mean accuracy, per object, count, throughput)."""
    return {"mean_accuracy": res.mean_accuracy, "per_object": res.per_object,
            "n_test": len(res.rows), "n_lost": res.summary()["n_lost"],
            "throughput": res.throughput}


# ----------------------------------------------------------------------------- prediction


def predict_instance(run_dir, points, rgb=None, obj_id: int | None = None, n_iter=None,
                     which: str = "best", seed: int = 0,
                     max_dropped_fraction: float = MAX_DROPPED_FRACTION,
                     views: bool | None = None) -> dict:
    """Pose of one segmented cloud: points (P, 3) metres (camera frame), rgb (P, 3) in [0, 1]
    (grey when None). The cloud is resampled to the network's N points. Returns
    {"R", "t", "R1", "t1", "obj_id", "n_points_in", "n_dropped", "time_s"} (time_s includes
    compilation; n_dropped: sampled points outside the network's grid, which do not vote).
    ``views``: the test-time view consensus (:func:`run_views`; None: as the run's config says);
    R1 / t1 are then those of the cloud as observed.

    Points outside the grid are counted by the network: more than ``max_dropped_fraction`` of
    them is a ValueError (saying how far the cloud spans, and that a cloud in millimetres needs
    ``units="mm"``); fewer, but some, is a warning."""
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
    idx, _ = choose_indices(len(points), config.model.encoder.n_points, np.random.default_rng(seed))
    run = checked_predictor(instance_apply(config.model, n_iter, run_views(config, views)),
                            variables, MODEL_KEYS, ("R", "t", "R1", "t1", "n_dropped"))
    t0 = time.time()
    out = run({"points": points[idx][None], "rgb": rgb[idx][None],
               "valid_points": np.ones((1, len(idx)), bool), "obj_index": jnp.asarray(oi)})
    out = {k: v[0] for k, v in out.items()}
    dropped = int(out.pop("n_dropped"))
    _check_in_grid(dropped, len(idx), points, config.model.encoder, max_dropped_fraction)
    out.update(obj_id=int(obj_id), n_points_in=int(len(points)), n_dropped=dropped,
               time_s=time.time() - t0)
    return out


def _check_in_grid(dropped: int, n: int, points: np.ndarray, encoder, max_fraction: float) -> None:
    """Refuse (ValueError) or warn about the ``dropped`` of ``n`` sampled points that the network
    counted outside its grid (see :func:`predict_instance`)."""
    if dropped == 0:
        return
    extent = encoder.grid * encoder.voxel_size
    what = (f"{dropped} of the {n} sampled points ({100 * dropped / n:.0f} %) fall outside the "
            f"network's grid ({encoder.grid} voxels of {encoder.voxel_size:g} m: {extent:g} m "
            f"around the cloud's centroid)")
    if dropped > max_fraction * n:
        span = float(np.max(np.ptp(points, axis=0)))
        raise ValueError(f"points: {what}, so the pose would be a guess; the cloud spans "
                         f"{span:.3g} m: is it in millimetres? (ssconv-jax predict --units mm, "
                         f"load_cloud(..., units='mm'))")
    warnings.warn(f"points: {what}; they are ignored", stacklevel=3)


def trained_equivariance(run_dir, n_samples: int = 16, split: str | None = None, which: str = "best",
                         samples=None):
    """:func:`~ssconv_jax.pipelines.instance_task.pose_equivariance_error` of a trained run on the
    first ``n_samples`` clouds of its test split (or of ``samples``), under the 23
    non-identity grid rotations."""
    net, variables, config = load_instance_model(run_dir, which)
    if samples is None:
        split = split or config.test_split
        samples = load_split(config.dataset, split, config.model.object_ids, config.mask,
                             progress=False, layout=config.layout,
                             mask_source=_run_test_mask(config) if split == config.test_split else "gt")
    samples = samples[:n_samples]
    rng = np.random.default_rng(0)
    batch = collate([make_example(s, rng, config.model.encoder.n_points, 16) for s in samples])
    return pose_equivariance_error(net, variables, batch)


def _run_test_mask(config: InstanceRunConfig) -> str:
    """The masks of the run's test split: ``test_mask`` for a DenseFusion dataset, else gt."""
    return config.test_mask if resolve_layout(config.dataset, config.layout) == "densefusion" else "gt"


# ----------------------------------------------------------------------------- demo
def _demo_evaluate(run_dir, test_root, progress: bool) -> Report:
    config = InstanceRunConfig.from_dict(load_run_config(run_dir)[1]["run"])
    test = load_split(test_root, config.test_split, config.model.object_ids, config.mask, progress)
    # a rerun demo scores its own run again: replacing its own results is what it is for
    res = evaluate_instance(run_dir, dataset=test_root, progress=progress, samples=test,
                            overwrite=True)
    if config.refine is not None or config.views is not None:  # each step's share
        net, variables, _ = load_instance_model(run_dir)
        # the clouds of the evaluation above
        same = {"batch_size": 16, "n_points": config.model.encoder.n_points, "progress": False,
                "in_flight": DEFAULT_IN_FLIGHT, **_model_draw(config.refine)}
        alone = evaluate_predictor(make_predictor(net, variables), test, **same)
        res.config["network_alone"] = alone.mean_accuracy
        res.config["network_alone_samples_per_s"] = alone.throughput.get("samples_per_s")
        if config.refine is not None and config.views is not None:
            voted = evaluate_predictor(make_predictor(net, variables, views=config.views), test,
                                       **same)
            res.config["before_icp"] = voted.mean_accuracy
    # 16 clouds = the evaluation batch shape: no recompilation; the test split is read once
    equi = trained_equivariance(run_dir, n_samples=16, samples=test)
    eq = {k: v for k, v in equi.items() if k != "per_rotation"}
    text = (describe_instance_eval(res, "held-out synthetic test frames") + "\n"
            f"equivariance of the trained network under the 23 non-identity grid rotations of the "
            f"input: max |R_Q - Q R| = {eq['R_abs']:.1e}, max |t_Q - Q t| = {eq['trans_mm']:.2e} mm")
    summary = {**evaluation_summary(res), "network_alone": res.config.get("network_alone"),
               "before_icp": res.config.get("before_icp"),
               "refine": res.config.get("refine"), "views": res.config.get("views"),
               "equivariance": eq}
    return Report(text, summary, res)


def demo_instance(out_dir, config, *, progress: bool = True, overrides=None,
                  resume: bool = True) -> Report:
    """The instance demo of a :class:`~ssconv_jax.pipelines.driver.DemoConfig` (presets:
    :mod:`ssconv_jax.pipelines.presets`): synthetic BOP data (generated if absent) -> train ->
    the per-object ADD(-S) table on the held-out test split and the trained network's
    equivariance error. Writes ``demo_summary.json``."""
    return run_demo(config, out_dir, train=train_instance, evaluate=_demo_evaluate,
                    progress=progress, overrides=overrides, resume=resume)

