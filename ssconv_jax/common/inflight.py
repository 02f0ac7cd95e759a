"""Several calls of one function in flight at once, results in order: how the evaluation and
prediction loops keep both CPU cores busy.

A compiled XLA:CPU call of the pose networks leaves the second core mostly idle (many small ops
in sequence: the profile's op time summed over threads is ~1.2x the call's wall time), and jax
releases the GIL while it runs. Two batches on two threads therefore finish ~1.6x sooner than
one after the other on 2 cores (benchmarks/README.md, "Inference"); on a GPU the second call
overlaps the first one's host work. Jitted functions may be called from several threads.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

from ssconv_jax.common.config import check_min_int

__all__ = ["DEFAULT_IN_FLIGHT", "Done", "in_flight_map", "seconds_after_first"]

#: Batches the library's own evaluation and prediction loops run at once (see the docstring).
DEFAULT_IN_FLIGHT = 2


class Done(NamedTuple):
    """One finished call: ``item``, ``value = fn(item)``, ``seconds`` it ran (its own latency)
    and ``finished`` (``time.perf_counter()`` when it returned)."""

    item: Any
    value: Any
    seconds: float
    finished: float


def _timed(fn, item) -> Done:
    t0 = time.perf_counter()
    value = fn(item)
    t1 = time.perf_counter()
    return Done(item, value, t1 - t0, t1)


def in_flight_map(fn: Callable[[Any], Any], items: Iterable, in_flight: int = 1) -> Iterator[Done]:
    """Yield :class:`Done` for ``fn(item)`` of every item, in the order of ``items``, with up
    to ``in_flight`` calls running at once on worker threads (``fn`` must be thread-safe).

    ``items`` is consumed lazily on the caller's thread, one item ahead of the running calls,
    so building the next input overlaps them. The first call runs alone, on the caller's
    thread: it usually compiles, and two threads would compile the same function twice. With
    ``in_flight=1`` every call runs on the caller's thread. An exception of ``fn`` is raised
    where its result is due; closing the generator early (or an exception in the caller) waits
    for the calls already running and drops the queued ones.
    """
    check_min_int("in_flight", in_flight, 1)
    it = iter(items)
    for item in it:
        yield _timed(fn, item)
        break
    if in_flight == 1:
        for item in it:
            yield _timed(fn, item)
        return
    pool = ThreadPoolExecutor(max_workers=in_flight, thread_name_prefix="in-flight")
    pending: deque = deque()
    try:
        for item in it:
            # one queued beyond the running ones: a worker that finishes starts it at once
            pending.append(pool.submit(_timed, fn, item))
            if len(pending) > in_flight:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def seconds_after_first(done, in_flight: int) -> float:
    """Seconds the calls after the first took (the first one compiles), for a throughput:
    ``done`` the :class:`Done` records, in order, of one :func:`in_flight_map` with
    ``in_flight``. One at a time: their summed latencies (the caller's work between calls left
    out); overlapping: the span from the end of the first to the end of the last to finish.
    0.0 with fewer than two calls. Only ``seconds`` and ``finished`` are read, so callers may
    keep the records without their items and values."""
    if len(done) < 2:
        return 0.0
    if in_flight == 1:
        return float(sum(d.seconds for d in done[1:]))
    return float(max(d.finished for d in done[1:]) - done[0].finished)
