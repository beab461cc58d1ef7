"""service.server: queries over Zenoh get the model's answer or a structured error, always."""

from __future__ import annotations

import json
import threading
import urllib.request

import numpy as np
import pytest
import safetensors.numpy

from gammapilot.client import NoServiceError, PolicyClient, ServerError, spec_from_info
from gammapilot.contract.spec import PolicySpec, example_observation
from gammapilot.contract.wire import decode_response, encode_request
from gammapilot.service.config import ServiceConfig
from gammapilot.service.server import PolicyService, ServiceStartError
from tests.onnx_fixtures import MODEL_VERSION, reference_done, reference_outputs, write_policy_model
from tests.service_fixtures import (
    WAIT_S,
    batch,
    endpoint,
    free_port,
    gated_service,
    observation,
    wait_until,
)

K = ((100.0, 0.0, 64.0), (0.0, 100.0, 64.0), (0.0, 0.0, 1.0))
MEMORY = PolicySpec(history_length=4, history_stride=5, stop_output=True, camera_K=K,
                    standoff_m=0.03)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


def config(model_path, port, **kw) -> ServiceConfig:
    kw.setdefault("metrics_port", 0)
    return ServiceConfig(model=str(model_path), listen=(endpoint(port),), ort_intra_threads=1, **kw)


@pytest.fixture(scope="module")
def running(model_path):
    port = free_port()
    with (
        PolicyService(config(model_path, port, metrics_port=free_port())) as svc,
        PolicyClient(connect=endpoint(port), timeout_s=3.0) as client,
    ):
        client.wait_ready(10)
        yield svc, client


def raw_request(obs: dict, metadata: dict | None = None) -> bytes:
    meta = {"protocol": "1", "kind": "request", "request_id": "r1"}
    meta.update(metadata or {})
    return safetensors.numpy.save(
        {k: np.ascontiguousarray(v) for k, v in obs.items()}, metadata=meta
    )


def test_prediction_equals_the_model_output(running):
    _, client = running
    obs = observation(seed=5)
    pred = client.predict(obs)
    ref_delta, ref_std = reference_outputs(obs)
    np.testing.assert_allclose(pred.delta, ref_delta[0], atol=1e-6)
    np.testing.assert_allclose(pred.std, ref_std[0], atol=1e-7)
    assert pred.model_version == MODEL_VERSION and pred.latency_s > 0


def test_batched_request_returns_one_row_per_sample(running):
    _, client = running
    obs = batch(5, seed=2)
    pred = client.predict_batch(obs)
    np.testing.assert_allclose(pred.delta, reference_outputs(obs)[0], atol=1e-6)


def test_info_is_a_model_card_with_counters(running):
    svc, client = running
    client.predict(observation())
    card = client.info()
    assert card["model_version"] == MODEL_VERSION
    assert card["spec"]["height"] == 128 and card["spec"]["action_horizon"] == 10
    assert card["metadata"]["gammapilot.model_version"] == MODEL_VERSION
    assert card["instance"] == svc.config.instance
    assert card["counters"]["ok"] >= 1 and card["uptime_s"] > 0
    assert card["keys"]["infer"] == "gammapilot/default/policy/infer"


def _obs_with(key, value):
    obs = batch(1)
    obs[key] = value
    return obs


BAD_REQUESTS = {
    "garbage bytes": (b"\x00\x01not a message", "malformed", ""),
    "empty payload": (b"", "malformed", ""),
    "json instead of safetensors": (b'{"rgb": [1, 2, 3]}', "malformed", ""),
    "protocol version 4": (raw_request(batch(1), {"protocol": "4"}), "bad_version", "protocol"),
    "history to a model without memory": (
        raw_request(example_observation(1, 128, 128, history_length=4), {"protocol": "2"}),
        "unknown_field",
        "history",
    ),
    "a response sent as request": (
        raw_request(batch(1), {"kind": "response"}),
        "malformed",
        "kind",
    ),
    "missing mask": (
        raw_request({k: v for k, v in batch(1).items() if k != "mask"}),
        "missing_field",
        "mask",
    ),
    "extra tensor": (
        raw_request({**batch(1), "lidar": np.zeros(3, np.float32)}),
        "unknown_field",
        "lidar",
    ),
    "depth as float64": (
        raw_request(_obs_with("depth", np.zeros((1, 128, 128)))),
        "bad_dtype",
        "depth",
    ),
    "rgb of another size": (
        raw_request(_obs_with("rgb", np.zeros((1, 64, 64, 3), np.uint8))),
        "bad_shape",
        "rgb",
    ),
    "NaN in pose": (
        raw_request(_obs_with("pose", np.full((1, 7), np.nan, np.float32))),
        "non_finite",
        "pose",
    ),
    "mask value 7": (
        raw_request(_obs_with("mask", np.full((1, 128, 128), 7, np.uint8))),
        "bad_value",
        "mask",
    ),
    "depth in millimetres": (
        raw_request(_obs_with("depth", np.full((1, 128, 128), 100.0, np.float32))),
        "bad_value",
        "depth",
    ),
}


