"""Secure deployment over Zenoh TLS on 127.0.0.1: certificates made by docs/deploy/make-certs.sh
(openssl), the service answering only clients with a certificate of its CA (mutual TLS), a
router enforcing docs/deploy/router-acl.json5 by certificate common name, and service, rollout
and metrics as separate processes over tls/ with mTLS."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from gammapilot.client import NoServiceError, PolicyClient, ServiceTimeoutError
from gammapilot.common.zenoh_config import ZenohSettings
from gammapilot.contract import keys
from gammapilot.contract.spec import PolicySpec
from gammapilot.service.config import ServiceConfig
from gammapilot.service.health import HealthCheckError, fetch_card
from gammapilot.service.router import ZenohRouter
from gammapilot.service.server import PolicyService
from tests.onnx_fixtures import reference_outputs, write_policy_model
from tests.service_fixtures import REPO, WAIT_S, free_port, observation, wait_until

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")
MAKE_CERTS = REPO / "docs" / "deploy" / "make-certs.sh"
ACL = REPO / "docs" / "deploy" / "router-acl.json5"
REFUSED_WAIT_S = 1.0  # how long a refused client tries before it is judged refused


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, Path]:
    """certs/: ca.pem and service, harness, metrics, router certificates; other/: another
    CA's 'intruder' (its CN is harness, so only the CA tells it apart)."""
    root = tmp_path_factory.mktemp("pki")
    for folder, env, names in ((root / "certs", {}, ["service", "harness", "metrics", "router"]),
                               (root / "other", {"CA_NAME": "other"}, ["harness"])):
        out = subprocess.run(["bash", str(MAKE_CERTS), str(folder), *names], capture_output=True,
                             text=True, timeout=60, env={**os.environ, **env})
        assert out.returncode == 0, out.stderr
    return {"certs": root / "certs", "other": root / "other"}


def tls_args(pki, name: str, ca: str = "certs", where: str = "certs") -> list[str]:
    d, c = pki[where], pki[ca]
    return ["--tls-ca", str(c / "ca.pem"), "--tls-cert", str(d / f"{name}.pem"),
            "--tls-key", str(d / f"{name}.key"), "--mtls"]


def tls_fields(pki, name: str, where: str = "certs") -> dict:
    d = pki[where]
    return {"tls_ca": str(pki["certs"] / "ca.pem"), "tls_cert": str(d / f"{name}.pem"),
            "tls_key": str(d / f"{name}.key"), "mtls": True}


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


def gammapilot(*args) -> list[str]:
    return [sys.executable, "-m", "gammapilot", *map(str, args)]


