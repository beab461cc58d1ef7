"""docker/compose.yaml run by Debian's `docker-compose` (1.29) against the real engine: the
router and both policy replicas come up healthy, requests through the router are answered by
both replicas (the SDK spreads them), the "rollout" profile's harness finishes its episodes and
the metrics client writes the report, a paused replica fails its own health check while its
sibling answers, and `docker-compose down` leaves no container behind.

Uses the images tests/conftest.py builds from this checkout (shared with tests/test_docker.py),
free ports, a unique project name and namespace, and the tiny fixture model. Skips only when no
engine answers or no docker-compose is on PATH and CI is not set (.ci/setup-docker.sh installs
both). On this project's shared 2-core machine: 8 min with both images in Docker's cache (most
of it `pip download` making the wheelhouses), 13 min when the service image is rebuilt.
"""

from __future__ import annotations

import collections
import json
import os
import shutil
import subprocess
import urllib.request

import numpy as np
import pytest

from gammapilot.client import PolicyClient
from gammapilot.contract.spec import PolicySpec
from gammapilot.service.health import HealthCheckError, fetch_card
from tests.docker_fixtures import docker, missing
from tests.onnx_fixtures import reference_outputs, write_policy_model
from tests.service_fixtures import REPO, endpoint, free_port, observation, wait_until

pytestmark = [pytest.mark.docker, pytest.mark.slow]
COMPOSE = REPO / "docker" / "compose.yaml"
SIZE = 32  # the fixture model's image size: the harness renders at the model's size
REPLICAS = ("policy-a", "policy-b")
UP_S = 120.0  # bound on each wait below (never a timing assertion)


@pytest.fixture(scope="module")
def compose_bin() -> str:
    found = shutil.which("docker-compose")
    if found is None:
        missing("no docker-compose on PATH", "run .ci/setup-docker.sh (apt: docker-compose)")
    return found


