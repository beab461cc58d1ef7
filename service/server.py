"""The Zenoh front of the service: queryables for infer and info, a liveliness token, shutdown.

Queries on the infer keys are taken from Zenoh's channel by receiving threads of ours (two per
key, so one may run a request while the other takes the next). They are decoded and validated
there (cheap, and a bad request is answered at once), then handed to the micro-batcher: a lone
request that finds a worker's share of capacity free runs at once on the receiving thread (no
hand-off; `inline_when_idle`), others queue for the worker threads, which run the model and
reply. Every query is answered exactly once - a response, or `reply_err` with a JSON error from
contract.wire - and dropped, so no caller waits for its timeout. A response is written in the
protocol of its request (`done` from protocol 2 on, and only from a model with a learned stop),
so protocol-1 clients keep working against a model without scan memory, and protocol-2 clients
against a model that reads no counts (`count_rate` comes in protocol 3 only).
"""

from __future__ import annotations

import ctypes
import json
import logging
import struct
import threading
import time
from importlib import metadata as importlib_metadata
from typing import Any

import numpy as np
import zenoh

from gammapilot.contract import keys
from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.spec import PolicySpec
from gammapilot.contract.wire import (
    MAX_HEADER_BYTES,
    MAX_ID_CHARS,
    PROTOCOL_VERSION,
    SUPPORTED_PROTOCOLS,
    decode_request,
    default_request_limit,
    encode_error,
    encode_response,
    request_bytes,
)
from gammapilot.service.batcher import BusyError, MicroBatcher, StoppedError
from gammapilot.service.config import ServiceConfig
from gammapilot.service.errors import ServiceStartError
from gammapilot.service.errors import first_line as _first_line
from gammapilot.service.metrics import ServiceMetrics
from gammapilot.service.model import PolicyModel

log = logging.getLogger("gammapilot.service")


def _libc_malloc_trim():
    try:
        return ctypes.CDLL(None).malloc_trim  # glibc; elsewhere there is nothing to trim
    except (OSError, AttributeError):
        return None


_MALLOC_TRIM = _libc_malloc_trim()


def _package_version() -> str:
    try:
        return importlib_metadata.version("gammapilot")
    except importlib_metadata.PackageNotFoundError:
        return "0+unknown"


