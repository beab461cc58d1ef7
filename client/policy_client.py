"""PolicyClient: ask a gammapilot inference service for an action over Zenoh.

    with PolicyClient(connect=["tcp/127.0.0.1:7447"]) as client:
        client.wait_ready()
        pred = client.predict(obs)          # obs: rgb, depth, mask, pose (one observation)
        pose_next = apply_delta(obs["pose"], pred.delta)

A model with scan memory also needs `history` [L, 7] in the observation (L and the stride from
`client.model_spec()`), a model that reads the probe's counts `count_rate` [L] beside it
(contract.spec.count_rates), and a model with a learned stop answers `pred.done` in [0, 1].
A request goes out in wire version 2, or 3 when it carries count_rate (the lowest that carries
it: contract.wire.request_protocol), so a client that sends no count_rate works against a
service that speaks only versions 1 and 2.
`client.submit(obs)` sends without waiting; its `result()` waits for the same Prediction (a
closed loop works while the service computes).

The client opens a Zenoh peer session that connects to the given endpoints (a service replica
or a router) and reconnects by itself, so a restarted service is used again without a new
client. Every call ends within `timeout_s` with a result or a typed exception.

Several replicas share the load: the client follows their liveliness tokens and sends each
request to one replica's own key, the one with the fewest requests outstanding from this
client (ties in turn, round robin). A replica that does not answer (gone, shutting down) is
skipped for a second and the request goes to the next, then to the shared key (Zenoh's choice),
until the timeout.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Collection, Mapping, Sequence
from typing import Any

import numpy as np
import zenoh

from gammapilot.common.zenoh_config import DEFAULT_CONNECT, ZenohSettings
from gammapilot.contract import keys
from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.spec import DONE_KEY, PolicySpec
from gammapilot.contract.wire import (
    DEFAULT_MAX_BYTES,
    ErrorReply,
    decode_error,
    decode_response_parts,
    encode_request,
    new_request_id,
)

_RETRY_PAUSE_S = 0.02  # between attempts while no replica is reachable
_SKIP_S = 1.0  # a replica that did not answer is left out this long (its token may linger)


def _ndim(a: Any) -> int:
    """Return np.ndim(a), an array's own ndim read directly (np.ndim is a Python-level call)."""
    return a.ndim if type(a) is np.ndarray else np.ndim(a)


class PolicyClientError(RuntimeError):
    """Base of the client's errors."""


class ServiceTimeoutError(PolicyClientError):
    """A service took the request but did not answer within the timeout."""


class NoServiceError(PolicyClientError):
    """No service answered on the key within the timeout (none running or none reachable)."""


class ServerError(PolicyClientError):
    """The service answered with a structured error; `.error` holds code, field and message."""

    def __init__(self, error: ErrorReply) -> None:
        self.error = error
        where = f" [{error.field}]" if error.field else ""
        super().__init__(f"{error.code}{where}: {error.message}")

    @property
    def code(self) -> str:
        """The error's code (contract.errors.ErrorCode value)."""
        return self.error.code

    @property
    def field(self) -> str:
        """The observation field the error names ("" when none)."""
        return self.error.field


@dataclasses.dataclass(frozen=True)
class Prediction:
    """The policy's answer.

    delta: p_{t+N} - p_t in the camera frame [m, quaternion delta], float32 [7] for `predict`,
    [B, 7] for `predict_batch`; std: its predicted standard deviation, same shape and units;
    latency_s: the round trip measured by the client [s]; done: the learned stop, the model's
    probability in [0, 1] that the scan is complete - a float for `predict`, float32 [B] for
    `predict_batch`, None when the model has no learned stop; replica: the instance that
    answered.
    """

    delta: np.ndarray
    std: np.ndarray
    model_version: str
    latency_s: float
    request_id: str
    done: float | np.ndarray | None = None
    replica: str | None = None  # the instance that answered (None: via the shared key)

    @classmethod
    def _of(cls, delta: np.ndarray, std: np.ndarray, model_version: str, latency_s: float,
            request_id: str, done: float | np.ndarray | None, replica: str | None
            ) -> Prediction:
        """Build Prediction(...) as the frozen dataclass's __init__ builds it, but faster.

        The fields are set in one update of the instance's __dict__ instead of one
        object.__setattr__ each (one is built per request; the class has no __post_init__ to
        skip).
        """
        pred = object.__new__(cls)
        pred.__dict__.update(delta=delta, std=std, model_version=model_version,
                             latency_s=latency_s, request_id=request_id, done=done,
                             replica=replica)
        return pred