@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_bad_request_gets_a_structured_error_naming_the_field(running, case):
    _, client = running
    payload, code, field = BAD_REQUESTS[case]
    with pytest.raises(ServerError) as info:
        client.send_raw(payload)
    assert info.value.code == code
    assert info.value.field == field
    assert info.value.error.message
    client.predict(observation())  # and the service still serves


def test_oversized_payload_is_refused_as_too_large(model_path):
    port = free_port()
    with (
        PolicyService(config(model_path, port, max_request_bytes=100_000)),
        PolicyClient(connect=endpoint(port), timeout_s=3.0) as client,
    ):
        client.wait_ready(10)
        with pytest.raises(ServerError) as info:
            client.send_raw(encode_request(batch(1)))  # ~131 kB
        assert info.value.code == "too_large"


def test_full_queue_answers_busy_immediately(model_path):
    port = free_port()
    cfg = config(model_path, port, workers=1, max_batch=1, queue_bound=1)
    svc = gated_service(cfg)
    with svc, PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client:
        client.wait_ready(10)
        outcomes: list[str] = []
        lock = threading.Lock()

        def call():
            try:
                client.predict(observation())
                result = "ok"
            except ServerError as e:
                result = e.code
            with lock:
                outcomes.append(result)

        running, waiting = (threading.Thread(target=call) for _ in range(2))
        running.start()
        wait_until(lambda: svc.entered == 1, "the first request inside the model")
        waiting.start()
        wait_until(lambda: svc.card()["queue_depth"] == 1, "the second request queued")
        for _ in range(4):  # the queue is full: refused at once, while the model is held
            call()
        assert outcomes == ["busy"] * 4
        svc.gate.set()
        running.join(WAIT_S)
        waiting.join(WAIT_S)
        assert sorted(outcomes) == ["busy"] * 4 + ["ok"] * 2
        assert client.info()["counters"]["busy"] == 4


def test_concurrent_requests_are_micro_batched(model_path):
    port = free_port()
    cfg = config(model_path, port, workers=1, max_batch=8, queue_bound=64)
    svc = gated_service(cfg)
    with svc, PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client:
        client.wait_ready(10)
        preds = {}

        def call(i):
            preds[i] = client.predict(observation(seed=i))

        threads = [threading.Thread(target=call, args=(i,)) for i in range(9)]
        threads[0].start()
        wait_until(lambda: svc.entered == 1, "the first request inside the model")
        for t in threads[1:]:
            t.start()
        wait_until(lambda: svc.card()["queue_depth"] == 8, "eight requests queued behind it")
        svc.gate.set()
        for t in threads:
            t.join(WAIT_S)
        counts = svc.counts()
        assert len(preds) == 9 and counts["samples"] == 9
        assert counts["batches"] == 2  # the eight that queued behind the first shared a call
        for i, pred in preds.items():
            np.testing.assert_allclose(
                pred.delta, reference_outputs(observation(seed=i))[0][0], atol=1e-6
            )


def test_metrics_endpoint_counts_requests_by_status(model_path):
    port, mport = free_port(), free_port()
    with (
        PolicyService(config(model_path, port, metrics_port=mport)),
        PolicyClient(connect=endpoint(port), timeout_s=3.0) as client,
    ):
        client.wait_ready(10)
        for _ in range(3):
            client.predict(observation())
        with pytest.raises(ServerError):
            client.send_raw(b"junk")
        text = urllib.request.urlopen(f"http://127.0.0.1:{mport}/metrics", timeout=5).read()
    text = text.decode()
    assert 'gammapilot_requests_total{status="ok"} 3.0' in text
    assert 'gammapilot_requests_total{status="malformed"} 1.0' in text
    assert "gammapilot_request_latency_seconds_count 4.0" in text
    assert "gammapilot_batch_size_count 3.0" in text
    assert f'model_version="{MODEL_VERSION}"' in text
    assert "gammapilot_queue_depth 0.0" in text
    assert "gammapilot_requests_in_flight 0.0" in text
    assert "gammapilot_up 1.0" in text


