"""docker/Dockerfile.service: the image builds offline from a wheelhouse, runs as non-root
without torch, answers good and bad requests, reports healthy, and stops cleanly.

Needs a Docker engine: DOCKER_HOST from the environment or from runs/ci-docker.env (written by
.ci/setup-docker.sh, which also names a locally made base image). Skips only when no engine
answers and CI is not set; in CI a missing engine fails.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from client import PolicyClient, ServerError
from tests.onnx_fixtures import MODEL_VERSION, reference_outputs, write_policy_model
from tests.service_fixtures import REPO, endpoint, free_port, observation

pytestmark = [pytest.mark.docker, pytest.mark.slow]
IMAGE = "gammapilot-service:test"


def docker_env() -> tuple[dict[str, str], str]:
    """Environment for the docker CLI and the base image to build on."""
    env = dict(os.environ)
    base = os.environ.get("GAMMAPILOT_BASE_IMAGE", "")
    env_file = REPO / "runs" / "ci-docker.env"
    if env_file.is_file():
        for line in env_file.read_text().splitlines():
            key, _, value = line.partition("=")
            if key == "DOCKER_HOST" and value and "DOCKER_HOST" not in os.environ:
                env["DOCKER_HOST"] = value
            if key == "GAMMAPILOT_BASE_IMAGE" and value and not base:
                base = value
    env["DOCKER_BUILDKIT"] = "0"  # the classic builder needs no buildx plugin
    return env, base or "python:3.11-slim"


def docker(env, *args, timeout=120, check=True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        ["docker", *args], env=env, capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"docker {' '.join(args[:3])} failed: {proc.stderr[-2000:]}")
    return proc


@pytest.fixture(scope="module")
def engine():
    env, base = docker_env()
    ok = (
        shutil.which("docker") is not None
        and subprocess.run(["docker", "info"], env=env, capture_output=True, timeout=30).returncode
        == 0
    )
    if not ok:
        if os.environ.get("CI"):
            pytest.fail("no Docker engine answers (CI is set; .ci/setup-docker.sh should make one)")
        pytest.skip("no Docker engine answers; run .ci/setup-docker.sh to make one")
    return env, base


@pytest.fixture(scope="module")
def image(engine, tmp_path_factory):
    env, base = engine
    ctx = tmp_path_factory.mktemp("ctx")
    subprocess.run(
        [str(REPO / "docker" / "build-wheelhouse.sh"), str(ctx / "wheelhouse")],
        check=True,
        capture_output=True,
        timeout=300,
    )
    docker(
        env,
        "build",
        "-q",
        "-f",
        str(REPO / "docker" / "Dockerfile.service"),
        "--build-arg",
        f"BASE_IMAGE={base}",
        "-t",
        IMAGE,
        str(ctx),
        timeout=600,
    )
    return IMAGE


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
    probe = "import importlib.util as u; print(u.find_spec('torch'), u.find_spec('client'))"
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
