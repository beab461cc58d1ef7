"""service.router: `gammapilot router` routes queries and liveliness between replicas in client
mode and a policy client that know only the router."""

from __future__ import annotations

import collections
import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

from gammapilot.client import PolicyClient
from gammapilot.service.config import ServiceConfig
from gammapilot.service.health import HealthCheckError, fetch_card
from gammapilot.service.router import ZenohRouter
from gammapilot.service.server import PolicyService, ServiceStartError
from tests.onnx_fixtures import reference_outputs, write_policy_model
from tests.service_fixtures import REPO, WAIT_S, endpoint, free_port, observation, wait_until


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


def replica(model_path, router: str, name: str) -> PolicyService:
    return PolicyService(ServiceConfig(model=str(model_path), mode="client", connect=(router,),
                                       listen=(), instance=name, metrics_port=0,
                                       ort_intra_threads=1))


def listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
        return True
    except OSError:
        return False


def test_replicas_and_a_client_that_know_only_the_router_share_the_work(model_path):
    port = free_port()
    router = subprocess.Popen(
        [sys.executable, "-m", "gammapilot", "router", "--listen", endpoint(port)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        wait_until(lambda: listening(port) or router.poll() is not None, "the router up", 30)
        assert router.poll() is None, router.stderr.read()[-2000:]
        a = replica(model_path, endpoint(port), "via-router-a").start()
        b = replica(model_path, endpoint(port), "via-router-b").start()
        try:
            with PolicyClient(connect=endpoint(port), timeout_s=WAIT_S) as client:
                wait_until(lambda: client.known_replicas() == ["via-router-a", "via-router-b"],
                           "both replicas seen through the router", 30)
                obs = observation(seed=2)
                served = collections.Counter()
                for _ in range(40):
                    pred = client.predict(obs)
                    np.testing.assert_allclose(pred.delta, reference_outputs(obs)[0][0],
                                               atol=1e-6)
                    served[pred.replica] += 1
        finally:
            a.stop()
            b.stop()
        assert served == {"via-router-a": 20, "via-router-b": 20}  # in turn, one at a time
        assert a.counts()["ok"] == 20 and b.counts()["ok"] == 20
        router.send_signal(signal.SIGTERM)
        assert router.wait(30) == 0, router.stderr.read()[-2000:]
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()


def test_a_replicas_own_health_check_does_not_pass_on_its_siblings_answer(model_path):
    """compose.yaml checks each replica through the router: `health --instance` counts only
    that replica's card (without it, policy-b answering kept a frozen policy-a healthy)."""
    port = free_port()
    with ZenohRouter([endpoint(port)]):
        a = replica(model_path, endpoint(port), "health-a").start()
        b = replica(model_path, endpoint(port), "health-b").start()
        try:
            via = [endpoint(port)]
            wait_until(lambda: _answers(via, "health-a") == "health-a"
                       and _answers(via, "health-b") == "health-b",
                       "both replicas answer info through the router", 30)
            assert fetch_card(via, instance="health-b", timeout_s=WAIT_S)["instance"] == "health-b"
            b.stop()
            # any replica: health-a, once the router has dropped health-b's queryable
            wait_until(lambda: _answers(via, None) == "health-a", "health-a answers alone", 30)
            with pytest.raises(HealthCheckError, match="no replica 'health-b' answered"):
                fetch_card(via, instance="health-b", timeout_s=1.0)
            assert fetch_card(via, instance="health-a", timeout_s=WAIT_S)["instance"] == "health-a"
        finally:
            a.stop()
            b.stop()


def _answers(via: list[str], instance: str | None) -> str | None:
    """The instance whose card answered (None: no answer)."""
    try:
        return fetch_card(via, instance=instance, timeout_s=1.0)["instance"]
    except HealthCheckError:
        return None


def test_a_router_on_a_port_in_use_is_a_start_error():
    port = free_port()
    with ZenohRouter([endpoint(port)]) as first:
        assert first.zid
        with pytest.raises(ServiceStartError, match="cannot open the router"):
            ZenohRouter([endpoint(port)]).start()
    with pytest.raises(ValueError, match="listen"):
        ZenohRouter([])
