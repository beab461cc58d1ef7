"""service.server under load, malformed input and a crash: bounded in count and time, loopback.

- 8 concurrent clients for 30 s: no errors, no timeouts, service RSS growth under 50 MB;
- 10,000 hypothesis-made malformed payloads: each one answered with an error, service serves on;
- the service killed (SIGKILL) and restarted while a client loops: clean typed errors within the
  timeout, then the same client object recovers.
"""

from __future__ import annotations

import collections
import json
import struct
import threading
import time

import numpy as np
import pytest
import safetensors.numpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gammapilot.client import NoServiceError, PolicyClient, ServerError, ServiceTimeoutError
from gammapilot.contract.errors import ErrorCode
from gammapilot.contract.wire import SUPPORTED_PROTOCOLS, encode_request
from gammapilot.service.config import ServiceConfig
from gammapilot.service.server import PolicyService
from tests.onnx_fixtures import reference_outputs, write_policy_model
from tests.service_fixtures import (
    batch,
    endpoint,
    free_port,
    observation,
    rss_mb,
    serve_process,
    wait_until,
)

LOAD_CLIENTS = 8
LOAD_SECONDS = 30.0
RSS_GROWTH_LIMIT_MB = 50.0
MALFORMED_EXAMPLES = 10_000


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


@pytest.mark.slow
def test_eight_clients_for_30_s_get_answers_without_errors_or_memory_growth(model_path):
    port = free_port()
    obs = [observation(seed=i) for i in range(LOAD_CLIENTS)]
    expected = [reference_outputs(o)[0][0] for o in obs]
    with serve_process(model_path, port, "--ort-threads", "1") as proc:
        clients = [PolicyClient(connect=endpoint(port), timeout_s=5.0) for _ in range(LOAD_CLIENTS)]
        try:
            for c, o in zip(clients, obs, strict=True):  # warm-up: allocator pools, caches
                for _ in range(50):
                    c.predict(o)
            rss_before = rss_mb(proc.pid)
            counts = collections.Counter()
            failures: list[str] = []
            wrong = []
            stop_at = time.monotonic() + LOAD_SECONDS

            def loop(i: int) -> None:
                while time.monotonic() < stop_at:
                    try:
                        pred = clients[i].predict(obs[i])
                    except Exception as e:  # any failure fails the test; keep the first few
                        failures.append(f"{type(e).__name__}: {e}")
                        counts["failed"] += 1
                        continue
                    if not np.allclose(pred.delta, expected[i], atol=1e-6):
                        wrong.append(i)
                    counts[i] += 1

            threads = [threading.Thread(target=loop, args=(i,)) for i in range(LOAD_CLIENTS)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(LOAD_SECONDS + 30)
            rss_after = rss_mb(proc.pid)
        finally:
            for c in clients:
                c.close()
    total = sum(v for k, v in counts.items() if k != "failed")
    assert failures == [], failures[:5]
    assert wrong == []
    assert all(counts[i] > 0 for i in range(LOAD_CLIENTS))  # every client was served
    assert total >= LOAD_CLIENTS * LOAD_SECONDS  # at least 1 request per client per second
    assert rss_after - rss_before < RSS_GROWTH_LIMIT_MB, (rss_before, rss_after)
    print(
        f"\nload: {total} requests in {LOAD_SECONDS:.0f} s ({total / LOAD_SECONDS:.0f}/s), "
        f"RSS {rss_before:.1f} -> {rss_after:.1f} MiB"
    )


# --- malformed payloads ------------------------------------------------------------------

_VALID = batch(1, seed=7)
_VALID_BYTES = encode_request(_VALID, request_id="fuzz")


def _st_bytes(arrays: dict, meta: dict) -> bytes:
    return safetensors.numpy.save(
        {k: np.ascontiguousarray(v) for k, v in arrays.items()}, metadata=meta
    )


_GOOD_META = {"protocol": "1", "kind": "request", "request_id": "fuzz"}


@st.composite
def broken_observation(draw) -> bytes:
    """A well-formed safetensors message whose content breaks exactly one rule."""
    obs = {k: v.copy() for k, v in _VALID.items()}
    meta = dict(_GOOD_META)
    key = draw(st.sampled_from(sorted(obs)))
    how = draw(
        st.sampled_from(
            ["missing", "extra", "dtype", "shape", "nonfinite", "range", "version", "kind", "id"]
        )
    )
    if how == "missing":
        del obs[key]
    elif how == "extra":
        name = draw(st.text("abcdefghij_", min_size=1, max_size=12).filter(lambda s: s not in obs))
        obs[name] = np.zeros(draw(st.integers(1, 16)), np.float32)
    elif how == "dtype":
        dtype = draw(st.sampled_from([np.float64, np.int32, np.int8, np.float16, np.uint16]))
        if obs[key].dtype == dtype:
            dtype = np.int64
        obs[key] = obs[key].astype(dtype)
    elif how == "shape":
        shape = list(obs[key].shape)
        axis = draw(st.integers(0, len(shape) - 1))
        delta = draw(st.sampled_from([-1, 1, 2]))
        shape[axis] = max(0, shape[axis] + delta) if shape[axis] + delta != 1 or axis else 2
        if shape == list(obs[key].shape):
            shape.append(1)
        obs[key] = np.zeros(shape, obs[key].dtype)
    elif how == "nonfinite":
        k = draw(st.sampled_from(["depth", "pose"]))
        flat = obs[k].reshape(-1)
        flat[draw(st.integers(0, flat.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    elif how == "range":
        which = draw(st.sampled_from(["mask", "depth_neg", "depth_far", "quat"]))
        if which == "mask":
            obs["mask"].reshape(-1)[draw(st.integers(0, 128 * 128 - 1))] = draw(st.integers(2, 255))
        elif which == "depth_neg":
            obs["depth"].reshape(-1)[0] = -draw(st.floats(1e-3, 1e6))
        elif which == "depth_far":
            obs["depth"].reshape(-1)[0] = draw(st.floats(5.01, 1e30))
        else:
            obs["pose"][0, 3:] *= draw(st.sampled_from([0.0, 0.5, 1.2, 10.0]))
    elif how == "version":
        meta["protocol"] = draw(st.text(max_size=8).filter(
            lambda s: s not in SUPPORTED_PROTOCOLS))
    elif how == "kind":
        meta["kind"] = draw(st.text(max_size=10).filter(lambda s: s != "request"))
    else:
        meta["request_id"] = draw(st.text(min_size=129, max_size=200))
    return _st_bytes(obs, meta)


@st.composite
def lying_header(draw) -> bytes:
    """A length prefix that does not fit, or a header that is not the safetensors layout."""
    body = draw(
        st.one_of(
            st.binary(max_size=256),
            st.recursive(
                st.none() | st.booleans() | st.integers() | st.text(max_size=8),
                lambda c: (
                    st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4)
                ),
                max_leaves=12,
            ).map(lambda v: json.dumps(v).encode()),
        )
    )
    n = draw(
        st.one_of(
            st.just(len(body) + draw(st.integers(1, 10**6))),
            st.integers(2**16 + 1, 2**64 - 1),
            st.just(len(body)),
        )
    )
    data = struct.pack("<Q", n) + body
    if data == _VALID_BYTES:  # cannot happen; keeps the strategy honest
        data = data[:-1]
    return data


def malformed_payloads():
    return st.one_of(
        st.binary(max_size=2048),
        st.integers(0, len(_VALID_BYTES) - 1).map(lambda k: _VALID_BYTES[:k]),
        st.tuples(st.integers(8, len(_VALID_BYTES) - 1), st.binary(min_size=1, max_size=64))
        .map(lambda kb: _VALID_BYTES[: kb[0]] + kb[1])  # a valid start, then garbage
        .filter(lambda b: len(b) != len(_VALID_BYTES)),  # (same length could be valid pixels)
        lying_header(),
        broken_observation(),
    )


@pytest.mark.slow
def test_ten_thousand_malformed_payloads_each_get_an_error_and_service_serves_on(model_path):
    port = free_port()
    cfg = ServiceConfig(
        model=str(model_path), listen=(endpoint(port),), metrics_port=0, ort_intra_threads=1
    )
    codes: collections.Counter[str] = collections.Counter()
    with PolicyService(cfg) as svc, PolicyClient(connect=endpoint(port), timeout_s=5.0) as client:
        client.wait_ready(10)

        @settings(
            max_examples=MALFORMED_EXAMPLES,
            deadline=None,
            database=None,
            derandomize=True,
            suppress_health_check=list(HealthCheck),
        )
        @given(payload=malformed_payloads())
        def check(payload: bytes) -> None:
            with pytest.raises(ServerError) as info:
                client.send_raw(payload)
            codes[info.value.code] += 1

        check()
        pred = client.predict(observation(seed=1))
        counts = svc.counts()
    np.testing.assert_allclose(pred.delta, reference_outputs(observation(seed=1))[0][0], atol=1e-6)
    assert sum(codes.values()) >= MALFORMED_EXAMPLES
    assert counts["error"] == sum(codes.values()) and counts["ok"] == 1
    assert set(codes) <= {c.value for c in ErrorCode} - {"internal", "busy", "unavailable"}
    print(f"\nmalformed: {sum(codes.values())} payloads, codes {dict(codes)}")


# --- crash and restart -------------------------------------------------------------------


@pytest.mark.slow
def test_killed_and_restarted_service_gives_clean_errors_then_the_client_recovers(model_path):
    port = free_port()
    timeout_s = 1.0
    obs = observation(seed=3)
    outcomes: list[tuple[float, float, str]] = []  # (start, duration [s], outcome)
    stop = threading.Event()

    def count(kind: str, since: float = 0.0) -> int:
        return sum(k == kind or (kind == "failed" and k != "ok") for t, _, k in list(outcomes)
                   if t >= since)

    with PolicyClient(connect=endpoint(port), timeout_s=timeout_s) as client:

        def loop() -> None:
            while not stop.is_set():
                t0 = time.monotonic()
                try:
                    client.predict(obs)
                    kind = "ok"
                except (NoServiceError, ServiceTimeoutError) as e:
                    kind = type(e).__name__
                except Exception as e:  # anything else is a failure of the test
                    kind = f"unexpected {type(e).__name__}: {e}"
                outcomes.append((t0, time.monotonic() - t0, kind))

        worker = threading.Thread(target=loop)
        try:
            with serve_process(model_path, port) as proc:
                worker.start()
                wait_until(lambda: count("ok") >= 20, "20 answers before the kill", 30)
                kill_at = time.monotonic()
                proc.kill()
                proc.wait(10)
                killed_at = time.monotonic()
            wait_until(lambda: count("failed", killed_at) >= 3, "3 failures after the kill", 30)
            with serve_process(model_path, port):
                restarted_at = time.monotonic()
                wait_until(lambda: count("ok", restarted_at) >= 20, "20 answers after restart",
                           30)
                stop.set()  # before the service goes away again
                worker.join(30)
        finally:
            stop.set()
            worker.join(30)

    kinds = collections.Counter(k for _, _, k in outcomes)
    assert not [k for k in kinds if k.startswith("unexpected")], kinds
    before = [k for t, d, k in outcomes if t + d < kill_at]  # ended before the kill
    assert before and all(k == "ok" for k in before)
    failed = [d for t, d, k in outcomes if k != "ok"]
    assert failed, "the kill went unnoticed"
    # every failure is a typed error that came at the timeout, not Zenoh's 10 s default
    assert max(failed) < timeout_s + 5.0
    first_ok = min((t + d, t) for t, d, k in outcomes if k == "ok" and t > killed_at)
    after = [k for t, _, k in outcomes if t > first_ok[0]]  # begun after the first answer
    assert after and all(k == "ok" for k in after), collections.Counter(after)
    print(f"\nrestart: {dict(kinds)}; first answer {first_ok[1] - restarted_at:+.2f} s after "
          "the new service was ready")
