"""client.policy_client: predictions, typed errors within the timeout, recovery after restarts."""

from __future__ import annotations

import collections
import threading
import time

import numpy as np
import pytest

from gammapilot.client import (
    NoServiceError,
    PolicyClient,
    PolicyClientError,
    ServerError,
    ServiceTimeoutError,
)
from gammapilot.client.policy_client import Prediction, spec_from_info
from gammapilot.contract.errors import ContractError
from gammapilot.contract.spec import PolicySpec, example_observation
from gammapilot.service.config import ServiceConfig
from gammapilot.service.server import PolicyService
from tests.onnx_fixtures import MODEL_VERSION, reference_done, reference_outputs, write_policy_model
from tests.service_fixtures import (
    WAIT_S,
    batch,
    endpoint,
    free_port,
    gated_service,
    observation,
    serve_process,
    wait_until,
)

# What a call that fails locally or by its own timeout must stay well under: a network timeout
# of the 30 s the clients below are given. A bound, not a timing window.
FAR_S = 10.0


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


def service(model_path, port, **kw) -> PolicyService:
    return PolicyService(
        ServiceConfig(
            model=str(model_path),
            listen=(endpoint(port),),
            metrics_port=0,
            ort_intra_threads=1,
            **kw,
        )
    )


def test_predict_returns_one_action_and_predict_batch_one_per_sample(model_path):
    port = free_port()
    with service(model_path, port), PolicyClient(connect=endpoint(port)) as client:
        client.wait_ready(10)
        one = client.predict(observation())
        many = client.predict_batch(batch(3))
    assert one.delta.shape == (7,) and one.std.shape == (7,)
    assert many.delta.shape == (3, 7) and many.model_version == MODEL_VERSION
    assert one.request_id != many.request_id
    assert one.done is None and many.done is None  # the fixture has no learned stop


def test_predict_refuses_a_batch():
    with (
        PolicyClient(connect=endpoint(free_port())) as client,
        pytest.raises(ValueError, match="predict_batch"),
    ):
        client.predict(batch(2))


def test_invalid_observation_fails_locally_before_sending():
    with PolicyClient(connect=endpoint(free_port()), timeout_s=30.0) as client:
        obs = observation()
        obs["pose"] = np.full(7, np.inf, np.float32)
        t0 = time.monotonic()
        with pytest.raises(ContractError) as info:
            client.predict(obs)
        assert info.value.field == "pose" and info.value.code.value == "non_finite"
        assert time.monotonic() - t0 < FAR_S  # not the network timeout


def test_no_service_raises_no_service_error_within_the_timeout():
    with PolicyClient(connect=endpoint(free_port()), timeout_s=0.5) as client:
        t0 = time.monotonic()
        with pytest.raises(NoServiceError, match="no service answered"):
            client.predict(observation())
        # the budget is used up (the client retries until then), and no more than that
        assert 0.45 <= time.monotonic() - t0 < FAR_S
        with pytest.raises(NoServiceError):
            client.wait_ready(timeout_s=0.5)


def test_slow_service_raises_service_timeout_error(model_path):
    port = free_port()
    svc = gated_service(
        ServiceConfig(model=str(model_path), listen=(endpoint(port),), metrics_port=0)
    )
    with svc, PolicyClient(connect=endpoint(port), timeout_s=0.3) as client:
        client.wait_ready(10)
        t0 = time.monotonic()
        try:
            with pytest.raises(ServiceTimeoutError):
                client.predict(observation())  # the model is held until after the timeout
            assert time.monotonic() - t0 < FAR_S
            # the request reached the model (on a loaded machine, maybe after the timeout)
            wait_until(lambda: svc.entered == 1, "the request reaching the model")
        finally:
            svc.gate.set()


def test_server_error_carries_the_structured_error(model_path):
    port = free_port()
    with service(model_path, port), PolicyClient(connect=endpoint(port)) as client:
        client.wait_ready(10)
        with pytest.raises(ServerError) as info:
            client.predict(observation(size=64))
    err = info.value
    assert err.code == "bad_shape" and err.field == "rgb"
    assert "128, 128, 3]" in err.error.message and len(err.error.request_id) == 32
    assert isinstance(err, PolicyClientError)


def test_context_manager_closes_the_session():
    with PolicyClient(connect=endpoint(free_port())) as client:
        pass
    with pytest.raises(PolicyClientError, match="closed"):
        client.info()


