"""client.policy_client: predictions, typed errors within the timeout, recovery after restarts."""

from __future__ import annotations

import time

import numpy as np
import pytest

from client import (
    NoServiceError,
    PolicyClient,
    PolicyClientError,
    ServerError,
    ServiceTimeoutError,
)
from contract.errors import ContractError
from service.config import ServiceConfig
from service.server import PolicyService
from tests.onnx_fixtures import MODEL_VERSION, write_policy_model
from tests.service_fixtures import batch, endpoint, free_port, observation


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


class SlowService(PolicyService):
    def _run_model(self, obs):
        time.sleep(1.0)
        return super()._run_model(obs)


def test_predict_returns_one_action_and_predict_batch_one_per_sample(model_path):
    port = free_port()
    with service(model_path, port), PolicyClient(connect=endpoint(port)) as client:
        client.wait_ready(10)
        one = client.predict(observation())
        many = client.predict_batch(batch(3))
    assert one.delta.shape == (7,) and one.std.shape == (7,)
    assert many.delta.shape == (3, 7) and many.model_version == MODEL_VERSION
    assert one.request_id != many.request_id


def test_predict_refuses_a_batch():
    with (
        PolicyClient(connect=endpoint(free_port())) as client,
        pytest.raises(ValueError, match="predict_batch"),
    ):
        client.predict(batch(2))


def test_invalid_observation_fails_locally_before_sending():
    with PolicyClient(connect=endpoint(free_port()), timeout_s=5.0) as client:
        obs = observation()
        obs["pose"] = np.full(7, np.inf, np.float32)
        t0 = time.monotonic()
        with pytest.raises(ContractError) as info:
            client.predict(obs)
        assert info.value.field == "pose" and info.value.code.value == "non_finite"
        assert time.monotonic() - t0 < 1.0  # not a network timeout


def test_no_service_raises_no_service_error_within_the_timeout():
    with PolicyClient(connect=endpoint(free_port()), timeout_s=0.5) as client:
        t0 = time.monotonic()
        with pytest.raises(NoServiceError, match="no service answered"):
            client.predict(observation())
        assert 0.4 <= time.monotonic() - t0 < 2.0
        with pytest.raises(NoServiceError):
            client.wait_ready(timeout_s=0.5)


def test_slow_service_raises_service_timeout_error(model_path):
    port = free_port()
    svc = SlowService(
        ServiceConfig(model=str(model_path), listen=(endpoint(port),), metrics_port=0)
    )
    with svc, PolicyClient(connect=endpoint(port), timeout_s=0.3) as client:
        client.wait_ready(10)
        t0 = time.monotonic()
        with pytest.raises(ServiceTimeoutError):
            client.predict(observation())
        assert time.monotonic() - t0 < 1.0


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
