"""Poses of many segmented objects in one compiled batch shape: the loop that the instance
and category ``predict`` over a split or a frames folder share.

Each detection's N points are drawn with its own generator (SeedSequence([seed, i]), i its index
in the list), so an estimate does not depend on the batch it shares; the last batch is padded to
the batch size (rows with ``valid`` False, a copy of a real cloud so nothing degenerate runs),
so the network compiles once for the whole call.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
from tqdm.auto import tqdm

from ssconv_jax.common.config import check_min_int
from ssconv_jax.common.inflight import DEFAULT_IN_FLIGHT, in_flight_map
from ssconv_jax.data.batching import choose_indices
from ssconv_jax.pipelines.scaffold import checked_predictor, object_index

__all__ = ["MAX_DROPPED_FRACTION", "detection_batch", "predict_in_batches"]

#: a prediction whose sampled points lie outside the network's grid for more than this
#: fraction is a guess (wrong units or depth scale): predict warns, or refuses for one cloud
MAX_DROPPED_FRACTION = 0.5


def detection_batch(dets, obj_index, ids, n: int, batch_size: int, seed: int) -> dict:
    """The network inputs of ``dets`` (each with ``points`` (M, 3) and ``rgb`` (M, 3) or None)
    padded to ``batch_size`` rows: points / rgb (B, n, 3), valid_points (B, n), obj_index (B,),
    valid (B,) False on the padding rows; ``ids`` are the detections' indices (their seeds)."""
    pts = np.zeros((batch_size, n, 3), np.float32)
    rgb = np.full((batch_size, n, 3), 0.5, np.float32)  # grey where there is no colour image
    for j, (d, i) in enumerate(zip(dets, ids, strict=True)):
        idx, _ = choose_indices(len(d.points), n, np.random.default_rng(np.random.SeedSequence([seed, i])))
        pts[j] = d.points[idx]
        if d.rgb is not None:
            rgb[j] = d.rgb[idx]
    k = len(dets)
    pts[k:], rgb[k:] = pts[0], rgb[0]
    index = np.zeros(batch_size, np.int32)
    index[:k] = obj_index
    valid = np.zeros(batch_size, bool)
    valid[:k] = True
    return {"points": pts, "rgb": rgb, "valid_points": np.ones((batch_size, n), bool),
            "obj_index": index, "valid": valid}


def predict_in_batches(detections: Sequence, rows: list[dict], apply, variables, model_keys,
                       out_keys, object_ids, n_points: int, fill: Callable[[dict, int], dict], *,
                       batch_size: int = 16, seed: int = 0, progress: bool = True,
                       units_hint: str = "depth_scale?", in_flight: int = DEFAULT_IN_FLIGHT) -> dict:
    """Run ``apply`` (a cached jitted eval apply, :func:`~ssconv_jax.pipelines.scaffold.eval_apply`)
    over the detections that are not ``lost``, ``batch_size`` at a time, and update
    ``rows[i]`` (one dict per detection) with ``predicted=True``, ``fill(out, j)`` (the fields
    of row j of the batch's outputs ``out_keys``), ``n_points_dropped`` and ``time_s``.
    ``in_flight`` batches run at once (:func:`~ssconv_jax.common.inflight.in_flight_map`).

    Returns {"rows", "compilations": times ``apply`` compiled during the call,
    "first_batch_s", "predict_s" (seconds of the whole loop, first batch included)}; warns when more
    than :data:`MAX_DROPPED_FRACTION` of some detections' points fell outside the grid
    (``units_hint`` says what to check)."""
    check_min_int("batch_size", batch_size, 1)
    run = checked_predictor(apply, variables, model_keys, tuple(out_keys) + ("n_dropped",))
    todo = [i for i, d in enumerate(detections) if not d.lost]
    index = object_index([detections[i].obj_id for i in todo], object_ids) if todo else []
    before, times = apply._cache_size(), []

    def batches():  # built on this thread; each detection's draw is its own (module docstring)
        for start in range(0, len(todo), batch_size):
            ids = todo[start:start + batch_size]
            yield ids, detection_batch([detections[i] for i in ids], index[start:start + batch_size],
                                       ids, n_points, batch_size, seed)

    bar = tqdm(total=len(todo), desc="predict", unit="object", disable=not progress)
    t_start = time.perf_counter()
    try:
        with contextlib.closing(in_flight_map(lambda b: run(b[1]), batches(), in_flight)) as done:
            for (ids, _), out, dt, _ in done:
                times.append(dt)
                for j, i in enumerate(ids):
                    rows[i].update(predicted=True, **fill(out, j),
                                   n_points_dropped=int(out["n_dropped"][j]), time_s=dt / len(ids))
                bar.update(len(ids))
    finally:
        bar.close()
    loop_s = time.perf_counter() - t_start
    far = sum(r["n_points_dropped"] > MAX_DROPPED_FRACTION * n_points for r in rows if r["predicted"])
    if far:
        warnings.warn(f"{far} of {len(todo)} objects had more than {MAX_DROPPED_FRACTION:.0%} of "
                      f"their sampled points outside the network's grid: their poses are guesses "
                      f"({units_hint})", stacklevel=3)
    return {"rows": rows, "compilations": apply._cache_size() - before,
            "first_batch_s": times[0] if times else None, "predict_s": loop_s}