@pytest.fixture()
def stack(docker_engine, service_image, harness_image, compose_bin, tmp_path):
    """A Compose project of docker/compose.yaml on free ports; `down` on the way out."""
    env, _ = docker_engine
    models, report = tmp_path / "models", tmp_path / "report"
    write_policy_model(models / "policy.onnx", spec=PolicySpec(height=SIZE, width=SIZE))
    models.chmod(0o755)  # the replicas' user (uid 10001) reads it
    (models / "policy.onnx").chmod(0o644)
    report.mkdir()
    router, metrics_a, metrics_b = free_port(), free_port(), free_port()
    project = f"gpcompose{os.getpid()}x{router}"
    env = {
        **env,
        "GAMMAPILOT_SERVICE_IMAGE": service_image,
        "GAMMAPILOT_HARNESS_IMAGE": harness_image,
        "GAMMAPILOT_MODEL_DIR": str(models),
        "GAMMAPILOT_REPORT_DIR": str(report),
        "GAMMAPILOT_ROUTER_PORT": str(router),
        "GAMMAPILOT_METRICS_PORT_A": str(metrics_a),
        "GAMMAPILOT_METRICS_PORT_B": str(metrics_b),
        "GAMMAPILOT_NAMESPACE": project,
        "GAMMAPILOT_EPISODES": "1",
        "GAMMAPILOT_SUMMARIES": "3",  # service, expert, zero
        "GAMMAPILOT_UID": str(os.getuid()),  # the report is written as the user running this
        "GAMMAPILOT_GID": str(os.getgid()),
    }

    def compose(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        proc = subprocess.run(
            [compose_bin, "--no-ansi", "-p", project, "-f", str(COMPOSE), *args],
            env=env, capture_output=True, text=True, timeout=timeout,
        )
        assert proc.returncode == 0, f"docker-compose {' '.join(args)}: {proc.stderr[-3000:]}"
        return proc

    ports = {"router": router, "policy-a": metrics_a, "policy-b": metrics_b}
    try:
        yield compose, env, project, ports, report
    finally:
        down = subprocess.run(
            [compose_bin, "--no-ansi", "-p", project, "-f", str(COMPOSE), "--profile", "rollout",
             "down", "--remove-orphans", "-t", "20"],
            env=env, capture_output=True, text=True, timeout=300,
        )
        leftover = containers(env, project)
        if leftover:  # a failed down must not leave the engine busy
            docker(env, "rm", "-f", *leftover, check=False)
        assert down.returncode == 0, down.stderr[-3000:]


def containers(env, project: str) -> list[str]:
    """Every container (running or not) of the Compose project."""
    out = docker(env, "ps", "-a", "-q", "--filter",
                 f"label=com.docker.compose.project={project}").stdout
    return out.split()


def state(env, project: str, service: str) -> dict:
    name = f"{project}_{service}_1"
    return json.loads(docker(env, "inspect", "-f", "{{json .State}}", name).stdout)


def prometheus(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def ok_requests(port: int) -> float:
    for line in prometheus(port).splitlines():
        if line.startswith('gammapilot_requests_total{status="ok"}'):
            return float(line.split()[-1])
    return 0.0


# The first test of a session that needs the images builds them (each ~5 min on this shared
# 2-core machine when Docker's layer cache misses; seconds when the code is unchanged).
@pytest.mark.timeout(1800)
def test_compose_file_runs_replicas_router_harness_and_metrics(stack):
    compose, env, project, ports, report = stack

    # 1. Router + two replicas, each healthy by its own check through the router.
    compose("up", "-d")
    for svc in REPLICAS:
        wait_until(lambda svc=svc: state(env, project, svc).get("Health", {}).get("Status")
                   == "healthy", f"{svc} healthy", UP_S)
    assert state(env, project, "router")["Running"]

    # 2. Requests through the router: the SDK spreads them over both replicas.
    before = {svc: ok_requests(ports[svc]) for svc in REPLICAS}  # the health checks ask info
    served = collections.Counter()
    with PolicyClient(connect=endpoint(ports["router"]), namespace=project,
                      timeout_s=10.0) as client:
        wait_until(lambda: client.known_replicas() == list(REPLICAS),
                   "both replicas seen through the router", UP_S)
        obs = observation(seed=3, size=SIZE)
        expected = reference_outputs(obs)[0][0]
        for _ in range(40):
            pred = client.predict(obs)
            np.testing.assert_allclose(pred.delta, expected, atol=1e-6)
            served[pred.replica] += 1
    assert set(served) == set(REPLICAS) and sum(served.values()) == 40
    assert all(10 <= n <= 30 for n in served.values()), served
    for svc in REPLICAS:  # each replica's own Prometheus endpoint agrees
        assert ok_requests(ports[svc]) - before[svc] == served[svc]

    # 3. The rollout profile: one episode per policy, scored by the metrics client.
    compose("--profile", "rollout", "up", "-d", "rollout", "metrics")
    for svc in ("rollout", "metrics"):
        wait_until(lambda svc=svc: state(env, project, svc)["Status"] == "exited",
                   f"{svc} finished", 600)
    for svc in ("rollout", "metrics"):
        code = state(env, project, svc)["ExitCode"]
        logs = docker(env, "logs", "--tail", "30", f"{project}_{svc}_1").stderr
        assert code == 0, f"{svc} exited {code}: {logs}"
    episodes = json.loads((report / "report.json").read_text())["episodes"]
    assert sorted(e["policy"] for e in episodes) == ["expert", "service", "zero"]
    assert all(e["ticks_received"] == e["ticks"] > 0 for e in episodes), episodes
    assert "| expert |" in (report / "report.md").read_text()
    assert all(p.stat().st_uid == os.getuid() for p in report.iterdir())
    # the harness's queries went through the router to the replicas as well
    assert sum(ok_requests(ports[svc]) for svc in REPLICAS) > 40

    # 4. A frozen replica fails its own check (compose.yaml's `health --instance`), although
    # its sibling still answers the router's info query.
    router = [endpoint(ports["router"])]
    docker(env, "pause", f"{project}_policy-a_1")
    try:
        with pytest.raises(HealthCheckError, match="no replica 'policy-a' answered"):
            fetch_card(router, project, timeout_s=3.0, instance="policy-a")
        assert fetch_card(router, project, timeout_s=10.0)["instance"] == "policy-b"
        assert fetch_card(router, project, timeout_s=10.0, instance="policy-b")["instance"] \
            == "policy-b"
    finally:
        docker(env, "unpause", f"{project}_policy-a_1")

    # 5. down: nothing of the project is left.
    compose("--profile", "rollout", "down", "--remove-orphans", "-t", "20")
    wait_until(lambda: containers(env, project) == [], "no container of the project", UP_S)
