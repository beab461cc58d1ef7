"""service.batcher: requests that arrive together share one model call; a full queue says busy."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from contract.spec import example_observation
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
    """results[i] = (delta, std, error, batch_size, every output) once request i is answered."""

    def done(outputs, error, batch_size):
        delta, std = (None, None) if outputs is None else outputs[:2]
        results[i] = (delta, std, error, batch_size, outputs)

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
        delta, _std, error, n, _ = results[i]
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


class MemoryRecorder:
    """A stand-in for a model with scan memory and a stop: needs history, returns three
    outputs (delta: the mean of each sample's history; std: the batch size; done: the row's
    first history x), or a None done with `no_done`."""

    def __init__(self, no_done: bool = False) -> None:
        self.sizes: list[int] = []
        self.keys: list[tuple[str, ...]] = []
        self.no_done = no_done
        self.gate = threading.Event()
        self.started = threading.Event()

    def __call__(self, obs):
        self.started.set()
        self.gate.wait(5)
        n = obs["pose"].shape[0]
        self.sizes.append(n)
        self.keys.append(tuple(sorted(obs)))
        hist = obs["history"]
        done = None if self.no_done else hist[:, 0, 0].copy()
        return hist.mean(1), np.full((n, 7), n, np.float32), done


def test_history_is_merged_in_and_every_output_split_back_out():
    rec = MemoryRecorder()
    b = MicroBatcher(rec, max_batch=8, max_queue_delay_s=0.0, queue_bound=64, workers=1)
    results = {}
    sizes = [1, 2, 3, 2]
    obs = [example_observation(n, 8, 8, seed=i, history_length=3) for i, n in enumerate(sizes)]
    b.submit(obs[0], collect(results, 0))
    rec.started.wait(1)  # the worker holds request 0; the next three queue up and merge
    for i in range(1, 4):
        b.submit(obs[i], collect(results, i))
    rec.gate.set()
    assert b.close(5.0)
    assert rec.sizes == [1, 2 + 3 + 2]
    assert all("history" in k for k in rec.keys)
    for i in range(4):
        delta, std, error, n, outputs = results[i]
        assert error is None and len(outputs) == 3
        np.testing.assert_array_equal(delta, obs[i]["history"].mean(1))
        np.testing.assert_array_equal(outputs[2], obs[i]["history"][:, 0, 0])
        assert outputs[2].shape == (sizes[i],)
        assert std[0, 0] == n


def test_a_none_output_stays_none_for_every_request():
    rec = MemoryRecorder(no_done=True)
    rec.gate.set()
    b = MicroBatcher(rec, max_batch=8, queue_bound=8, workers=1)
    results = {}
    for i in range(2):
        b.submit(example_observation(2, 8, 8, seed=i, history_length=2), collect(results, i))
    assert b.close(5.0)
    assert all(r[2] is None and r[4][2] is None and r[0].shape == (2, 7) for r in results.values())


def test_requests_with_different_keys_or_shapes_do_not_share_a_call():
    rec = Recorder(delay_s=0.05)
    b = MicroBatcher(rec, max_batch=8, max_queue_delay_s=0.0, queue_bound=64, workers=1)
    results = {}
    b.submit(batch(1, size=8), collect(results, 0))
    rec.started.wait(1)
    b.submit(batch(1, size=8), collect(results, 1))
    b.submit(example_observation(1, 8, 8, history_length=2), collect(results, 2))
    b.submit(batch(1, size=16), collect(results, 3))
    b.submit(batch(1, size=16), collect(results, 4))
    assert b.close(5.0)
    assert rec.sizes == [1, 1, 1, 2]
    assert all(results[i][2] is None for i in range(5))


def test_an_output_with_the_wrong_rows_is_an_error_for_the_batch():
    def run(obs):
        n = obs["pose"].shape[0]
        return np.zeros((n, 7), np.float32), np.zeros((n, 7), np.float32), np.zeros(n + 1)

    b = MicroBatcher(run, max_batch=8, queue_bound=8, workers=1)
    results = {}
    b.submit(batch(2, size=8), collect(results, 0))
    assert b.close(5.0)
    assert isinstance(results[0][2], RuntimeError) and "3 rows for a batch of 2" in str(
        results[0][2])
