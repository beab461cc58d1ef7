"""service.batcher: requests that arrive together share one model call; a full queue says busy."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from service.batcher import BusyError, MicroBatcher, StoppedError
from tests.service_fixtures import batch


class Recorder:
    """A model stand-in that records batch sizes; `delay_s` makes each call slow."""

    def __init__(self, delay_s: float = 0.0, fail: bool = False) -> None:
        self.sizes: list[int] = []
        self.delay_s = delay_s
        self.fail = fail
        self.started = threading.Event()
        self.active = 0
        self.max_active = 0
        self._lock = threading.Lock()

    def __call__(self, obs):
        self.started.set()
        n = obs["pose"].shape[0]
        with self._lock:
            self.sizes.append(n)
            self.active += 1
            self.max_active = max(self.max_active, self.active)
        time.sleep(self.delay_s)
        with self._lock:
            self.active -= 1
        if self.fail:
            raise RuntimeError("model exploded")
        # the row index of every sample, so the test can check the slices
        return obs["pose"][:, :7].copy(), np.full((n, 7), n, np.float32)


def collect(results, i):
    def done(delta, std, error, batch_size):
        results[i] = (delta, std, error, batch_size)

    return done


def test_requests_queued_while_busy_are_merged_and_sliced_back():
    rec = Recorder(delay_s=0.05)
    b = MicroBatcher(rec, max_batch=8, max_queue_delay_s=0.0, queue_bound=64, workers=1)
    results = {}
    obs = [batch(1, seed=i, size=8) for i in range(7)]
    b.submit(obs[0], collect(results, 0))
    rec.started.wait(1)  # the worker is now busy with request 0; the next six queue up
    for i in range(1, 7):
        b.submit(obs[i], collect(results, i))
    assert b.close(5.0)
    assert rec.sizes == [1, 6]
    for i in range(7):
        delta, _std, error, n = results[i]
        assert error is None
        np.testing.assert_array_equal(delta, obs[i]["pose"])
        assert n == (1 if i == 0 else 6)


def test_max_batch_one_never_merges():
    rec = Recorder(delay_s=0.01)
    b = MicroBatcher(rec, max_batch=1, queue_bound=64, workers=1)
    results = {}
    for i in range(5):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    assert b.close(5.0)
    assert rec.sizes == [1] * 5


def test_queue_delay_gathers_requests_arriving_shortly_after():
    rec = Recorder()
    b = MicroBatcher(rec, max_batch=4, max_queue_delay_s=0.2, queue_bound=64, workers=1)
    results = {}
    for i in range(4):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
        time.sleep(0.01)
    assert b.close(5.0)
    assert rec.sizes == [4]


def test_a_request_larger_than_max_batch_runs_alone():
    rec = Recorder()
    b = MicroBatcher(rec, max_batch=4, queue_bound=8, workers=1)
    results = {}
    b.submit(batch(6, size=8), collect(results, 0))
    assert b.close(5.0)
    assert rec.sizes == [6] and results[0][0].shape == (6, 7)


def test_full_queue_raises_busy_at_once():
    rec = Recorder(delay_s=0.3)
    b = MicroBatcher(rec, max_batch=1, queue_bound=2, workers=1)
    results = {}
    b.submit(batch(1, size=8), collect(results, 0))
    rec.started.wait(1)
    b.submit(batch(1, size=8), collect(results, 1))
    b.submit(batch(1, size=8), collect(results, 2))
    with pytest.raises(BusyError, match="queue is full"):
        b.submit(batch(1, size=8), collect(results, 3))
    assert results == {}  # refused while request 0 still runs: no waiting for a free slot
    assert b.close(5.0)
    assert sorted(results) == [0, 1, 2]


def test_model_failure_answers_every_request_of_the_batch_and_the_worker_lives_on():
    rec = Recorder(fail=True)
    b = MicroBatcher(rec, max_batch=8, queue_bound=8, workers=1)
    results = {}
    for i in range(3):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    assert b.drain(5.0)
    assert all(isinstance(results[i][2], RuntimeError) for i in range(3))
    rec.fail = False
    b.submit(batch(1, size=8), collect(results, 9))
    assert b.close(5.0)
    assert results[9][2] is None


def test_after_stop_accepting_submit_raises_stopped_and_queued_work_finishes():
    rec = Recorder(delay_s=0.05)
    b = MicroBatcher(rec, max_batch=1, queue_bound=8, workers=1)
    results = {}
    for i in range(3):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    b.stop_accepting()
    with pytest.raises(StoppedError):
        b.submit(batch(1, size=8), collect(results, 5))
    assert b.close(5.0)
    assert sorted(results) == [0, 1, 2] and all(r[2] is None for r in results.values())


def test_two_workers_run_batches_concurrently():
    rec = Recorder(delay_s=0.2)
    b = MicroBatcher(rec, max_batch=1, queue_bound=8, workers=2)
    results = {}
    for i in range(2):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    assert b.close(5.0)
    assert rec.max_active == 2 and len(results) == 2