@dataclasses.dataclass(frozen=True)
class _Sent:
    """A request under way: what PolicyClient.submit sent and where."""

    rid: str
    obs: Mapping[str, np.ndarray]
    payload: bytes
    key: str
    replica: str | None
    replies: Any  # the Zenoh query's reply channel
    deadline: float  # time.monotonic
    budget: float  # s
    t0: float  # time.perf_counter at sending


class PendingPrediction:
    """A request PolicyClient.submit sent: `result()` waits for its Prediction.

    It waits once; later calls give the same Prediction or raise the same error.
    """

    def __init__(self, client: PolicyClient, sent: _Sent) -> None:
        self._client, self._sent = client, sent
        self._pred: Prediction | None = None
        self._error: BaseException | None = None

    def result(self) -> Prediction:
        """Return what predict would have returned (latency: from sending to the answer read)."""
        if self._error is not None:
            raise self._error
        if self._pred is None:
            try:
                self._pred = self._client._finish(self._sent)
            except Exception as e:
                self._error = e
                raise
        return self._pred


def spec_from_info(info: Mapping[str, Any]) -> PolicySpec:
    """Return the model's PolicySpec from its info card (`PolicyClient.info()`).

    Image size, horizon, scan memory (history_length, history_stride), learned stop, camera_K,
    standoff_m. Raises PolicyClientError when the card has no valid spec.

    Args:
        info: The card `PolicyClient.info()` returns (JSON object).
    """
    raw = info.get("spec") if isinstance(info, Mapping) else None
    if not isinstance(raw, Mapping):
        raise PolicyClientError("the model card has no 'spec' object")
    try:
        return PolicySpec.from_dict(raw)
    except (TypeError, ValueError) as e:
        raise PolicyClientError(f"the model card's spec is not valid: {e}") from None