def test_two_replicas_share_a_namespace_and_either_serves(model_path):
    p1, p2 = free_port(), free_port()
    a = PolicyService(config(model_path, p1, instance="replica-a")).start()
    # replica b joins the network through a; the client knows both endpoints
    b = PolicyService(
        ServiceConfig(
            model=str(model_path),
            listen=(endpoint(p2),),
            connect=(endpoint(p1),),
            instance="replica-b",
            metrics_port=0,
            ort_intra_threads=1,
        )
    ).start()
    try:
        with PolicyClient(connect=[endpoint(p1), endpoint(p2)], timeout_s=3.0) as client:
            client.wait_ready(10)
            wait_until(lambda: client.replicas() == ["replica-a", "replica-b"], "both replicas")
            for i in range(10):
                client.predict(observation(seed=i))
            # each query reached one replica, not both
            assert a.counts()["ok"] + b.counts()["ok"] == 10
            a.stop()
            for i in range(5):
                client.predict(observation(seed=i))
            assert b.counts()["ok"] >= 5
            wait_until(lambda: client.replicas() == ["replica-b"], "a's token gone")
    finally:
        a.stop()
        b.stop()


def test_stop_finishes_queries_in_flight_and_drops_the_token(model_path):
    port = free_port()
    cfg = config(model_path, port, workers=1, max_batch=1, instance="draining")
    svc = gated_service(cfg).start()
    with PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client:
        client.wait_ready(10)
        wait_until(lambda: client.replicas() == ["draining"], "the replica's token")
        results = []

        def call(i):
            results.append(client.predict(observation(seed=i)))

        threads = [threading.Thread(target=call, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
        wait_until(lambda: svc.entered == 1 and svc.card()["queue_depth"] == 2,
                   "one request running, two queued")
        stopped = []
        stopper = threading.Thread(target=lambda: stopped.append(svc.stop()))
        stopper.start()
        wait_until(lambda: not svc.card()["accepting"], "the service refusing new queries")
        svc.gate.set()  # only now may the three accepted queries finish
        stopper.join(WAIT_S)
        for t in threads:
            t.join(WAIT_S)
        assert stopped == [True]
        assert len(results) == 3
        assert svc.counts()["ok"] == 3
        wait_until(lambda: client.replicas() == [], "the token dropped")
        with pytest.raises(NoServiceError):
            client.predict(observation(), timeout_s=0.3)


def test_listen_endpoint_in_use_is_a_start_error(model_path):
    port = free_port()
    with PolicyService(config(model_path, port)):
        second = PolicyService(config(model_path, port))
        with pytest.raises(ServiceStartError, match="Address already in use"):
            second.start()


def test_metrics_port_in_use_is_a_start_error(model_path):
    mport = free_port()
    with (
        PolicyService(config(model_path, free_port(), metrics_port=mport)),
        pytest.raises(ServiceStartError, match=f"metrics endpoint 127.0.0.1:{mport}"),
    ):
        PolicyService(config(model_path, free_port(), metrics_port=mport)).start()


def test_card_is_json_serialisable_before_any_request(model_path):
    svc = PolicyService(config(model_path, free_port()))
    with svc:
        card = json.loads(json.dumps(svc.card()))
    assert card["counters"] == {"ok": 0, "error": 0, "busy": 0, "bulk_busy": 0, "samples": 0,
                                "batches": 0}


# --- protocol 2: scan memory and the learned stop -------------------------------------------


@pytest.fixture(scope="module")
def memory_running(tmp_path_factory):
    path = write_policy_model(tmp_path_factory.mktemp("mm") / "memory.onnx", spec=MEMORY)
    port = free_port()
    with (
        PolicyService(config(path, port)) as svc,
        PolicyClient(connect=endpoint(port), timeout_s=3.0) as client,
    ):
        client.wait_ready(10)
        yield svc, client


def hist_obs(n=1, seed=0, length=4):
    return example_observation(n, 128, 128, seed, history_length=length)


def test_v2_round_trip_carries_history_in_and_done_out(memory_running):
    _, client = memory_running
    obs = hist_obs(3, seed=7)
    pred = client.predict_batch(obs)
    np.testing.assert_allclose(pred.delta, reference_outputs(obs)[0], atol=1e-6)
    np.testing.assert_allclose(pred.done, reference_done(obs), atol=1e-6)
    # the history reached the model: the example came 2 mm per entry from the left, so
    # pose - mean(history) = 5 mm in x, times the fixture's gain 0.5
    still = {**obs, "history": np.repeat(obs["pose"][:, None], 4, axis=1)}
    pred0 = client.predict_batch(still)
    np.testing.assert_allclose(pred.delta - pred0.delta, [[0.0025, 0, 0, 0, 0, 0, 0]] * 3,
                               atol=1e-6)
    np.testing.assert_allclose(pred0.done, 0.5, atol=1e-6)
    np.testing.assert_allclose(pred.done, 1 / (1 + np.exp(-1.0)), atol=1e-6)
    one = client.predict({k: v[0] for k, v in obs.items()})
    assert isinstance(one.done, float) and abs(one.done - pred.done[0]) < 1e-6


def test_v2_reply_holds_done_in_protocol_2(memory_running):
    _, client = memory_running
    obs = hist_obs(2, seed=1)
    res = decode_response(client.send_raw(encode_request(obs, request_id="m1")))
    assert (res.protocol, res.request_id, res.model_version) == ("2", "m1", MODEL_VERSION)
    assert res.done.shape == (2,)
    np.testing.assert_allclose(res.done, reference_done(obs), atol=1e-6)


MEMORY_BAD_REQUESTS = {
    "protocol 1 without history": (raw_request(batch(1)), "missing_field", "history"),
    "protocol 2 without history": (
        raw_request(batch(1), {"protocol": "2"}), "missing_field", "history"),
    "protocol 1 with history": (raw_request(hist_obs()), "unknown_field", "history"),
    "history of 3 entries for L = 4": (
        raw_request(hist_obs(length=3), {"protocol": "2"}), "bad_shape", "history"),
    "NaN in history": (
        raw_request({**hist_obs(), "history": np.full((1, 4, 7), np.nan, np.float32)},
                    {"protocol": "2"}),
        "non_finite",
        "history",
    ),
    "history as float64": (
        raw_request({**hist_obs(), "history": hist_obs()["history"].astype(np.float64)},
                    {"protocol": "2"}),
        "bad_dtype",
        "history",
    ),
}


@pytest.mark.parametrize("case", list(MEMORY_BAD_REQUESTS))
def test_memory_model_refuses_requests_without_a_valid_history(memory_running, case):
    _, client = memory_running
    payload, code, field = MEMORY_BAD_REQUESTS[case]
    with pytest.raises(ServerError) as info:
        client.send_raw(payload)
    assert (info.value.code, info.value.field) == (code, field)
    assert info.value.error.request_id == "r1"
    if case == "protocol 1 without history":
        assert "[B, 4, 7]" in info.value.error.message
        assert "protocol 2" in info.value.error.message
    if case == "history of 3 entries for L = 4":
        assert "[1, 4, 7]" in info.value.error.message
    assert client.predict_batch(hist_obs()).done.shape == (1,)  # and it still serves


def test_v1_request_to_a_memoryless_model_is_answered_in_protocol_1(running):
    _, client = running
    obs = batch(2, seed=3)
    res = decode_response(client.send_raw(raw_request(obs)))
    assert (res.protocol, res.request_id, res.done) == ("1", "r1", None)
    np.testing.assert_allclose(res.delta, reference_outputs(obs)[0], atol=1e-6)
    res2 = decode_response(client.send_raw(raw_request(obs, {"protocol": "2"})))
    assert res2.protocol == "2" and res2.done is None
    np.testing.assert_array_equal(res2.delta, res.delta)
    assert client.predict(observation()).done is None


def test_a_stop_model_answers_done_in_protocol_2_and_not_in_1(tmp_path):
    spec = PolicySpec(stop_output=True)
    path = write_policy_model(tmp_path / "stop.onnx", spec=spec)
    port = free_port()
    with (
        PolicyService(config(path, port)),
        PolicyClient(connect=endpoint(port), timeout_s=3.0) as client,
    ):
        client.wait_ready(10)
        old = decode_response(client.send_raw(raw_request(batch(2))))
        new = decode_response(client.send_raw(raw_request(batch(2), {"protocol": "2"})))
        one = client.predict(observation())
    assert old.protocol == "1" and old.done is None
    assert new.protocol == "2"
    np.testing.assert_allclose(new.done, [0.5, 0.5], atol=1e-6)  # no history: sigmoid(0)
    np.testing.assert_array_equal(new.delta, old.delta)
    assert one.done == pytest.approx(0.5, abs=1e-6)


def test_info_card_says_what_to_send(memory_running, running):
    card = memory_running[1].info()
    assert card["protocol"] == "3" and card["protocols"] == ["1", "2", "3"]
    assert card["needs"] == {
        "observation": ["rgb", "depth", "mask", "pose", "history"],
        "history_length": 4,
        "history_stride": 5,
        "count_input": False,
        "stop_output": True,
        "camera_K": [list(r) for r in K],
        "standoff_m": 0.03,
        "height": 128,
        "width": 128,
    }
    assert spec_from_info(card) == MEMORY
    plain = running[1].info()["needs"]
    assert plain["observation"] == ["rgb", "depth", "mask", "pose"]
    assert (plain["history_length"], plain["stop_output"], plain["camera_K"]) == (0, False, None)


def test_the_default_request_limit_is_four_largest_batches_of_the_models_spec(model_path):
    from gammapilot.contract.wire import default_request_limit, request_bytes

    port = free_port()
    with (
        PolicyService(config(model_path, port, max_batch=8)) as svc,
        PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client,
    ):
        client.wait_ready(10)
        limit = client.info()["max_request_bytes"]
        assert limit == svc.max_request_bytes == default_request_limit(svc.model.spec, 8)
        assert limit == 4 * request_bytes(svc.model.spec, 8) < 5 * 1024 * 1024  # not 64 MiB
        assert len(encode_request(batch(32))) <= limit  # four full batches fit in one request
        assert client.predict_batch(batch(32)).delta.shape == (32, 7)
        with pytest.raises(ServerError) as info:
            client.predict_batch(batch(40))
        assert info.value.code == "too_large"
        assert client.info()["bulk_budget_bytes"] == 2 * limit  # the derived bulk budget


def test_bulk_requests_beyond_the_budget_get_busy_while_full_batches_still_queue(model_path):
    port = free_port()
    cfg = config(model_path, port, workers=1, max_batch=1, bulk_budget_bytes=300_000)
    svc = gated_service(cfg)
    two = batch(2)  # more than one full batch (max_batch 1): bulk, about 262 KB
    assert svc.full_batch_bytes < len(encode_request(two)) < 300_000 < 2 * len(encode_request(two))
    with svc, PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client:
        client.wait_ready(10)
        answers: dict[str, object] = {}

        def call(name, obs):
            try:
                answers[name] = client.predict_batch(obs).delta.shape
            except ServerError as e:
                answers[name] = e.code

        held = threading.Thread(target=call, args=("bulk", two))
        held.start()
        wait_until(lambda: svc.entered == 1, "the bulk request inside the model")
        with pytest.raises(ServerError) as info:  # a second one would overrun the budget
            client.predict_batch(batch(2, 1))
        assert info.value.code == "busy" and "larger than a full batch" in info.value.error.message
        small = threading.Thread(target=call, args=("small", batch(1)))
        small.start()  # one observation is not bulk: it queues behind the held request
        wait_until(lambda: svc.card()["queue_depth"] == 1, "the small request queued")
        svc.gate.set()
        held.join(WAIT_S)
        small.join(WAIT_S)
        assert answers == {"bulk": (2, 7), "small": (1, 7)}
        counters = client.info()["counters"]
        assert counters["bulk_busy"] == 1 and counters["busy"] == 1
        assert client.predict_batch(batch(2, 2)).delta.shape == (2, 7)  # the budget came back


def test_direct_callback_and_inline_services_give_the_models_answer(model_path):
    obs = batch(3, 4)
    want = reference_outputs(obs)[0]
    for kw in ({"direct_callback": True}, {"inline_when_idle": True}):
        port = free_port()
        with PolicyService(config(model_path, port, **kw)) as svc, \
                PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client:
            client.wait_ready(10)
            np.testing.assert_allclose(client.predict_batch(obs).delta, want, rtol=1e-5,
                                       atol=1e-6)
            with pytest.raises(ServerError) as info:
                client.send_raw(b"\x00garbage")
            assert info.value.code == "malformed"
            assert svc.card()["batching"]["inline_when_idle"] is kw.get("inline_when_idle", False)
        assert (svc._batcher.inlined > 0) is kw.get("inline_when_idle", False)
