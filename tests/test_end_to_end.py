"""Service, rollout harness and metrics client as separate processes talking only over Zenoh
on loopback; and a service killed in the middle of an episode."""

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from gammapilot.contract.spec import PolicySpec
from tests.onnx_fixtures import write_policy_model
from tests.service_fixtures import REPO, endpoint, free_port, serve_process

SIZE = 32
pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")  # caches under tmp, not runs/


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "policy.onnx"
    return write_policy_model(path, spec=PolicySpec(height=SIZE, width=SIZE))


def gammapilot(*args):
    return [sys.executable, "-m", "gammapilot", *args]


def test_service_rollout_and_metrics_as_separate_processes(model, tmp_path, sim_cache_dir):
    port, metrics_port = free_port(), free_port()
    out = tmp_path / "report"
    # The harness runs in the tmp cache folder (its scene and robot caches go there).
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path}
    with serve_process(model, port, "--metrics-port", "0"):
        metrics = subprocess.Popen(
            gammapilot(
                "metrics",
                "--connect",
                endpoint(port),
                "--listen",
                endpoint(metrics_port),
                "--expect",
                "3",
                "--timeout-s",
                "240",
                "--out-dir",
                str(out),
            ),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        try:
            rollout = subprocess.run(
                gammapilot(
                    "rollout",
                    "--episodes",
                    "1",
                    "--connect",
                    endpoint(port),
                    "--wait-metrics-s",
                    "30",
                    "--run",
                    "e2e",
                    "--label",
                    "learned",
                ),
                cwd=sim_cache_dir,
                capture_output=True,
                text=True,
                timeout=240,
                env=env,
            )
            assert rollout.returncode == 0, rollout.stderr[-2000:]
            m_out, m_err = metrics.communicate(timeout=120)
        finally:
            if metrics.poll() is None:
                metrics.kill()
    assert metrics.returncode == 0, m_err[-2000:]
    assert "report:" in m_out
    report = json.loads((out / "report.json").read_text())
    by_policy = {e["policy"]: e for e in report["episodes"]}
    assert set(by_policy) == {"learned", "expert", "zero"}  # --label names the learned one
    expert, zero = by_policy["expert"], by_policy["zero"]
    # The harness executes faithfully: the expert in the loop covers what its plan covers.
    assert expert["coverage_vs_expert"] >= 0.98 and expert["contacts"] == 0
    assert expert["success"] and expert["ticks_received"] == expert["ticks"]
    assert zero["coverage"] < 0.6 * expert["coverage"] and zero["path_length_m"] < 1e-6
    assert by_policy["learned"]["ticks_received"] == by_policy["learned"]["ticks"] > 0
    assert (out / "e2e-expert-ep0.png").stat().st_size > 5000
    assert (out / "e2e-expert-ep0.mp4").stat().st_size > 1000
    assert "| expert |" in (out / "report.md").read_text()
    assert any((sim_cache_dir / "runs" / "scenes").iterdir())  # the caches went to tmp


def test_a_killed_service_aborts_the_episode_cleanly(model):
    from gammapilot.client.policy_client import PolicyClient
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import Harness, RolloutConfig, ServicePolicy

    port = free_port()
    gen = GeneratorConfig(image_height=SIZE, image_width=SIZE)
    with (
        serve_process(model, port, "--metrics-port", "0") as proc,
        PolicyClient(connect=endpoint(port), timeout_s=1.0) as client,
    ):
        ticks = []

        def publish(kind, payload, episode):
            if kind == "step":
                ticks.append(int(payload["tick"][0]))
                if len(ticks) == 3:
                    proc.send_signal(signal.SIGKILL)
                    proc.wait(10)

        harness = Harness(gen, RolloutConfig(telemetry_images=False), publish)
        try:
            summary = harness.run_episode(ServicePolicy(client), 0, run="killed")
        finally:
            harness.close()
    assert summary["end_reason"].startswith("service_lost")
    assert summary["ticks"] == 3 and ticks == [0, 1, 2]
    assert np.isfinite(summary["wall_s"]) and summary["wall_s"] < 30
