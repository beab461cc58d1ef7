"""docker/Dockerfile.service: the image builds offline from a wheelhouse, runs as non-root
without torch, answers good and bad requests, reports healthy, and stops cleanly.

Needs a Docker engine (tests/docker_fixtures.py finds it: DOCKER_HOST from the environment or
from runs/ci-docker.env, written by .ci/setup-docker.sh). Skips only when no engine answers and
CI is not set; in CI a missing engine fails.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from gammapilot.client import PolicyClient, ServerError
from tests.docker_fixtures import docker
from tests.onnx_fixtures import MODEL_VERSION, reference_outputs, write_policy_model
from tests.service_fixtures import REPO, endpoint, free_port, observation

pytestmark = [pytest.mark.docker, pytest.mark.slow]


@pytest.fixture(scope="module")
def engine(docker_engine):
    return docker_engine


@pytest.fixture(scope="module")
def image(service_image):
    return service_image  # its id (tests/conftest.py builds it once per session)


@pytest.fixture()
def container(engine, image, tmp_path):
    env, _ = engine
    models = tmp_path / "models"
    write_policy_model(models / "policy.onnx")
    models.chmod(0o755)  # the container's user is not root
    (models / "policy.onnx").chmod(0o644)
    port, mport = free_port(), free_port()
    name = f"gammapilot-test-{port}"
    health = f"gammapilot health --quiet --connect {endpoint(port)} --timeout 2"
    docker(
        env,
        "run",
        "-d",
        "--name",
        name,
        "--network",
        "host",
        "-v",
        f"{models}:/models:ro",
        "--health-cmd",
        health,
        "--health-interval",
        "1s",
        "--health-retries",
        "3",
        "--health-start-period",
        "30s",
        image,
        "--model",
        "/models/policy.onnx",
        "--listen",
        endpoint(port),
        "--metrics-port",
        str(mport),
    )
    try:
        yield name, port, mport
    finally:
        docker(env, "rm", "-f", name, check=False)


def test_container_serves_good_and_bad_requests_and_is_healthy(engine, container):
    env, _ = engine
    name, port, mport = container
    with PolicyClient(connect=endpoint(port), timeout_s=5.0) as client:
        card = client.wait_ready(60)
        assert card["model_version"] == MODEL_VERSION
        obs = observation(seed=4)
        pred = client.predict(obs)
        np.testing.assert_allclose(pred.delta, reference_outputs(obs)[0][0], atol=1e-6)
        with pytest.raises(ServerError) as info:
            client.predict(observation(size=32))
        assert info.value.code == "bad_shape" and info.value.field == "rgb"
        with pytest.raises(ServerError) as info:
            client.send_raw(b"\xff" * 100)
        assert info.value.code == "malformed"
        assert client.predict(obs).model_version == MODEL_VERSION

    deadline = time.monotonic() + 60
    status = ""
    while time.monotonic() < deadline:
        status = docker(env, "inspect", "-f", "{{.State.Health.Status}}", name).stdout.strip()
        if status == "healthy":
            break
        time.sleep(0.5)
    assert status == "healthy"
    assert (
        docker(env, "exec", name, "gammapilot", "health", "--connect", endpoint(port)).returncode
        == 0
    )
    assert docker(env, "exec", name, "id", "-u").stdout.strip() != "0"
    probe = ("import importlib.util as u; "
             "print(u.find_spec('torch'), u.find_spec('gammapilot.client'))")
    assert docker(env, "exec", name, "python", "-c", probe).stdout.split() == ["None", "None"]
    metrics = docker(
        env,
        "exec",
        name,
        "python",
        "-c",
        f"import urllib.request as r; print(r.urlopen("
        f"'http://127.0.0.1:{mport}/metrics').read().decode())",
    ).stdout
    assert 'gammapilot_requests_total{status="ok"} 2.0' in metrics
    assert 'gammapilot_requests_total{status="bad_shape"} 1.0' in metrics

    docker(env, "stop", "-t", "20", name, timeout=60)
    assert docker(env, "inspect", "-f", "{{.State.ExitCode}}", name).stdout.strip() == "0"
    logs = docker(env, "logs", name).stderr.splitlines()
    records = [json.loads(line) for line in logs if line.strip()]  # every line is JSON
    assert records[-1]["msg"] == "service stopped" and records[-1]["drained"] is True


def test_container_with_a_missing_model_exits_nonzero_with_one_line(engine, image, tmp_path):
    env, _ = engine
    empty = tmp_path / "empty"
    empty.mkdir(mode=0o755)
    proc = docker(
        env,
        "run",
        "--rm",
        "--network",
        "host",
        "-v",
        f"{empty}:/models:ro",
        image,
        "--model",
        "/models/policy.onnx",
        "--metrics-port",
        "0",
        check=False,
        timeout=120,
    )
    assert proc.returncode == 1
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines == ["gammapilot serve: error: model file /models/policy.onnx does not exist"]


def test_dockerfile_defaults_to_python_slim_and_runs_as_a_non_root_user():
    text = (Path(REPO) / "docker" / "Dockerfile.service").read_text()
    assert "ARG BASE_IMAGE=python:3.11-slim" in text
    assert "USER gammapilot" in text and "HEALTHCHECK" in text and "--no-index" in text


def test_the_image_serves_the_shipped_policy_without_a_model_flag(engine, image):
    from gammapilot.models import shipped_model
    from gammapilot.service.model import PolicyModel

    env, _ = engine
    port = free_port()
    name = f"gammapilot-shipped-{port}"
    docker(env, "run", "-d", "--name", name, "--network", "host", image, "--listen",
           endpoint(port), "--metrics-port", "0")
    try:
        with PolicyClient(connect=endpoint(port), timeout_s=10.0) as client:
            card = client.wait_ready(90)
        assert card["model_version"] == PolicyModel(shipped_model()).model_version
        records = [json.loads(line) for line in docker(env, "logs", name).stderr.splitlines()
                   if line.strip()]
        assert any(r.get("model_name") == "scan-v1" and "shipped" in r["msg"] for r in records)
    finally:
        docker(env, "rm", "-f", name, check=False)