def test_client_started_before_the_service_and_kept_across_a_restart(model_path):
    port = free_port()
    with PolicyClient(connect=endpoint(port), timeout_s=1.0) as client:
        with service(model_path, port, instance="first"):
            assert client.wait_ready(15)["instance"] == "first"
            client.predict(observation())
        with pytest.raises(NoServiceError):
            client.predict(observation(), timeout_s=0.3)
        with service(model_path, port, instance="second"):
            assert client.wait_ready(15)["instance"] == "second"
            assert client.predict(observation()).delta.shape == (7,)


def test_timeout_must_be_positive():
    with pytest.raises(ValueError, match="timeout_s"):
        PolicyClient(timeout_s=0)


MEMORY = PolicySpec(height=32, width=32, history_length=3, history_stride=2, stop_output=True,
                    camera_K=((40.0, 0, 16.0), (0, 40.0, 16.0), (0, 0, 1.0)), standoff_m=0.03)


def test_memory_model_history_goes_through_and_done_comes_back(tmp_path):
    path = write_policy_model(tmp_path / "memory.onnx", spec=MEMORY)
    port = free_port()
    with service(path, port), PolicyClient(connect=endpoint(port), timeout_s=3.0) as client:
        client.wait_ready(10)
        spec = client.model_spec()
        obs = example_observation(4, spec.height, spec.width, seed=3,
                                  history_length=spec.history_length)
        many = client.predict_batch(obs)
        one = client.predict({k: v[2] for k, v in obs.items()})
        with pytest.raises(ServerError) as info:
            client.predict({k: v[0] for k, v in obs.items() if k != "history"})
    assert spec == MEMORY and spec.camera_K[0][0] == 40.0
    assert many.done.shape == (4,) and many.done.dtype == np.float32
    np.testing.assert_allclose(many.done, reference_done(obs), atol=1e-6)
    np.testing.assert_allclose(many.delta, reference_outputs(obs)[0], atol=1e-6)
    # history of 3 entries, 2 mm apart, the last 2 mm behind: pose - mean = 4 mm in x
    np.testing.assert_allclose(many.done, 1 / (1 + np.exp(-200 * 0.004)), atol=1e-5)
    assert isinstance(one.done, float) and one.done == pytest.approx(float(many.done[2]))
    np.testing.assert_allclose(one.delta, many.delta[2], atol=1e-6)
    assert (info.value.code, info.value.field) == ("missing_field", "history")


def test_client_with_the_model_spec_checks_history_locally():
    with PolicyClient(connect=endpoint(free_port()), timeout_s=30.0, spec=MEMORY) as client:
        obs = {k: v[0] for k, v in example_observation(1, 32, 32, history_length=2).items()}
        t0 = time.monotonic()
        with pytest.raises(ContractError) as info:
            client.predict(obs)
        assert (info.value.code.value, info.value.field) == ("bad_shape", "history")
        assert time.monotonic() - t0 < FAR_S


def test_spec_from_info_needs_a_valid_spec():
    assert spec_from_info({"spec": MEMORY.to_dict()}) == MEMORY
    with pytest.raises(PolicyClientError, match="no 'spec'"):
        spec_from_info({"model_version": "x"})
    with pytest.raises(PolicyClientError, match="not valid"):
        spec_from_info({"spec": {"height": 0}})


def test_prediction_done_defaults_to_none():
    p = Prediction(np.zeros(7), np.zeros(7), "m", 0.001, "r")
    assert p.done is None