class PolicyClient:
    """Client of the inference service on namespace `namespace`; thread-safe; a context manager.

    `connect`: Zenoh endpoints of a replica or a router. `timeout_s`: the most a call may take
    [s]. `spec`: checks observations locally before sending (default: shape-agnostic checks;
    the service checks against its model's spec either way). `spread`: send requests to the
    replicas' own keys in turn (False: always the shared key, Zenoh's nearest replica).
    `zenoh_settings`: the session's settings (common.zenoh_config: --zenoh-config, TLS; their
    endpoints, where given, replace `connect`).
    """

    def __init__(
        self,
        connect: Sequence[str] | str = DEFAULT_CONNECT,
        namespace: str = keys.DEFAULT_NAMESPACE,
        timeout_s: float = 2.0,
        multicast_scouting: bool = False,
        spec: PolicySpec | None = None,
        max_response_bytes: int = DEFAULT_MAX_BYTES,
        spread: bool = True,
        zenoh_settings: ZenohSettings | None = None,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        connect = (connect,) if isinstance(connect, str) else tuple(connect)
        settings = zenoh_settings or ZenohSettings()
        if multicast_scouting:
            settings = settings.replace(multicast_scouting=True)
        conf = settings.build("peer", (), connect)  # ValueError: one line
        self.connect = tuple(settings.endpoints((), connect)[1])
        self.namespace = keys.check_chunk(namespace, "namespace")
        self.timeout_s = float(timeout_s)
        self.spec = spec
        self.max_response_bytes = int(max_response_bytes)
        self._infer_key = keys.infer_key(namespace)
        self._info_key = keys.info_key(namespace)
        self.spread = bool(spread)
        self._lock = threading.Lock()
        # replicas whose liveliness tokens are up -> their own infer key (built once, not per
        # request), and their names in order (sorted when one comes or goes, not per pick)
        self._live: dict[str, str] = {}
        self._order: tuple[str, ...] = ()
        self._outstanding: dict[str, int] = {}  # this client's requests in flight per replica
        self._skip_until: dict[str, float] = {}
        self._turn = 0
        self._alive_sub = None
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise PolicyClientError(
                f"cannot open a Zenoh session to {list(self.connect)}: {e}"
            ) from None
        if self.spread:
            self._alive_sub = self._session.liveliness().declare_subscriber(
                keys.alive_key(self.namespace), self._on_alive, history=True
            )

    # --- lifecycle --------------------------------------------------------------------------

    def close(self) -> None:
        """Close the Zenoh session (and the liveliness subscriber); later calls fail."""
        if self._session is not None:
            if self._alive_sub is not None:
                self._alive_sub.undeclare()
                self._alive_sub = None
            self._session.close()
            self._session = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- calls ------------------------------------------------------------------------------

    def predict(self, obs: Mapping[str, np.ndarray], timeout_s: float | None = None) -> Prediction:
        """Predict the action for one observation.

        Args:
            obs: One observation: rgb uint8 [H, W, 3], depth float32 [H, W] [m], mask uint8
                [H, W], pose float32 [7] (position [m], camera frame), history [L, 7] for a
                model with scan memory, and count_rate [L] [counts/s] for one that reads the
                probe's counts.
            timeout_s: The most the call may take [s]; None: the client's timeout_s.

        Returns:
            A Prediction: delta/std [7] (translation [m]), done a float (or None).
        """
        if _ndim(obs.get("pose")) != 1:
            raise ValueError("predict takes one observation (pose [7]); use predict_batch")
        return self._predict(obs, timeout_s, single=True)

    def predict_batch(
        self, obs: Mapping[str, np.ndarray], timeout_s: float | None = None
    ) -> Prediction:
        """Predict the actions for a batch of observations.

        Sent in protocol 2, history included when the observation has it, or in protocol 3 when
        it carries count_rate (`contract.wire.request_protocol`). Raises ContractError
        (a ValueError) for an observation that breaks the spec, before anything is sent;
        ServerError, ServiceTimeoutError or NoServiceError otherwise.

        Args:
            obs: A batch: the keys of `predict` with a leading B axis on every key (history
                [B, L, 7] with scan memory, count_rate [B, L] with count input).
            timeout_s: The most the call may take [s]; None: the client's timeout_s.

        Returns:
            A Prediction: delta/std [B, 7] (translation [m]), done [B] (or None).
        """
        return self._predict(obs, timeout_s, single=False)

    def _predict(self, obs: Mapping[str, np.ndarray], timeout_s: float | None, single: bool
                 ) -> Prediction:
        rid = new_request_id()
        payload = encode_request(obs, request_id=rid, spec=self.spec)
        t0 = time.perf_counter()
        data, replica = self._call(self._infer_key, payload, timeout_s, spread=self.spread)
        return self._prediction(data, rid, obs, time.perf_counter() - t0, replica, single)

    def submit(self, obs: Mapping[str, np.ndarray], timeout_s: float | None = None
               ) -> PendingPrediction:
        """Send one observation now and return at once.

        The PendingPrediction's `result()` waits for the answer and gives what `predict` would
        have (raising what it raises), so the caller can work while the service computes. The
        request goes where predict's would; a replica that does not answer is left for the next,
        then the shared key, as predict does.

        Args:
            obs: One observation, as for `predict`.
            timeout_s: The most the request may take from its sending [s]; None: the client's
                timeout_s.
        """
        if _ndim(obs.get("pose")) != 1:
            raise ValueError("submit takes one observation (pose [7])")
        if self._session is None:
            raise PolicyClientError("the client is closed")
        rid = new_request_id()
        payload = encode_request(obs, request_id=rid, spec=self.spec)
        budget = self.timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + budget
        t0 = time.perf_counter()
        replica, key = self._pick(()) if self.spread else (None, None)
        key = key or self._infer_key
        try:
            replies = self._session.get(key, payload=payload, timeout=budget)
        except BaseException:
            if replica is not None:
                self._release(replica, True)
            raise
        return PendingPrediction(self, _Sent(rid, obs, payload, key, replica, replies, deadline,
                                             budget, t0))

    def _finish(self, sent: _Sent) -> Prediction:
        """Return the answer to a submitted request (PendingPrediction.result)."""
        answered = False
        try:
            data = self._replies(sent.replies, sent.key, sent.budget)
            answered = data is not None
        except ServerError:
            answered = True
            raise
        finally:
            if sent.replica is not None:
                self._release(sent.replica, answered)
        replica = sent.replica
        if data is None:  # no answer there (gone, shutting down): on as predict goes on
            data, replica = self._call(self._infer_key, sent.payload, None, spread=self.spread,
                                       deadline=sent.deadline, budget=sent.budget)
        return self._prediction(data, sent.rid, sent.obs, time.perf_counter() - sent.t0, replica,
                                single=True)

    def _prediction(self, data: bytes, rid: str, obs: Mapping[str, np.ndarray], latency: float,
                    replica: str | None, single: bool) -> Prediction:
        """Decode and check the response to request `rid`.

        Batched, or `single` (one observation sent: delta/std [7], done a float).
        """
        try:  # the arrays and fields alone: a Response would be built only to be taken apart
            arrays, res_id, model_version, _ = decode_response_parts(
                data, max_bytes=self.max_response_bytes)
        except ContractError as e:
            raise PolicyClientError(f"the service sent an invalid response: {e}") from None
        if res_id != rid:
            raise PolicyClientError(f"response is for request {res_id!r}, expected {rid!r}")
        delta, std, done = arrays["delta"], arrays["std"], arrays.get(DONE_KEY)
        sent = 1 if single else int(np.asarray(obs["pose"]).reshape(-1, 7).shape[0])
        if delta.shape[0] != sent:
            raise PolicyClientError(
                f"response holds {delta.shape[0]} predictions for {sent} observations"
            )
        if single:
            return Prediction._of(delta[0], std[0], model_version, latency, rid,
                                  None if done is None else float(done[0]), replica)
        return Prediction._of(delta, std, model_version, latency, rid, done, replica)

    def info(self, timeout_s: float | None = None) -> dict[str, Any]:
        """Return the model card of a replica: ONNX metadata, spec, version, uptime, counters.

        Args:
            timeout_s: The most the call may take [s]; None: the client's timeout_s.
        """
        data, _ = self._call(self._info_key, None, timeout_s)
        try:
            card = json.loads(data)
        except ValueError:
            raise PolicyClientError("the info reply is not JSON") from None
        if not isinstance(card, dict):
            raise PolicyClientError("the info reply is not a JSON object")
        return card

    def model_spec(self, timeout_s: float | None = None) -> PolicySpec:
        """Return the served model's PolicySpec, from a replica's info card (see `spec_from_info`).

        Args:
            timeout_s: The most the call may take [s]; None: the client's timeout_s.
        """
        return spec_from_info(self.info(timeout_s))

    def send_raw(self, payload: bytes, timeout_s: float | None = None) -> bytes:
        """Send hand-made bytes to the infer key and return the raw response bytes.

        For testing a service (or another language's encoder) with arbitrary payloads; raises
        ServerError with the service's structured error like `predict_batch`.

        Args:
            payload: The request message, as bytes.
            timeout_s: The most the call may take [s]; None: the client's timeout_s.
        """
        return self._call(self._infer_key, bytes(payload), timeout_s)[0]

    def replicas(self, timeout_s: float = 0.5) -> list[str]:
        """Return the instance names of the replicas whose liveliness tokens this client sees.

        Args:
            timeout_s: How long to collect liveliness replies [s].
        """
        prefix = keys.alive_key(self.namespace, None)[:-1]
        names = set()
        for reply in self._session.liveliness().get(
            keys.alive_key(self.namespace), timeout=timeout_s
        ):
            if reply.ok is not None:
                names.add(str(reply.ok.key_expr).removeprefix(prefix))
        return sorted(names)

    def known_replicas(self) -> list[str]:
        """Return the replicas this client currently spreads requests over.

        From their liveliness tokens; empty with spread=False.
        """
        with self._lock:
            return list(self._order)

    def wait_ready(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Block until a replica answers `info`; return its card. Raises NoServiceError.

        Args:
            timeout_s: How long to wait for an answer [s].
        """
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                return self.info(timeout_s=max(0.05, min(left, self.timeout_s)))
            except (NoServiceError, ServiceTimeoutError):
                if time.monotonic() >= deadline:
                    raise NoServiceError(
                        f"no service answered on {self._info_key} via {list(self.connect)} "
                        f"within {timeout_s} s"
                    ) from None

    # --- transport --------------------------------------------------------------------------

    def _on_alive(self, sample: zenoh.Sample) -> None:
        """Track replicas: PUT, one came up; DELETE, it went away (on Zenoh's callback thread)."""
        name = keys.instance_of(sample.key_expr)
        try:
            key = keys.replica_infer_key(self.namespace, name)
        except ValueError:  # no replica can have that name: the token is none of ours
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live[name] = key
                self._skip_until.pop(name, None)
            else:
                self._live.pop(name, None)
            self._order = tuple(sorted(self._live))

    def _pick(self, tried: Collection[str]) -> tuple[str | None, str | None]:
        """Pick the live replica with the fewest requests of ours outstanding: (name, infer key).

        Not in `tried`, not skipped, in turn among equals; (None, None) when there is none. The
        pick is counted as outstanding until `_release`.
        """
        now = time.monotonic()
        with self._lock:
            best, low = [], None  # one pass over the names in order (per request: no sorts)
            for r in self._order:
                if r in tried or self._skip_until.get(r, 0.0) > now:
                    continue
                n = self._outstanding.get(r, 0)
                if low is None or n < low:
                    best, low = [r], n
                elif n == low:
                    best.append(r)
            if not best:
                return None, None
            self._turn += 1
            chosen = best[self._turn % len(best)]
            self._outstanding[chosen] = low + 1
            return chosen, self._live[chosen]

    def _release(self, replica: str, answered: bool) -> None:
        with self._lock:
            self._outstanding[replica] -= 1
            if not answered:
                self._skip_until[replica] = time.monotonic() + _SKIP_S

    def _call(
        self, key: str, payload: bytes | None, timeout_s: float | None, spread: bool = False,
        deadline: float | None = None, budget: float | None = None,
    ) -> tuple[bytes, str | None]:
        """Run one query: return (reply bytes, the replica that answered or None).

        With `spread`, to the chosen replica's own key first, then the others', then the shared
        key; retried while no replica is reachable or a replica is shutting down. `deadline`
        (time.monotonic) and `budget` [s]: a query already under way (submit), else timeout_s
        from now.
        """
        if self._session is None:
            raise PolicyClientError("the client is closed")
        if deadline is None or budget is None:
            budget = self.timeout_s if timeout_s is None else float(timeout_s)
            deadline = time.monotonic() + budget
        while True:
            tried: set[str] = set()
            while spread:
                replica, target = self._pick(tried)
                if replica is None:
                    break
                tried.add(replica)
                answered = False  # a structured error is an answer too; silence is not
                try:
                    data = self._query(target, payload, deadline, budget)
                    answered = data is not None
                except ServerError:
                    answered = True
                    raise
                finally:
                    self._release(replica, answered)
                if data is not None:
                    return data, replica
            data = self._query(key, payload, deadline, budget)
            if data is not None:
                return data, None
            if time.monotonic() + _RETRY_PAUSE_S >= deadline:
                raise NoServiceError(
                    f"no service answered on {key} via {list(self.connect)} within {budget} s"
                )
            time.sleep(_RETRY_PAUSE_S)

    def _query(self, key: str, payload: bytes | None, deadline: float, budget: float):
        """Return the ok reply's bytes, or None when nothing answered or the replica is closing.

        None means the request did not run: try again. Raises ServiceTimeoutError when a replica
        took the query but did not answer in time, ServerError for the service's own errors.
        """
        left = deadline - time.monotonic()
        return self._replies(self._session.get(key, payload=payload, timeout=max(left, 0.001)),
                             key, budget)

    def _replies(self, replies: Any, key: str, budget: float) -> bytes | None:
        """Return the ok reply's bytes among a query's replies (see _query)."""
        got_timeout = False
        for reply in replies:
            ok = reply.ok  # (each read of it builds a Sample)
            if ok is not None:
                return ok.payload.to_bytes()
            raw = reply.err.payload.to_bytes()
            if raw[:1] != b"{":  # Zenoh's own error, not the service's: the query timed out
                got_timeout = True
                continue
            err = decode_error(raw)
            if err.code != ErrorCode.UNAVAILABLE.value:
                raise ServerError(err)
            # a replica shutting down has not run the request: try again (maybe elsewhere)
        if got_timeout:
            raise ServiceTimeoutError(f"no answer on {key} within {budget} s")
        return None
