"""Evaluation of any pose predictor on a dataset of :class:`~ssconv_jax.data.sample.ObjectSample`.

The predictor is a function of a batch (the dict of :mod:`ssconv_jax.data.batching`) returning
model-to-camera poses in metres, so the same loop scores a network, a baseline or an oracle::

    result = evaluate_predictor(predict_fn, BopDataset(root, "test"), batch_size=8)
    print(result.table)
    result.write_bop_csv(bop_csv_name("ssconvjax", "lm", "test"))  # ssconvjax_lm-test.csv

Scoring follows notes/DATASETS.md: ADD (ADD-S for symmetric objects) over **all** the model's
vertices (``ObjectSample.model_points``, not the ``n_model_points`` drawn for the batch), correct
when the error is strictly below ``k * diameter``, accuracy per object and their mean.

Lost detections (a sample whose mask selects no valid depth, so the network has no input) are
kept as rows with ``predicted`` False. ``on_empty="exclude"`` leaves them out of the accuracy's
denominator, as the original DenseFusion / SS-Conv evaluation does; ``on_empty="fail"`` counts
them as wrong, as BOP does for a missing estimate. Either way the table has a ``lost`` column
and the summary ``n_lost``.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from tqdm.auto import tqdm

from ssconv_jax.common.config import check_min_int
from ssconv_jax.common.inflight import in_flight_map, seconds_after_first
from ssconv_jax.common.jsonio import write_json
from ssconv_jax.data.batching import BatchIterator
from ssconv_jax.data.readers.linemod_meta import LINEMOD_NAMES
from ssconv_jax.data.sample import EmptySampleError, check_choice
from ssconv_jax.metrics import pose as metrics

ROW_KEYS = ("scene_id", "im_id", "obj_id", "gt_id", "symmetric", "metric", "error", "diameter",
            "correct", "r_err_deg", "t_err_m", "R", "t", "score", "time", "predicted")


@dataclass
class EvalResult:
    """Scores of one evaluation.

    Attributes:
        rows: one dict per sample, in dataset order, with keys ``ROW_KEYS``: scene_id, im_id,
            obj_id, gt_id, symmetric, metric ("ADD" or "ADD-S"), error (metres; inf when the
            sample had no estimate), diameter (metres), correct, r_err_deg, t_err_m, R (3, 3),
            t (3,) metres (NaN without estimate), score, time (seconds of predictor time
            attributed to the sample: its batch's time / valid rows), predicted (False for a
            lost sample, which got no estimate: see ``on_empty``).
        per_object: :func:`ssconv_jax.metrics.pose.per_object_accuracy` of the scored rows
            (all of them with ``on_empty="fail"``, the predicted ones otherwise), each object's
            entry with ``lost`` added, and ``per_object["lost"]`` = {obj_id: lost samples}.
        mean_accuracy: mean of the per-object accuracies, in [0, 1].
        table: Markdown table (:func:`format_eval_table`), with the lost samples per object.
        throughput: predictor timing (see :func:`evaluate_predictor`).
        config: the arguments of the run (batch_size, n_points, n_model_points, seed, k, ...).
        skipped: (scene_id, im_id, obj_id, gt_id) of samples dropped by ``on_empty="skip"``.
    """

    rows: list
    per_object: dict
    mean_accuracy: float
    table: str
    throughput: dict
    config: dict
    skipped: list = field(default_factory=list)

    def column(self, key: str) -> np.ndarray:
        """One row field over all rows as an array (``R`` -> (S, 3, 3), ``t`` -> (S, 3))."""
        if key not in ROW_KEYS:
            raise ValueError(f"key: expected one of {ROW_KEYS}, got {key!r}")
        return np.asarray([r[key] for r in self.rows])

    def summary(self) -> dict:
        """JSON-ready overview: accuracies (mean over objects, overall, per object), error
        statistics over the predicted samples, counts, throughput and config."""
        pred = [r for r in self.rows if r["predicted"]]
        r_err = np.array([r["r_err_deg"] for r in pred], np.float64)
        t_err = np.array([r["t_err_m"] for r in pred], np.float64)
        err = np.array([r["error"] for r in pred], np.float64)

        def stat(fn, a):
            return float(fn(a)) if len(a) else None

        return {
            "mean_accuracy": self.mean_accuracy,
            "overall_accuracy": self.per_object["overall"],
            "k": self.per_object["k"],
            "n_samples": len(self.rows),
            "n_without_estimate": len(self.rows) - len(pred),
            "n_skipped": len(self.skipped),
            # lost: no valid depth under the mask (rows with predicted False, and skipped ones)
            "n_lost": len(self.rows) - len(pred) + len(self.skipped),
            "lost_mode": self.config.get("on_empty"),  # how they were scored
            "per_object": {str(o): dict(v) for o, v in self.per_object["per_object"].items()},
            "mean_error_m": stat(np.mean, err), "median_error_m": stat(np.median, err),
            "mean_r_err_deg": stat(np.mean, r_err), "median_r_err_deg": stat(np.median, r_err),
            "mean_t_err_m": stat(np.mean, t_err), "median_t_err_m": stat(np.median, t_err),
            "throughput": dict(self.throughput),
            "config": dict(self.config),
        }

    def to_json(self, path: str | os.PathLike) -> None:
        """Write the summary, the table and every row (R and t as nested lists; non-finite
        numbers as null) to a JSON file."""
        rows = [{k: (np.asarray(v).tolist() if k in ("R", "t") else v) for k, v in r.items()}
                for r in self.rows]
        doc = {"summary": self.summary(), "table": self.table, "rows": rows,
               "skipped": [list(s) for s in self.skipped]}
        write_json(path, doc, indent=1)

    def write_bop_csv(self, path: str | os.PathLike) -> None:
        """BOP results CSV (:func:`ssconv_jax.metrics.pose.write_bop_csv`): one line per predicted
        sample (samples without an estimate are left out, which BOP counts as wrong); the time
        of an image is the sum of its samples' times, the same on all of its lines as BOP
        requires."""
        per_image: dict[tuple, float] = {}
        for r in self.rows:
            if r["predicted"]:
                key = (r["scene_id"], r["im_id"])
                per_image[key] = per_image.get(key, 0.0) + r["time"]
        metrics.write_bop_csv(path, [
            {"scene_id": r["scene_id"], "im_id": r["im_id"], "obj_id": r["obj_id"],
             "score": r["score"], "R": r["R"], "t": r["t"],
             "time": per_image[(r["scene_id"], r["im_id"])]}
            for r in self.rows if r["predicted"]])


#: bop_toolkit's result file name: ``{method}_{dataset}-{split}[-{split_type}].csv``; its
#: evaluation splits the name at "_" and "-", so the method has no "_", the dataset neither "_"
#: nor "-", and none of the parts a ".".
BOP_CSV_NAME = re.compile(r"^(?P<method>[^_.]+)_(?P<dataset>[^_.\-]+)-(?P<split>[^_.]+)\.csv$")


def bop_csv_name(method: str, dataset: str, split: str) -> str:
    """The results file name bop_toolkit accepts: ``<method>_<dataset>-<split>.csv``.

    ``method`` loses its underscores and dots (bop_toolkit's rule for method names);
    ``dataset`` is the dataset folder name (``lm``) and loses "_", "-" and "."; a split folder
    ``<split>_<type>`` (``test_primesense``, ``train_pbr``) becomes ``<split>-<type>``, which is
    how bop_toolkit names a split type. ValueError naming the argument when nothing is left."""
    given = {"method": method, "dataset": dataset, "split": split}
    parts = {"method": re.sub(r"[_.]", "", str(method)),
             "dataset": re.sub(r"[_.\-]", "", os.path.basename(os.path.normpath(str(dataset)))),
             "split": str(split).replace(".", "").replace("_", "-")}
    for key, value in parts.items():
        if not value.strip("-"):
            raise ValueError(f"{key}: {given[key]!r} leaves nothing for the BOP file name")
    name = f"{parts['method']}_{parts['dataset']}-{parts['split']}.csv"
    if not BOP_CSV_NAME.match(name):
        raise ValueError(f"split: {split!r} gives {name!r}, which bop_toolkit cannot parse")
    return name


def _as_sequence(samples_or_dataset):
    if samples_or_dataset is None:
        raise ValueError("samples_or_dataset: got None")
    if hasattr(samples_or_dataset, "__len__") and hasattr(samples_or_dataset, "__getitem__"):
        return samples_or_dataset
    return list(samples_or_dataset)


def _unpack_prediction(out, batch_size: int):
    """(R (B, 3, 3), t (B, 3), score (B,) or None) as float64 numpy from predict_fn's output."""
    if isinstance(out, Mapping):
        if "R" not in out or "t" not in out:
            raise ValueError(f"predict_fn: returned a mapping without 'R' and 't' (keys "
                             f"{sorted(out)})")
        R, t, score = out["R"], out["t"], out.get("score")
    elif isinstance(out, (tuple, list)) and len(out) in (2, 3):
        R, t = out[0], out[1]
        score = out[2] if len(out) == 3 else None
    else:
        raise ValueError(f"predict_fn: must return (R, t), (R, t, score) or a mapping with 'R' "
                         f"and 't'; got {type(out).__name__}")
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (batch_size, 3, 3):
        raise ValueError(f"predict_fn: returned R of shape {R.shape}, expected "
                         f"({batch_size}, 3, 3) (batch_size, 3, 3)")
    if t.shape != (batch_size, 3):
        raise ValueError(f"predict_fn: returned t of shape {t.shape}, expected "
                         f"({batch_size}, 3) (metres)")
    if score is not None:
        score = np.asarray(score, dtype=np.float64).reshape(-1)
        if score.shape != (batch_size,):
            raise ValueError(f"predict_fn: returned score of shape {score.shape}, expected "
                             f"({batch_size},)")
    return R, t, score


def _check_prediction(R, t, score, batch, rot_tol: float):
    valid = np.asarray(batch["valid"], bool)
    for name, arr in (("R", R), ("t", t)) + ((("score", score),) if score is not None else ()):
        bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1) & valid
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"predict_fn: returned NaN or inf in {name} for {int(bad.sum())} sample(s), first "
                f"scene {int(batch['scene_id'][i])} image {int(batch['im_id'][i])} object "
                f"{int(batch['obj_id'][i])}")
    idx = np.flatnonzero(valid)
    Rv = R[idx]
    ortho = np.abs(np.einsum("bij,bkj->bik", Rv, Rv) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(Rv)
    bad = (ortho > rot_tol) | (det < 0)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        i = int(idx[j])
        raise ValueError(
            f"predict_fn: returned R that is not a rotation (|R R^T - I| = {ortho[j]:.3g}, det "
            f"{det[j]:.3f}) for scene {int(batch['scene_id'][i])} image "
            f"{int(batch['im_id'][i])} object {int(batch['obj_id'][i])}")


def _score_sample(sample, R, t, k: float) -> dict:
    R_gt = np.asarray(sample.R, np.float64)
    t_gt = np.asarray(sample.t, np.float64)
    pts = np.asarray(sample.model_points, np.float64)
    sym = bool(sample.symmetric)
    err = float(metrics.add_or_adds(R, t, R_gt, t_gt, pts, sym))
    return {"error": err, "correct": bool(metrics.correct(err, sample.diameter, k)),
            "r_err_deg": float(metrics.rotation_error_deg(R, R_gt)),
            "t_err_m": float(metrics.translation_error(t, t_gt))}


class _Label(NamedTuple):
    """What scoring a sample and its row need (the cloud is dropped)."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    symmetric: bool
    diameter: float
    R: np.ndarray
    t: np.ndarray
    model_points: np.ndarray


def _label(sample) -> _Label:
    return _Label(*(getattr(sample, f) for f in _Label._fields))


def _row(sample, **fields) -> dict:
    row = {"scene_id": int(sample.scene_id), "im_id": int(sample.im_id),
           "obj_id": int(sample.obj_id), "gt_id": int(sample.gt_id),
           "symmetric": bool(sample.symmetric), "metric": "ADD-S" if sample.symmetric else "ADD",
           "diameter": float(sample.diameter)}
    row.update(fields)
    return row


def evaluate_predictor(predict_fn: Callable[[dict], object], samples_or_dataset,
                       batch_size: int = 8, n_points: int = 1024, n_model_points: int = 500,
                       seed: int = 0, progress: bool = True, k: float = 0.1,
                       on_empty: str = "raise", names: Mapping[int, str] | None = None,
                       rot_tol: float = 1e-2, in_flight: int = 1) -> EvalResult:
    """Score ``predict_fn`` on every sample once.

    Args:
        predict_fn: ``batch -> (R (B, 3, 3), t (B, 3))`` model-to-camera, metres (numpy or jax
            arrays; a third output or a mapping key ``score`` (B,) is optional, default 1).
            ``batch`` is a dict of :mod:`ssconv_jax.data.batching` of fixed shape B = batch_size;
            it carries the ground truth (R, t) too, which a real predictor must not read. Rows
            with ``valid`` False pad the last batch; their output is ignored.
        samples_or_dataset: a sequence of :class:`~ssconv_jax.data.sample.ObjectSample` or a
            reader (``BopDataset``, ``LinemodDataset``, ...); any other iterable is listed first.
        batch_size, n_points, n_model_points, seed: of the batches (``BatchIterator`` with
            shuffle=False, drop_last=False; batch b draws its points with epoch b's generator).
            ``n_model_points`` only shapes ``batch["model_points"]``: the scores always use all
            of ``ObjectSample.model_points``.
        progress: tqdm progress bar over the samples.
        k: correct when ADD(-S) < k * diameter (strict).
        on_empty: a lost sample, whose mask selects no valid depth (``EmptySampleError``):
            "raise", "skip" (no row; listed in ``EvalResult.skipped``), "exclude" (a row with
            ``predicted`` False, left out of the accuracy: the DenseFusion / SS-Conv protocol) or
            "fail" (a row with ``predicted`` False, scored as wrong, as BOP counts a missing
            estimate). "exclude" and "fail" need a reader (index and ``model()``).
        names: object names of the table (LineMOD names by default).
        rot_tol: predict_fn's R must satisfy |R R^T - I| <= rot_tol and det R > 0.
        in_flight: batches ``predict_fn`` works on at once, on threads
            (:func:`~ssconv_jax.common.inflight.in_flight_map`; ``predict_fn`` must then be
            thread-safe, as a jitted function is). The first batch runs alone. The library's
            own evaluations pass :data:`~ssconv_jax.common.inflight.DEFAULT_IN_FLIGHT`.

    Returns:
        :class:`EvalResult`. Its ``throughput`` has ``predict_s`` (total predictor seconds,
        including turning jax outputs into numpy, which waits for the device; with
        ``in_flight > 1`` the calls overlap, so this sums latencies), ``first_batch_s``
        (includes jit compilation), ``samples_per_s`` (valid samples after the first batch per
        second: of predictor time with ``in_flight=1``; with ``in_flight > 1`` per second from
        the end of the first batch to the end of the last to finish, the batch building done
        meanwhile included, the scoring done after; None with a single batch),
        ``samples_per_s_with_first`` (over ``predict_s``), ``in_flight``, ``n_batches`` and
        ``wall_s`` (the whole evaluation: reading, predicting, scoring).

    Raises:
        ValueError: an empty dataset or bad arguments (naming the argument), or a predict_fn
            output of the wrong shape, with NaN/inf, or with R not a rotation (naming predict_fn).
    """
    check_choice("on_empty", on_empty, ("raise", "skip", "exclude", "fail"))
    for name, value in (("batch_size", batch_size), ("n_points", n_points),
                        ("n_model_points", n_model_points)):
        check_min_int(name, value, 1)
    if not k > 0:
        raise ValueError(f"k: must be > 0, got {k!r}")
    if not callable(predict_fn):
        raise ValueError(f"predict_fn: must be callable, got {type(predict_fn).__name__}")
    samples = _as_sequence(samples_or_dataset)
    n = len(samples)
    if n == 0:
        raise ValueError("samples_or_dataset: empty (no sample to evaluate)")
    batch_size = int(batch_size)
    check_min_int("in_flight", in_flight, 1)

    slots: dict[int, dict] = {}  # dataset index -> row
    skipped: list[tuple] = []
    batch_done: list[tuple] = []  # (Done of the batch's call, timings only; valid rows) per batch
    t_start = time.perf_counter()
    bar = tqdm(total=n, desc="evaluate", unit="sample", disable=not progress)

    def batches():
        """(chunk, where, batch) of every batch with a sample to predict; the lost samples'
        rows are written on the way (the progress bar counts them here)."""
        for b, start in enumerate(range(0, n, batch_size)):
            chunk, where = [], []  # the samples of this batch and their dataset indices
            for i in range(start, min(start + batch_size, n)):
                try:
                    chunk.append(samples[i])
                    where.append(i)
                except EmptySampleError as exc:
                    if on_empty == "raise":
                        raise
                    info = _index_info(samples, i)
                    if on_empty == "skip":
                        skipped.append(info)
                    else:
                        slots[i] = _failed_row(samples, i, info, exc)
            bar.update(min(start + batch_size, n) - start - len(chunk))
            if chunk:
                yield chunk, where, next(BatchIterator(chunk, batch_size, n_points, n_model_points,
                                                       seed=seed, shuffle=False,
                                                       drop_last=False).epoch(b))

    def predict(spec):
        return _unpack_prediction(predict_fn(spec[2]), batch_size)

    # scored after all batches are predicted, so that scoring does not take a core from the
    # predictor (ADD-S's nearest neighbours cost ~2 ms a sample); only the labels are kept
    predicted: list[tuple] = []  # (dataset index, label, R, t, score, seconds)
    try:
        with contextlib.closing(in_flight_map(predict, batches(), in_flight)) as done:
            for call in done:
                (chunk, where, batch), (R, t, score), dt, _ = call
                _check_prediction(R, t, score, batch, rot_tol)
                batch_done.append((call._replace(item=None, value=None), len(chunk)))
                predicted += [(i, _label(s), R[j], t[j], 1.0 if score is None else float(score[j]),
                               dt / len(chunk)) for j, (i, s) in enumerate(zip(where, chunk, strict=True))]
                bar.update(len(chunk))
    finally:
        bar.close()
    for i, s, R, t, score, dt in tqdm(predicted, desc="score", unit="sample", leave=False,
                                      disable=not progress or len(predicted) < 2000):
        slots[i] = _row(s, **_score_sample(s, R, t, k), R=R, t=t, score=score, time=dt,
                        predicted=True)
    if not slots:
        raise ValueError("samples_or_dataset: every sample was skipped (empty masks); nothing "
                         "to evaluate")
    rows = [slots[i] for i in sorted(slots)]
    throughput = _throughput(batch_done, time.perf_counter() - t_start, in_flight)
    scored = [r for r in rows if r["predicted"] or on_empty == "fail"]
    if not scored:
        raise ValueError(f"samples_or_dataset: all {len(rows)} samples were lost (no valid depth "
                         f"under their masks) and on_empty={on_empty!r} excludes them; nothing "
                         f"to score")
    per_object = metrics.per_object_accuracy([r["obj_id"] for r in scored],
                                             [r["error"] for r in scored],
                                             [r["diameter"] for r in scored], k)
    lost = Counter([r["obj_id"] for r in rows if not r["predicted"]]
                   + [s[2] for s in skipped])
    for o, entry in per_object["per_object"].items():
        entry["lost"] = lost.get(o, 0)
    per_object["lost"] = {int(o): int(n) for o, n in sorted(lost.items())}
    config = {"batch_size": batch_size, "n_points": int(n_points),
              "n_model_points": int(n_model_points), "seed": int(seed), "k": float(k),
              "on_empty": on_empty, "n_dataset": n}
    return EvalResult(rows=rows, per_object=per_object, mean_accuracy=per_object["mean"],
                      table=format_eval_table(per_object, rows, names, on_empty), throughput=throughput,
                      config=config, skipped=skipped)


def format_eval_table(per_object: Mapping, rows: Sequence[Mapping],
                      names: Mapping[int, str] | None, on_empty: str) -> str:
    """The per-object ADD(-S) table (the layout of
    :func:`~ssconv_jax.metrics.pose.format_accuracy_table`) with a ``lost`` column: n counts the
    scored samples (lost ones included with ``on_empty="fail"``), mean error is over the
    predicted ones, and an object whose samples were all lost and excluded gets a row of its own
    (no accuracy). A last line says how lost samples were counted."""
    names = LINEMOD_NAMES if names is None else names
    k = per_object.get("k", 0.1)
    lost = per_object.get("lost", {})
    lines = [f"| id | object | n | lost | ADD(-S) < {k:g} d (%) | mean error (mm) |",
             "|---:|---|---:|---:|---:|---:|"]
    for o in sorted(set(per_object["per_object"]) | set(lost)):
        errs = [r["error"] for r in rows if r["obj_id"] == o and r["predicted"]]
        err = f"{1000 * float(np.mean(errs)):.1f}" if errs else "-"
        v = per_object["per_object"].get(o)
        acc, count = (f"{100 * v['accuracy']:.1f}", v["count"]) if v else ("-", 0)
        lines.append(f"| {o} | {names.get(int(o), str(o))} | {count} | {lost.get(o, 0)} | "
                     f"{acc} | {err} |")
    lines.append(f"| | **mean** | | | **{100 * per_object['mean']:.1f}** | |")
    if sum(lost.values()):
        how = {"fail": "counted as wrong (in n)", "exclude": "excluded from n and the accuracy",
               "skip": "skipped (no row)"}.get(on_empty, on_empty)
        lines.append(f"\nlost: {sum(lost.values())} sample(s) whose mask selects no valid "
                     f"depth, {how}")
    return "\n".join(lines)


def _throughput(batch_done: Sequence[tuple], wall_s: float, in_flight: int) -> dict:
    """The ``throughput`` dict of :func:`evaluate_predictor` from (Done, valid rows) per batch."""
    calls = [d for d, _ in batch_done]
    counts = [c for _, c in batch_done]
    total, n_total = float(sum(d.seconds for d in calls)), int(sum(counts))
    rest_n, rest_s = int(sum(counts[1:])), seconds_after_first(calls, in_flight)
    return {
        "n_batches": len(calls), "n_predicted": n_total, "predict_s": total,
        "first_batch_s": calls[0].seconds if calls else None,
        "samples_per_s": rest_n / rest_s if rest_n and rest_s > 0 else None,
        "samples_per_s_with_first": n_total / total if n_total and total > 0 else None,
        "in_flight": in_flight, "wall_s": float(wall_s),
    }


def _index_info(samples, i: int) -> tuple:
    """(scene_id, im_id, obj_id, gt_id) of entry ``i`` of a reader without reading its images
    (``BopDataset.index`` holds annotations, ``LinemodDataset.index`` (obj_id, frame, gt_id)
    tuples whose samples have scene_id = obj_id, im_id = frame); -1 where unknown."""
    index = getattr(samples, "index", None)
    entry = index[i] if index is not None and i < len(index) else None
    if isinstance(entry, tuple) and len(entry) == 3:  # LinemodDataset: (obj_id, frame, gt_id)
        return int(entry[0]), int(entry[1]), int(entry[0]), int(entry[2])
    return tuple(int(getattr(entry, a, -1)) for a in ("scene_id", "im_id", "obj_id", "gt_id"))


def _failed_row(samples, i: int, info: tuple, exc: Exception) -> dict:
    """The row of a sample that got no estimate (error inf, not correct)."""
    scene_id, im_id, obj_id, gt_id = info
    model = samples.model(obj_id) if hasattr(samples, "model") and obj_id >= 0 else None
    if model is None:
        raise ValueError(f"samples_or_dataset: on_empty='fail' needs a reader with an index and "
                         f"model() to score sample {i} without an estimate ({exc})") from exc
    nan3 = np.full(3, np.nan)
    return {"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "gt_id": gt_id,
            "symmetric": bool(model.symmetric), "metric": "ADD-S" if model.symmetric else "ADD",
            "diameter": float(model.diameter), "error": math.inf, "correct": False,
            "r_err_deg": math.nan, "t_err_m": math.nan, "R": np.full((3, 3), np.nan), "t": nan3,
            "score": 0.0, "time": 0.0, "predicted": False}