def test_two_replicas_share_the_load_and_one_killed_leaves_the_other_serving_the_rest(
    model_path,
):
    p1, p2 = free_port(), free_port()
    obs = observation(seed=5)
    want = reference_outputs(obs)[0][0]
    threads_n = 4
    lock = threading.Lock()
    with (
        serve_process(model_path, p1, "--instance", "replica-a", "--ort-threads", "1") as a,
        serve_process(model_path, p2, "--instance", "replica-b", "--ort-threads", "1",
                      "--connect", endpoint(p1)),
        PolicyClient(connect=[endpoint(p1), endpoint(p2)], timeout_s=5.0) as client,
    ):
        wait_until(lambda: client.known_replicas() == ["replica-a", "replica-b"],
                   "both replicas' tokens", 30)
        served: collections.Counter[str | None] = collections.Counter()
        wrong = []

        def share(n: int) -> None:
            for _ in range(n):
                pred = client.predict(obs)
                if not np.allclose(pred.delta, want, atol=1e-6):
                    wrong.append(pred.replica)
                with lock:
                    served[pred.replica] += 1

        pool = [threading.Thread(target=share, args=(250,)) for _ in range(threads_n)]
        for t in pool:
            t.start()
        for t in pool:
            t.join(120)
        assert sum(served.values()) == 1000 and not wrong
        assert 350 <= served["replica-a"] <= 650 and 350 <= served["replica-b"] <= 650, served

        # Now kill replica a (SIGKILL: no goodbye) while the four threads keep asking.
        outcomes: list[tuple[float, str]] = []  # (start, replica that answered or the error)
        stop = threading.Event()

        def loop() -> None:
            while not stop.is_set():
                t0 = time.monotonic()
                try:
                    pred = client.predict(obs)
                    kind = str(pred.replica)
                    if not np.allclose(pred.delta, want, atol=1e-6):
                        kind = "wrong"
                except PolicyClientError as e:
                    kind = type(e).__name__
                with lock:
                    outcomes.append((t0, kind))

        def answered_by(name: str, since: float = 0.0) -> int:
            with lock:
                return sum(k == name and t >= since for t, k in outcomes)

        pool = [threading.Thread(target=loop) for _ in range(threads_n)]
        for t in pool:
            t.start()
        try:
            wait_until(lambda: answered_by("replica-a") >= 50, "a serving before the kill", 30)
            a.kill()
            a.wait(10)
            killed = time.monotonic()
            wait_until(lambda: answered_by("replica-b", killed) >= 300, "b serving the rest", 60)
        finally:
            stop.set()
            for t in pool:
                t.join(30)
        after = collections.Counter(k for t, k in outcomes if t >= killed)
        lost = collections.Counter(k for _, k in outcomes if not k.startswith("replica-"))
    # what began after the kill went to b; at most the requests in flight at the kill failed
    assert set(after) == {"replica-b"}, after
    assert sum(lost.values()) <= threads_n and "wrong" not in lost, lost
    print(f"\nsplit of 1000: {dict(served)}; after the kill: {dict(after)}; lost: {dict(lost)}")


def test_a_replica_that_answers_with_an_error_keeps_its_turn(model_path):
    port = free_port()
    with (
        service(model_path, port, instance="only"),
        PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client,
    ):
        wait_until(lambda: client.known_replicas() == ["only"], "the replica's token")
        with pytest.raises(ServerError):
            client.predict(observation(size=64))  # refused by the replica: still an answer
        assert client.predict(observation()).replica == "only"  # not skipped to the shared key
    with PolicyClient(connect=endpoint(port), timeout_s=0.5, spread=False) as plain:
        assert plain.known_replicas() == []


def test_submit_sends_now_and_its_result_is_what_predict_answers(model_path):
    port = free_port()
    svc = gated_service(
        ServiceConfig(model=str(model_path), listen=(endpoint(port),), metrics_port=0)
    )
    with svc, PolicyClient(connect=endpoint(port), timeout_s=30.0) as client:
        client.wait_ready(WAIT_S)
        svc.gate.set()
        want = client.predict(observation(seed=3))
        svc.gate.clear()
        pending = client.submit(observation(seed=3))
        # out before anyone waits: the service holds it at the gate while the caller works
        wait_until(lambda: svc.entered == 2, "the submitted request reaching the model")
        svc.gate.set()
        got = pending.result()
        assert pending.result() is got
        assert np.array_equal(got.delta, want.delta) and np.array_equal(got.std, want.std)
        assert got.delta.shape == (7,) and got.done is None and got.latency_s > 0
        with pytest.raises(ValueError, match="one observation"):
            client.submit(batch(2))
    with pytest.raises(PolicyClientError, match="closed"):
        client.submit(observation())


def test_replicas_and_their_keys_follow_the_liveliness_tokens():
    import zenoh

    from gammapilot.contract import keys

    class Token:  # what a liveliness sample tells _on_alive
        def __init__(self, name, kind):
            self.key_expr, self.kind = keys.alive_key("default", name), kind

    with PolicyClient(connect=endpoint(free_port())) as client:
        for name in ("r2", "r1", "r3"):
            client._on_alive(Token(name, zenoh.SampleKind.PUT))
        client._on_alive(Token("r2", zenoh.SampleKind.DELETE))
        assert client.known_replicas() == ["r1", "r3"]
        picked = {client._pick(()) for _ in range(4)}  # none released: the counts alternate
        assert picked == {(r, keys.replica_infer_key("default", r)) for r in ("r1", "r3")}
        assert client._pick({"r1", "r3"}) == (None, None)
        client._on_alive(Token("r2", zenoh.SampleKind.PUT))  # back, under the same name
        assert client._pick({"r1", "r3"}) == ("r2", keys.replica_infer_key("default", "r2"))
