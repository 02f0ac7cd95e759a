"""in_flight_map: order, concurrency bound, the first call alone, errors where they are due."""

import threading
import time

import pytest

from ssconv_jax.common.inflight import Done, in_flight_map, seconds_after_first


class Recorder:
    """fn(item) = item * 10, recording how many calls ran at once and on which thread."""

    def __init__(self, sleep=0.02):
        self.lock, self.running, self.peak, self.sleep = threading.Lock(), 0, 0, sleep
        self.log = []  # (item, running when it started, thread name)

    def __call__(self, item):
        with self.lock:
            self.running += 1
            self.peak = max(self.peak, self.running)
            self.log.append((item, self.running, threading.current_thread().name))
        time.sleep(self.sleep * (1 + (hash(item) % 3)))  # uneven: later items may finish first
        with self.lock:
            self.running -= 1
        if item is None:
            raise RuntimeError("boom")
        return item * 10


@pytest.mark.parametrize("in_flight", [1, 2, 3])
def test_results_in_order_and_at_most_in_flight_at_once(in_flight):
    fn = Recorder()
    done = list(in_flight_map(fn, range(9), in_flight))
    assert [d.item for d in done] == list(range(9))
    assert [d.value for d in done] == [10 * i for i in range(9)]
    assert all(d.seconds >= fn.sleep * 0.9 for d in done)
    assert all(d.finished > done[0].finished for d in done[1:])  # later calls may finish first
    assert fn.peak == in_flight  # reached (9 items, calls of 20-60 ms) and never exceeded
    first = fn.log[0]
    assert first[0] == 0 and first[2] == threading.main_thread().name  # the first runs alone
    if in_flight > 1:
        assert fn.log[1][0] == 1 and fn.log[1][1] == 1  # ... and had finished before 1 started
        assert {name for _, _, name in fn.log[1:]} <= {f"in-flight_{i}" for i in range(in_flight)}
    else:
        assert {name for _, _, name in fn.log} == {threading.main_thread().name}


def test_items_are_consumed_lazily_one_ahead():
    seen = []

    def items():
        for i in range(20):
            seen.append(i)
            yield i

    gen = in_flight_map(Recorder(0.01), items(), 2)
    first_two = [next(gen).item, next(gen).item]
    assert first_two == [0, 1] and len(seen) <= 5  # not the whole iterable up front
    gen.close()


def test_an_error_is_raised_where_its_result_is_due_and_the_rest_is_dropped():
    fn = Recorder(0.01)
    got = []
    with pytest.raises(RuntimeError, match="boom"):
        for d in in_flight_map(fn, [0, 1, 2, None, 4, 5, 6, 7, 8, 9], 2):
            got.append(d.value)
    assert got == [0, 10, 20]
    assert len(fn.log) < 10  # queued calls were cancelled
    assert fn.running == 0  # nothing still running after the generator closed


def test_empty_and_bad_in_flight():
    assert list(in_flight_map(Recorder(), [], 2)) == []
    for bad in (0, -1, 1.5, "2", True, None):
        with pytest.raises(ValueError, match="in_flight: must be an integer >= 1"):
            list(in_flight_map(Recorder(), [1], bad))


def test_seconds_after_first_by_hand():
    # first call ends at 1.0; then calls of 0.5 s ending at 2.0 and 1.8 (overlapping)
    done = [Done("a", 0, 1.0, 1.0), Done("b", 0, 0.5, 2.0), Done("c", 0, 0.5, 1.8)]
    assert seconds_after_first(done, 1) == pytest.approx(1.0)  # summed latencies
    assert seconds_after_first(done, 2) == pytest.approx(1.0)  # span 1.0 -> 2.0
    done.append(Done("d", 0, 0.3, 3.5))
    assert seconds_after_first(done, 1) == pytest.approx(1.3)
    assert seconds_after_first(done, 2) == pytest.approx(2.5)
    assert seconds_after_first(done[:1], 2) == 0.0 and seconds_after_first([], 1) == 0.0