class PolicyService:
    """One replica: model + batcher + Zenoh session. Use `start()`/`stop()` or `with`.

    Several replicas may share a namespace: the infer queryable is declared complete, so Zenoh
    delivers each query to one of them, and each holds its own liveliness token.
    """

    def __init__(self, config: ServiceConfig, model: PolicyModel | None = None) -> None:
        self.config = config
        self.model = model or PolicyModel(
            config.model, config.ort_intra_threads, config.ort_inter_threads, config.ort_spin
        )
        self.metrics = ServiceMetrics()
        self.max_request_bytes = config.max_request_bytes or default_request_limit(
            self.model.spec, config.max_batch
        )
        # a request of more than one full batch is "bulk": the bytes of those held at once
        # are bounded by the budget (a flood of maximum-size requests cannot fill the memory)
        self.full_batch_bytes = request_bytes(self.model.spec, config.max_batch)
        self.bulk_budget_bytes = config.bulk_budget_bytes or 2 * self.max_request_bytes
        self._bulk_bytes = 0
        self._trim_due = False
        self.infer_key = keys.infer_key(config.namespace)
        self.info_key = keys.info_key(config.namespace)
        self.alive_key = keys.alive_key(config.namespace, config.instance)
        self.replica_key = keys.replica_infer_key(config.namespace, config.instance)
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._receivers: list[threading.Thread] = []
        self._token = None
        self._batcher: MicroBatcher | None = None
        self._accepting = False
        self._lock = threading.Lock()
        self._counts = {"ok": 0, "error": 0, "busy": 0, "bulk_busy": 0, "samples": 0,
                        "batches": 0}
        self._status_counters: dict[str, Any] = {}  # the requests counter's child per status
        self._started_wall = 0.0
        self._started = 0.0
        self._stopped = threading.Event()

    # --- lifecycle --------------------------------------------------------------------------

    def start(self) -> PolicyService:
        """Start the metrics endpoint, Zenoh session, queryables and liveliness token; return it."""
        cfg = self.config
        if cfg.metrics_port:
            try:
                self.metrics.serve(cfg.metrics_host, cfg.metrics_port)
            except OSError as e:
                raise ServiceStartError(
                    f"metrics endpoint {cfg.metrics_host}:{cfg.metrics_port} unavailable: "
                    f"{e.strerror or e}"
                ) from None
        self.metrics.model_info.info({
            "model_version": self.model.model_version, "model_file": self.model.path.name,
            "instance": cfg.instance, "namespace": cfg.namespace,
            "height": str(self.model.spec.height), "width": str(self.model.spec.width),
            "action_horizon": str(self.model.spec.action_horizon),
        })
        self._batcher = MicroBatcher(
            self._run_model, max_batch=cfg.max_batch,
            max_queue_delay_s=cfg.max_queue_delay_ms / 1000.0, queue_bound=cfg.queue_bound,
            workers=cfg.workers, on_batch=self._on_batch, on_idle=self._on_idle,
            inline_when_idle=cfg.inline_when_idle and not cfg.direct_callback,
        )
        # read when scraped, not set per request
        self.metrics.queue_depth.set_function(lambda: self._batcher.depth)
        self.metrics.in_flight.set_function(lambda: self._batcher.pending)
        settings, defaults = cfg.zenoh_settings(), cfg.zenoh_defaults()
        listen, connect = settings.endpoints(defaults["listen"], defaults["connect"])
        try:
            self._session = zenoh.open(settings.build(**defaults))
        except (zenoh.ZError, ValueError) as e:
            self._batcher.close(0)
            self.metrics.close()
            raise ServiceStartError(
                f"cannot open Zenoh session (listen {listen}, connect {connect}): "
                f"{_first_line(e)}"
            ) from None
        self._started_wall = time.time()
        self._started = time.monotonic()
        self._accepting = True
        s = self._session
        # The shared key (Zenoh picks a replica: fail-over) and this replica's own key (the
        # client picks: load spreading). The token comes last, once both answer.
        self._entities = [
            self._declare_infer(self.infer_key, None),
            self._declare_infer(self.replica_key, self.replica_key),
            s.declare_queryable(self.info_key, self._on_info),
        ]
        self._token = s.liveliness().declare_token(self.alive_key)
        self.metrics.up.set(1)
        log.info("service started", extra={
            "instance": cfg.instance, "namespace": cfg.namespace, "listen": listen,
            "connect": connect, "tls": settings.uses_tls or None,
            "model_version": self.model.model_version,
            "max_batch": cfg.max_batch, "workers": cfg.workers,
        })
        return self

    def stop(self) -> bool:
        """Graceful shutdown: refuse new queries, answer those in flight, drop the token, close.

        Returns True when every accepted query was answered within `drain_timeout_s`.
        """
        if self._session is None:
            return True
        # New queries get `unavailable` (the client retries them, reaching another replica once
        # this session is closed). The queryables are not undeclared one by one: in Zenoh 1.10
        # undeclaring the complete queryable a client routes to leaves that client with no
        # route to the other replicas until it reconnects; closing the session does not.
        self._accepting = False
        self.metrics.up.set(0)
        drained = self._batcher.close(self.config.drain_timeout_s) if self._batcher else True
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._session.close()  # ends the receiving threads (their channels close)
        self._session = None
        self._entities = []
        for t in self._receivers:
            t.join(timeout=5.0)
        self._receivers = []
        self.metrics.close()
        self._stopped.set()
        log.info("service stopped", extra={
            "instance": self.config.instance, "drained": drained, **self.counts(),
        })
        return drained

    def __enter__(self) -> PolicyService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _declare_infer(self, key: str, reply_key: str | None):
        """Declare an infer queryable.

        With `direct_callback`, its callback runs on Zenoh's receiving thread (decode there, the
        model on a worker); else two threads of ours take its queries from a channel (one may run a
        lone request inline while the other takes the next).
        """
        s = self._session
        if self.config.direct_callback:
            try:
                handler = zenoh.handlers.Callback(
                    lambda q: self._on_infer(q, reply_key), indirect=False)
            except (AttributeError, TypeError):  # a zenoh-python without the option
                handler = lambda q: self._on_infer(q, reply_key)  # noqa: E731
            return s.declare_queryable(key, handler, complete=True)
        queryable = s.declare_queryable(
            key, zenoh.handlers.FifoChannel(max(self.config.queue_bound, 16)), complete=True)
        for i in range(2):
            t = threading.Thread(target=self._receive, args=(queryable, reply_key),
                                 name=f"receive-{'replica' if reply_key else 'infer'}-{i}",
                                 daemon=True)
            t.start()
            self._receivers.append(t)
        return queryable

    def _receive(self, queryable, reply_key: str | None) -> None:
        """Run a receiving thread: each query of the channel in turn, until the session closes."""
        while True:
            try:
                query = queryable.recv()
            except zenoh.ZError:  # the channel closed with the session
                return
            try:
                self._on_infer(query, reply_key)
            except Exception:  # never ends the thread; _on_infer answers what it can
                log.exception("receiving thread: query handling failed")

    # --- state ------------------------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        """Return a copy of the request counters (ok, error, busy, bulk_busy, samples, batches)."""
        with self._lock:
            return dict(self._counts)

    def card(self) -> dict[str, Any]:
        """Return the model card answered on the info key."""
        cfg = self.config
        return {
            **self.model.card(),
            "protocol": PROTOCOL_VERSION,
            "protocols": list(SUPPORTED_PROTOCOLS),
            "needs": needs(self.model.spec),
            "package_version": _package_version(),
            "instance": cfg.instance,
            "namespace": cfg.namespace,
            "keys": {"infer": self.infer_key, "replica_infer": self.replica_key,
                     "info": self.info_key, "alive": self.alive_key},
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self._started_wall)),
            "uptime_s": round(time.monotonic() - self._started, 3),
            "accepting": self._accepting,
            "batching": {"max_batch": cfg.max_batch, "max_queue_delay_ms": cfg.max_queue_delay_ms,
                         "queue_bound": cfg.queue_bound, "workers": cfg.workers,
                         "inline_when_idle": self._batcher.inline_when_idle
                         if self._batcher else cfg.inline_when_idle},
            "max_request_bytes": self.max_request_bytes,
            "bulk_budget_bytes": self.bulk_budget_bytes,
            "queue_depth": self._batcher.depth if self._batcher else 0,
            "counters": self.counts(),
        }

    # --- query handling ---------------------------------------------------------------------

    def _run_model(
        self, obs: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        return self.model.run(obs)

    def _on_batch(self, n: int) -> None:
        self.metrics.batch_size.observe(n)
        with self._lock:
            self._counts["batches"] += 1
            self._counts["samples"] += n

    def _count(self, status: str) -> None:
        """Count a reply of `status`, before it goes out, so a caller never sees counters lag it."""
        child = self._status_counters.get(status)
        if child is None:
            child = self._status_counters[status] = self.metrics.requests.labels(status=status)
        child.inc()
        with self._lock:
            self._counts["ok" if status == "ok" else "error"] += 1
            if status == ErrorCode.BUSY.value:
                self._counts["busy"] += 1

    def _reply_error(self, query: zenoh.Query, error: ContractError, rid: str, t0: float) -> None:
        self._count(error.code.value)
        try:
            query.reply_err(encode_error(error, rid))
        finally:
            query.drop()
            self.metrics.latency.observe(time.perf_counter() - t0)

    def _on_info(self, query: zenoh.Query) -> None:
        with query:
            try:
                query.reply(self.info_key, json.dumps(self.card()).encode("utf-8"))
            except Exception:  # answer even then, so `gammapilot health` fails fast, not late
                log.exception("info reply failed")
                query.reply_err(encode_error(
                    ContractError(ErrorCode.INTERNAL, "could not build the model card")))

    def _on_infer(self, query: zenoh.Query, reply_key: str | None = None) -> None:
        """Answer a request on the shared infer key, or (reply_key) on this replica's own key."""
        t0 = time.perf_counter()
        rid = ""
        try:
            if not self._accepting:
                raise ContractError(ErrorCode.UNAVAILABLE, "the service is shutting down")
            payload = query.payload
            if payload is None:
                raise ContractError(ErrorCode.MALFORMED, "query carries no payload")
            if len(payload) > self.max_request_bytes:  # before copying it out of Zenoh
                raise ContractError(
                    ErrorCode.TOO_LARGE, f"payload of {len(payload)} bytes exceeds the limit "
                    f"of {self.max_request_bytes}"
                )
            bulk = self._admit(len(payload))  # before copying it out of Zenoh, too
            try:
                data = payload.to_bytes()
                try:
                    req = decode_request(data, self.model.spec, self.max_request_bytes)
                except ContractError:
                    rid = _peek_request_id(data)  # so the caller can match the error to it
                    raise
                rid = req.request_id
                del data, payload  # the request's arrays are views of it: they keep it
                try:
                    self._batcher.submit(req.obs, self._replier(
                        query, rid, t0, req.protocol, reply_key or self.infer_key, bulk))
                    bulk = 0  # the replier releases it
                except BusyError as e:
                    raise ContractError(ErrorCode.BUSY, str(e)) from None
                except StoppedError as e:
                    raise ContractError(ErrorCode.UNAVAILABLE, str(e)) from None
            finally:
                self._release(bulk)
        except ContractError as e:
            log.debug("bad request", extra={"code": e.code.value, "field": e.field,
                                            "request_id": rid, "error": e.message})
            self._reply_error(query, e, rid, t0)
        except Exception:  # a fault of ours; the caller still gets an answer
            log.exception("infer callback failed", extra={"request_id": rid})
            self._reply_error(query, ContractError(ErrorCode.INTERNAL, "internal error"), rid, t0)

    def _admit(self, size: int) -> int:
        """Return the bytes a request of `size` holds of the bulk budget (0: not bulk).

        Raises busy when a bulk request would overrun the budget while others hold it.
        """
        if size <= self.full_batch_bytes:
            return 0
        with self._lock:
            if self._bulk_bytes and self._bulk_bytes + size > self.bulk_budget_bytes:
                held = self._bulk_bytes
                self._counts["bulk_busy"] += 1
            else:
                self._bulk_bytes += size
                return size
        raise ContractError(
            ErrorCode.BUSY, f"requests larger than a full batch hold {held} of the "
            f"{self.bulk_budget_bytes} bytes allowed; retry later")

    def _release(self, bulk: int) -> None:
        """Give back a bulk request's share of the budget.

        Once the last has gone and the service is idle, the heap's free pages go back to the system
        (glibc otherwise keeps the megabytes bulk requests and their batches took in its arenas:
        docs/results/2026-12-service-memory-under-flood.md).
        """
        if bulk:
            with self._lock:
                self._bulk_bytes -= bulk
                last = self._bulk_bytes == 0
            if last:
                self._trim_due = True

    def _on_idle(self) -> None:
        """Nothing queued or running: after bulk requests, the heap's free pages go back."""
        if self._trim_due and _MALLOC_TRIM is not None:
            self._trim_due = False
            _MALLOC_TRIM(0)

    def _replier(self, query: zenoh.Query, rid: str, t0: float, protocol: str, key: str,
                 bulk: int = 0):
        version = self.model.model_version

        def done(outputs, error, batch_size: int) -> None:
            try:
                answer(outputs, error)
            finally:
                self._release(bulk)

        def answer(outputs, error) -> None:
            if error is not None:
                if isinstance(error, StoppedError):
                    err = ContractError(ErrorCode.UNAVAILABLE, str(error))
                else:
                    log.error("model run failed", extra={"request_id": rid, "error": repr(error)})
                    err = ContractError(ErrorCode.INTERNAL, f"model run failed: {error!r}"[:300])
                self._reply_error(query, err, rid, t0)
                return
            try:
                delta, std, stop = outputs
                data = encode_response(delta, std, rid, version,
                                       done=None if protocol == "1" else stop, protocol=protocol)
            except Exception as e:  # a model output the wire format refuses (e.g. wrong shape)
                self._reply_error(query, ContractError(
                    ErrorCode.INTERNAL, f"model output cannot be encoded: {e}"[:300]), rid, t0)
                return
            self._count("ok")
            try:
                query.reply(key, data)
            finally:
                query.drop()
                self.metrics.latency.observe(time.perf_counter() - t0)

        return done

    # --- waiting ----------------------------------------------------------------------------

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the service has stopped; True if it did."""
        return self._stopped.wait(timeout_s)


def needs(spec: PolicySpec) -> dict[str, Any]:
    """Return what a client must send and may expect, for the info card.

    The observation keys, the scan memory (L, stride), whether it reads the probe's counts
    (count_rate [B, L], protocol 3), whether `done` comes back, and the camera and probe the
    model assumes (None: any).
    """
    return {
        "observation": list(spec.obs_keys),
        "history_length": spec.history_length,
        "history_stride": spec.history_stride,
        "count_input": spec.count_input,
        "stop_output": spec.stop_output,
        "camera_K": None if spec.camera_K is None else [list(r) for r in spec.camera_K],
        "standoff_m": spec.standoff_m,
        "height": spec.height,
        "width": spec.width,
    }


def _peek_request_id(data: bytes) -> str:
    """Return the request_id in a safetensors header's metadata, or "" (never raises)."""
    try:
        (n,) = struct.unpack("<Q", data[:8])
        if n > MAX_HEADER_BYTES:
            return ""
        rid = json.loads(data[8 : 8 + n])["__metadata__"]["request_id"]
        return rid[:MAX_ID_CHARS] if isinstance(rid, str) else ""
    except Exception:
        return ""


