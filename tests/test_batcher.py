"""service.batcher: requests that arrive together share one model call; a full queue says busy.

No test here depends on timing: a gated model stand-in holds the worker until the test has
queued what it needs, and waits are bounded polls of the batcher's own counters.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from gammapilot.contract.spec import example_observation
from gammapilot.service.batcher import BusyError, MicroBatcher, StoppedError
from tests.service_fixtures import WAIT_S, batch, wait_until


class Recorder:
    """A model stand-in that records batch sizes; `gated`: each call waits until `gate` is set
    (the test decides when the worker is free again)."""

    def __init__(self, gated: bool = False, fail: bool = False) -> None:
        self.sizes: list[int] = []
        self.fail = fail
        self.gate = threading.Event()
        if not gated:
            self.gate.set()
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
        opened = self.gate.wait(WAIT_S)
        with self._lock:
            self.active -= 1
        assert opened, "the test never opened the gate"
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
    rec = Recorder(gated=True)
    b = MicroBatcher(rec, max_batch=8, max_queue_delay_s=0.0, queue_bound=64, workers=1)
    results = {}
    obs = [batch(1, seed=i, size=8) for i in range(7)]
    b.submit(obs[0], collect(results, 0))
    assert rec.started.wait(WAIT_S)  # the worker holds request 0; the next six queue up
    for i in range(1, 7):
        b.submit(obs[i], collect(results, i))
    rec.gate.set()
    assert b.close(WAIT_S)
    assert rec.sizes == [1, 6]
    for i in range(7):
        delta, _std, error, n, _ = results[i]
        assert error is None
        np.testing.assert_array_equal(delta, obs[i]["pose"])
        assert n == (1 if i == 0 else 6)


def test_max_batch_one_never_merges():
    rec = Recorder(gated=True)
    b = MicroBatcher(rec, max_batch=1, queue_bound=64, workers=1)
    results = {}
    for i in range(5):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    wait_until(lambda: b.depth == 4, "four requests waiting behind the first")
    rec.gate.set()
    assert b.close(WAIT_S)
    assert rec.sizes == [1] * 5


def test_queue_delay_gathers_requests_arriving_after_the_first():
    # The delay is far longer than the test: the batch closes because it is full, not because
    # a window of a few milliseconds happened to hold the requests.
    rec = Recorder()
    b = MicroBatcher(rec, max_batch=4, max_queue_delay_s=60.0, queue_bound=64, workers=1)
    results = {}
    b.submit(batch(1, seed=0, size=8), collect(results, 0))
    wait_until(lambda: b.depth == 0, "the worker took request 0 and gathers more")
    for i in range(1, 4):
        assert not rec.started.is_set()  # still gathering
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    assert b.close(WAIT_S)
    assert rec.sizes == [4]


def test_a_request_larger_than_max_batch_runs_alone():
    rec = Recorder()
    b = MicroBatcher(rec, max_batch=4, queue_bound=8, workers=1)
    results = {}
    b.submit(batch(6, size=8), collect(results, 0))
    assert b.close(WAIT_S)
    assert rec.sizes == [6] and results[0][0].shape == (6, 7)


def test_full_queue_raises_busy_at_once():
    rec = Recorder(gated=True)
    b = MicroBatcher(rec, max_batch=1, queue_bound=2, workers=1)
    results = {}
    b.submit(batch(1, size=8), collect(results, 0))
    assert rec.started.wait(WAIT_S)
    b.submit(batch(1, size=8), collect(results, 1))
    b.submit(batch(1, size=8), collect(results, 2))
    with pytest.raises(BusyError, match="queue is full"):
        b.submit(batch(1, size=8), collect(results, 3))
    assert results == {}  # refused while request 0 still runs: no waiting for a free slot
    rec.gate.set()
    assert b.close(WAIT_S)
    assert sorted(results) == [0, 1, 2]


def test_model_failure_answers_every_request_of_the_batch_and_the_worker_lives_on():
    rec = Recorder(fail=True)
    b = MicroBatcher(rec, max_batch=8, queue_bound=8, workers=1)
    results = {}
    for i in range(3):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    assert b.drain(WAIT_S)
    assert all(isinstance(results[i][2], RuntimeError) for i in range(3))
    rec.fail = False
    b.submit(batch(1, size=8), collect(results, 9))
    assert b.close(WAIT_S)
    assert results[9][2] is None


def test_after_stop_accepting_submit_raises_stopped_and_queued_work_finishes():
    rec = Recorder(gated=True)
    b = MicroBatcher(rec, max_batch=1, queue_bound=8, workers=1)
    results = {}
    for i in range(3):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    b.stop_accepting()
    with pytest.raises(StoppedError):
        b.submit(batch(1, size=8), collect(results, 5))
    assert results == {}  # nothing ran yet: all three are still to be answered
    rec.gate.set()
    assert b.close(WAIT_S)
    assert sorted(results) == [0, 1, 2] and all(r[2] is None for r in results.values())


def test_two_workers_run_batches_concurrently():
    rec = Recorder(gated=True)
    b = MicroBatcher(rec, max_batch=1, queue_bound=8, workers=2)
    results = {}
    for i in range(2):
        b.submit(batch(1, seed=i, size=8), collect(results, i))
    wait_until(lambda: rec.active == 2, "both workers inside the model at once")
    rec.gate.set()
    assert b.close(WAIT_S)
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
        assert self.gate.wait(WAIT_S), "the test never opened the gate"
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
    assert rec.started.wait(WAIT_S)  # the worker holds request 0; the next three queue up
    for i in range(1, 4):
        b.submit(obs[i], collect(results, i))
    rec.gate.set()
    assert b.close(WAIT_S)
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
    assert b.close(WAIT_S)
    assert all(r[2] is None and r[4][2] is None and r[0].shape == (2, 7) for r in results.values())


def test_requests_with_different_keys_or_shapes_do_not_share_a_call():
    rec = Recorder(gated=True)
    b = MicroBatcher(rec, max_batch=8, max_queue_delay_s=0.0, queue_bound=64, workers=1)
    results = {}
    b.submit(batch(1, size=8), collect(results, 0))
    assert rec.started.wait(WAIT_S)
    b.submit(batch(1, size=8), collect(results, 1))
    b.submit(example_observation(1, 8, 8, history_length=2), collect(results, 2))
    b.submit(batch(1, size=16), collect(results, 3))
    b.submit(batch(1, size=16), collect(results, 4))
    rec.gate.set()
    assert b.close(WAIT_S)
    assert rec.sizes == [1, 1, 1, 2]
    assert all(results[i][2] is None for i in range(5))


def test_an_output_with_the_wrong_rows_is_an_error_for_the_batch():
    def run(obs):
        n = obs["pose"].shape[0]
        return np.zeros((n, 7), np.float32), np.zeros((n, 7), np.float32), np.zeros(n + 1)

    b = MicroBatcher(run, max_batch=8, queue_bound=8, workers=1)
    results = {}
    b.submit(batch(2, size=8), collect(results, 0))
    assert b.close(WAIT_S)
    assert isinstance(results[0][2], RuntimeError) and "3 rows for a batch of 2" in str(
        results[0][2])


def test_inline_when_idle_runs_a_lone_request_in_the_submitting_thread():
    threads = []

    def run(obs):
        threads.append(threading.get_ident())
        return obs["pose"].copy(), obs["pose"].copy()

    b = MicroBatcher(run, max_batch=8, max_queue_delay_s=0, workers=1, inline_when_idle=True)
    try:
        results = {}
        b.submit(batch(1, 0), collect(results, 0))
        assert 0 in results  # answered before submit returned
        assert threads == [threading.get_ident()] and b.inlined == 1
    finally:
        b.close()


def test_inline_when_idle_queues_for_a_worker_while_a_request_runs():
    model = Recorder(gated=True)
    b = MicroBatcher(model, max_batch=8, max_queue_delay_s=0, workers=1,
                     inline_when_idle=True)
    try:
        results = {}
        first = threading.Thread(target=b.submit, args=(batch(1, 0), collect(results, 0)))
        first.start()  # runs inline on this thread, held at the gate
        wait_until(lambda: model.started.is_set(), "the inline request inside the model")
        b.submit(batch(1, 1), collect(results, 1))  # not idle: queued, submit returns at once
        assert b.depth == 1 and 1 not in results and b.inlined == 1
        model.gate.set()
        first.join(WAIT_S)
        wait_until(lambda: len(results) == 2, "both answered")
        assert b.inlined == 1 and model.sizes == [1, 1]
    finally:
        b.close()


def test_a_queue_delay_turns_inline_off():
    b = MicroBatcher(Recorder(), max_queue_delay_s=0.001, inline_when_idle=True)
    try:
        assert not b.inline_when_idle
    finally:
        b.close()


def test_on_idle_is_called_once_the_last_request_is_answered():
    model = Recorder(gated=True)
    idle = threading.Event()
    b = MicroBatcher(model, max_batch=8, workers=1, on_idle=idle.set)
    try:
        results = {}
        b.submit(batch(1, 0), collect(results, 0))
        wait_until(lambda: model.started.is_set(), "the request inside the model")
        assert not idle.is_set()  # running: not idle (the gate holds it, no clock involved)
        model.gate.set()
        assert idle.wait(WAIT_S) and 0 in results and b.pending == 0
    finally:
        b.close()