def health(port: int, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run(gammapilot("health", "--connect", f"tls/localhost:{port}", "--timeout",
                                     REFUSED_WAIT_S, *flags), capture_output=True, text=True,
                          timeout=60, cwd=REPO)


def test_the_service_answers_only_clients_with_a_certificate_of_its_ca(pki, model_path):
    port = free_port()
    serve = subprocess.Popen(
        gammapilot("serve", "--model", model_path, "--listen", f"tls/127.0.0.1:{port}",
                   "--metrics-port", "0", "--log-level", "warning", *tls_args(pki, "service")),
        cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        harness = ZenohSettings(connect=(f"tls/localhost:{port}",), **tls_fields(pki, "harness"))
        fetch_card(harness, timeout_s=2.0, wait_s=60.0)  # up, over mutual TLS
        ok = health(port, *tls_args(pki, "harness"))
        assert ok.returncode == 0 and '"healthy": true' in ok.stdout, ok.stderr
        refused = {
            "no certificate": health(port, "--tls-ca", pki["certs"] / "ca.pem"),
            "another CA's certificate": health(port, *tls_args(pki, "harness", ca="certs",
                                                               where="other")),
            "trusting another CA": health(port, *tls_args(pki, "harness", ca="other",
                                                          where="other")),
        }
        for what, out in refused.items():
            assert out.returncode == 1 and "unhealthy: no service answered" in out.stderr, (
                what, out.stderr)
        plain = subprocess.run(gammapilot("health", "--connect", f"tcp/127.0.0.1:{port}",
                                          "--timeout", REFUSED_WAIT_S), capture_output=True,
                               text=True, timeout=60, cwd=REPO)
        assert plain.returncode == 1, "a plain TCP client must not reach a TLS listener"
        # the SDK over mutual TLS: the same answers as in the clear
        with PolicyClient(connect=harness.connect, zenoh_settings=harness) as client:
            client.wait_ready(WAIT_S)
            obs = observation()
            pred = client.predict(obs)
            delta, _ = reference_outputs({k: v[None] for k, v in obs.items()})
            np.testing.assert_allclose(pred.delta, delta[0], atol=1e-5)
        with pytest.raises(HealthCheckError):  # the service stayed up for the good ones only
            fetch_card(ZenohSettings(connect=(f"tls/localhost:{port}",),
                                     tls_ca=str(pki["certs"] / "ca.pem")), timeout_s=0.5)
    finally:
        serve.send_signal(signal.SIGTERM)
        _, err = serve.communicate(timeout=30)
    assert serve.returncode == 0, err[-2000:]


def test_a_router_with_the_documented_access_control(pki, model_path):
    """docs/deploy/router-acl.json5 on a router over mutual TLS: the harness queries the
    policy and publishes telemetry, the metrics client only subscribes; the metrics client's
    query of infer and its publication are refused; a certificate of another CA cannot even
    connect."""
    port = free_port()
    router_at = f"tls/localhost:{port}"
    router = ZenohRouter(settings=ZenohSettings(
        listen=(f"tls/127.0.0.1:{port}",), config_file=str(ACL), **tls_fields(pki, "router")))
    svc_cfg = ServiceConfig(model=str(model_path), mode="client", connect=(router_at,),
                            metrics_port=0, ort_intra_threads=1, **tls_fields(pki, "service"))

    def session(name: str, where: str = "certs"):
        return zenoh.open(ZenohSettings(mode="client", connect=(router_at,),
                                        **tls_fields(pki, name, where)).build())

    with router, PolicyService(svc_cfg):
        harness = ZenohSettings(mode="client", connect=(router_at,),
                                **tls_fields(pki, "harness"))
        with PolicyClient(connect=(router_at,), zenoh_settings=harness) as client:
            client.wait_ready(WAIT_S)
            assert client.predict(observation()).delta.shape == (7,)
            wait_until(lambda: client._live, "the harness seeing the replica's liveliness")
        metrics = ZenohSettings(mode="client", connect=(router_at,),
                                **tls_fields(pki, "metrics"))
        with PolicyClient(connect=(router_at,), zenoh_settings=metrics,
                          timeout_s=REFUSED_WAIT_S) as spy, \
                pytest.raises((NoServiceError, ServiceTimeoutError)):
            spy.predict(observation())  # denied at the router: it goes unanswered
        got: list[tuple[str, bytes]] = []
        lock = threading.Lock()

        def keep(who):
            def cb(sample):
                with lock:
                    got.append((who, sample.payload.to_bytes()))
            return cb

        step = keys.rollout_step_key(run="acl")
        with session("metrics") as m1, session("metrics") as m2, session("harness") as h:
            subs = [m1.declare_subscriber(step, keep("m1")),
                    m2.declare_subscriber(step, keep("m2"))]
            pub = h.declare_publisher(step)
            wait_until(lambda: pub.matching_status.matching, "the harness seeing a subscriber")
            pub.put(b"harness-1")
            m1.put(step, b"metrics-1")  # denied at the router: metrics may only subscribe
            pub.put(b"harness-2")
            wait_until(lambda: {("m1", b"harness-2"), ("m2", b"harness-2")} <= set(got),
                       "both subscribers getting the harness's telemetry")
            for s in subs:
                s.undeclare()
        assert ("m2", b"metrics-1") not in got  # m1 sees its own put locally, m2 never
        with pytest.raises(zenoh.ZError):  # a client-mode session fails to open when refused
            session("harness", where="other")


@pytest.mark.usefixtures("in_sim_cache_dir")
def test_service_rollout_and_metrics_over_mutual_tls(pki, tmp_path, sim_cache_dir):
    size = 32
    model = write_policy_model(tmp_path / "policy.onnx", spec=PolicySpec(height=size, width=size))
    port = free_port()
    out = tmp_path / "report"
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path}
    connect = f"tls/localhost:{port}"
    serve = subprocess.Popen(
        gammapilot("serve", "--model", model, "--listen", f"tls/127.0.0.1:{port}",
                   "--metrics-port", "0", "--log-level", "warning", *tls_args(pki, "service")),
        cwd=REPO, stderr=subprocess.PIPE, text=True, env=env)
    metrics = None
    try:
        fetch_card(ZenohSettings(connect=(connect,), **tls_fields(pki, "harness")),
                   timeout_s=2.0, wait_s=60.0)
        metrics = subprocess.Popen(
            gammapilot("metrics", "--connect", connect, "--expect", "1", "--timeout-s", "240",
                       "--no-video", "--out-dir", out, *tls_args(pki, "metrics")),
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        t0 = time.monotonic()
        rollout = subprocess.run(
            gammapilot("rollout", "--episodes", "1", "--no-references", "--connect", connect,
                       "--require-metrics", "--wait-metrics-s", "60", "--run", "tls",
                       "--no-images", *tls_args(pki, "harness")),
            cwd=sim_cache_dir, capture_output=True, text=True, timeout=240, env=env)
        assert rollout.returncode == 0, rollout.stderr[-2000:]
        _, m_err = metrics.communicate(timeout=max(30.0, 240 - (time.monotonic() - t0)))
        assert metrics.returncode == 0, m_err[-2000:]
    finally:
        if metrics is not None and metrics.poll() is None:
            metrics.kill()
        serve.send_signal(signal.SIGTERM)
        serve.communicate(timeout=30)
    report = json.loads((out / "report.json").read_text())
    (episode,) = report["episodes"]
    assert episode["policy"] == "service" and episode["ticks_received"] == episode["ticks"] > 0
