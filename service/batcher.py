"""Dynamic micro-batching in front of the model, modelled on Triton's dynamic batcher.

Requests wait in a bounded queue; each worker thread takes the oldest, then keeps taking
requests for at most `max_queue_delay_s` until `max_batch` samples are gathered, runs them as
one model call and hands each request its slice. A full queue is refused at once (`BusyError`)
rather than letting latency grow without bound. Workers block in onnxruntime with the GIL
released, so several batches run at the same time.

With `inline_when_idle` (and no `max_queue_delay_s` to wait for company), a request that finds
nothing queued and a worker's share of capacity free runs in the submitting thread: a lone
request then costs no thread hand-off, the largest step of the service's own latency. Inline
runs count against `workers` (at most that many model calls at once, wherever they run), so a
request that arrives meanwhile queues for a worker as usual: batched, or refused when the queue
is full.

Workers are woken only for work (a submit, or capacity coming back while requests wait); those
waiting in `drain` have a condition of their own, so finishing a batch wakes no idle worker.

Nothing here knows the observation's keys or the model's outputs: requests are merged key by
key (every key they carry, e.g. `history` for a model with scan memory; only requests with the
same keys and per-sample shapes share a call), and every output the model returns (delta, std,
done, ...) is split back by rows; an output of None (a model without that output) stays None.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

Outputs = tuple[np.ndarray | None, ...]
# run(merged obs) -> outputs, each [total, ...] or None
RunFn = Callable[[dict[str, np.ndarray]], Outputs]
# done(outputs, error, batch_size): outputs are this request's rows of each output (None
# entries stay None); exactly one of outputs / error is set.
DoneFn = Callable[[Outputs | None, BaseException | None, int], None]


class BusyError(RuntimeError):
    """The request queue is full."""


class StoppedError(RuntimeError):
    """The batcher no longer takes requests (the service is shutting down)."""


@dataclasses.dataclass
class _Item:
    obs: dict[str, np.ndarray]
    done: DoneFn
    enqueued: float  # time.perf_counter() [s]

    @property
    def n(self) -> int:
        return int(self.obs["pose"].shape[0])

    def joins(self, other: _Item) -> bool:
        """Tell whether `other` can share a model call with this one.

        Same keys, same per-sample shapes and dtypes.
        """
        if self.obs.keys() != other.obs.keys():
            return False
        return all(
            a.shape[1:] == b.shape[1:] and a.dtype == b.dtype
            for a, b in ((self.obs[k], other.obs[k]) for k in self.obs)
        )


class MicroBatcher:
    """A bounded request queue served by `workers` threads that call `run` on merged batches.

    `max_batch` is in samples (a request may itself carry several); a request larger than
    `max_batch` runs alone. `on_batch(samples)` is called after each successful model call,
    `on_depth(waiting)` whenever the queue length changes, and `on_idle()` when the last request
    running has been answered and released with nothing queued (outside the lock).
    """

    def __init__(
        self,
        run: RunFn,
        max_batch: int = 8,
        max_queue_delay_s: float = 0.0005,
        queue_bound: int = 64,
        workers: int = 2,
        on_batch: Callable[[int], Any] | None = None,
        on_depth: Callable[[int], Any] | None = None,
        inline_when_idle: bool = False,
        on_idle: Callable[[], Any] | None = None,
    ) -> None:
        self._run = run
        self._on_idle = on_idle
        self.inline_when_idle = bool(inline_when_idle) and float(max_queue_delay_s) <= 0
        self.max_batch = int(max_batch)
        self.max_delay_s = float(max_queue_delay_s)
        self.queue_bound = int(queue_bound)
        self._on_batch = on_batch or (lambda n: None)
        self._on_depth = on_depth or (lambda n: None)
        self.workers = int(workers)
        self._queue: collections.deque[_Item] = collections.deque()
        lock = threading.Lock()
        self._cond = threading.Condition(lock)  # workers: work queued and capacity free
        self._idle = threading.Condition(lock)  # drain: nothing queued or running
        self._accepting = True
        self._closing = False
        self._in_flight = 0  # requests taken by a worker (or run inline) and not yet answered
        self._calls = 0  # model calls running (a worker's batch, or an inline request)
        self.inlined = 0  # requests run in the submitting thread
        self._threads = [
            threading.Thread(target=self._worker, name=f"batcher-{i}", daemon=True)
            for i in range(self.workers)
        ]
        for t in self._threads:
            t.start()

    # --- producer side ----------------------------------------------------------------------

    def submit(self, obs: dict[str, np.ndarray], done: DoneFn) -> None:
        """Queue one validated, batched observation; `done` is called from a worker thread.

        Raises BusyError when the queue is full and StoppedError after `stop_accepting`. With
        `inline_when_idle` (no queue delay), nothing queued and a worker's share of capacity
        free, the request runs (and `done` is called) in this thread before submit returns.
        """
        item = _Item(obs, done, time.perf_counter())
        inline = self.inline_when_idle  # False where a queue delay is set
        with self._cond:
            if not self._accepting:
                raise StoppedError("the service is shutting down")
            inline = inline and not self._queue and self._calls < self.workers
            if inline:
                self._in_flight += 1
                self._calls += 1
            else:
                if len(self._queue) >= self.queue_bound:
                    raise BusyError(
                        f"request queue is full ({self.queue_bound} waiting); retry later")
                self._queue.append(item)
                depth = len(self._queue)
                if self._calls < self.workers:
                    self._cond.notify()
        if inline:
            self.inlined += 1
            try:
                self._run_batch([item])
            finally:
                del item, obs  # the request's memory goes before on_idle
                self._finished(1, inline=True)
            return
        self._on_depth(depth)

    @property
    def depth(self) -> int:
        """Requests waiting (not yet taken by a worker)."""
        return len(self._queue)

    @property
    def pending(self) -> int:
        """Requests waiting or running."""
        with self._cond:
            return len(self._queue) + self._in_flight

    # --- shutdown ---------------------------------------------------------------------------

    def stop_accepting(self) -> None:
        """Refuse new requests (StoppedError) from now on; those accepted are still answered."""
        with self._cond:
            self._accepting = False

    def drain(self, timeout_s: float) -> bool:
        """Wait until every accepted request is answered; True if that happened in time."""
        deadline = time.monotonic() + timeout_s
        with self._idle:
            while self._queue or self._in_flight:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(min(left, 0.05))
        return True

    def close(self, timeout_s: float = 5.0) -> bool:
        """Stop accepting, answer what is queued, end the workers; True when all were answered."""
        self.stop_accepting()
        drained = self.drain(timeout_s)
        with self._cond:
            self._closing = True
            leftover = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
            self._idle.notify_all()
        for item in leftover:
            item.done(None, StoppedError("the service shut down before running the request"), 0)
        for t in self._threads:
            t.join(timeout=1.0)
        return drained and not leftover

    # --- workers ----------------------------------------------------------------------------

    def _take_batch(self) -> list[_Item] | None:
        """Block for the first request, then gather more until full or the delay is spent.

        The first also waits for free capacity: inline runs count against the workers.
        """
        with self._cond:
            while not self._queue or self._calls >= self.workers:
                if self._closing:
                    return None
                self._cond.wait(0.1)
            first = self._queue.popleft()
            batch, n = [first], first.n
            deadline = time.perf_counter() + self.max_delay_s
            while n < self.max_batch:
                if self._queue:
                    if n + self._queue[0].n > self.max_batch or not first.joins(self._queue[0]):
                        break
                    item = self._queue.popleft()
                    batch.append(item)
                    n += item.n
                    continue
                left = deadline - time.perf_counter()
                if left <= 0 or self._closing:
                    break
                self._cond.wait(left)
            self._in_flight += len(batch)
            self._calls += 1
            depth = len(self._queue)
        self._on_depth(depth)
        return batch

    def _worker(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            n = len(batch)
            try:
                self._run_batch(batch)
            finally:
                del batch  # not held while this worker waits for the next
                self._finished(n)

    def _finished(self, n: int, inline: bool = False) -> None:
        """Mark a model call of `n` requests answered: capacity back, drainers told, on_idle."""
        with self._cond:
            self._in_flight -= n
            self._calls -= 1
            if inline and self._queue:  # a worker may wait for the capacity
                self._cond.notify()
            idle = not self._queue and not self._in_flight
            if idle:
                self._idle.notify_all()
        if idle and self._on_idle is not None:
            try:
                self._on_idle()
            except Exception:
                logging.getLogger("gammapilot.service").exception("on_idle failed")

    def _run_batch(self, batch: list[_Item]) -> None:
        total = sum(item.n for item in batch)
        try:
            if len(batch) == 1:
                merged = batch[0].obs
            else:
                merged = {k: np.concatenate([item.obs[k] for item in batch])
                          for k in batch[0].obs}
            outputs = tuple(self._run(merged))
            for out in outputs:
                rows = None if out is None else (out.shape[0] if np.ndim(out) else 0)
                if rows is not None and rows != total:
                    raise RuntimeError(
                        f"model returned {rows} rows for a batch of {total} samples"
                    )
        except Exception as e:  # a model fault answers this batch with an error, never kills us
            for item in batch:
                _safe_done(item, None, e, total)
            return
        self._on_batch(total)
        start = 0
        for item in batch:
            stop = start + item.n
            rows = tuple(None if out is None else out[start:stop] for out in outputs)
            _safe_done(item, rows, None, total)
            start = stop


def _safe_done(item: _Item, outputs, error, total: int) -> None:
    try:
        item.done(outputs, error, total)
    except Exception:  # a failing reply callback must not take the worker down with it
        logging.getLogger("gammapilot.service").exception("reply callback failed")
