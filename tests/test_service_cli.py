"""service.cli: `gammapilot serve` starts, logs JSON, stops cleanly on SIGTERM, and fails on
start-up problems with one clear line; `gammapilot health` exits 0 only when a service answers.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from gammapilot.client import PolicyClient
from tests.onnx_fixtures import write_policy_model
from tests.service_fixtures import REPO, endpoint, free_port, serve_command, serve_process


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "gammapilot", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_one_line_failure(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0]


def test_sigterm_stops_the_service_cleanly_with_json_logs(model_path):
    port = free_port()
    with (
        serve_process(model_path, port, "--instance", "cli-test") as proc,
        PolicyClient(connect=endpoint(port), timeout_s=3.0) as client,
    ):
        assert client.replicas() == ["cli-test"]
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
        assert rc == 0
        assert client.replicas() == []
    logs = [json.loads(line) for line in proc.stderr.read().splitlines() if line.strip()]
    msgs = [entry["msg"] for entry in logs]
    assert msgs[0] == "service started" and msgs[-1] == "service stopped"
    assert "signal received; shutting down" in msgs
    assert logs[-1]["drained"] is True and logs[0]["instance"] == "cli-test"


def test_missing_model_exits_nonzero_with_one_line(tmp_path):
    proc = run_cli("serve", "--model", str(tmp_path / "absent.onnx"), "--metrics-port", "0")
    assert_one_line_failure(proc, "gammapilot serve: error:", "does not exist")


def test_corrupt_model_exits_nonzero_with_one_line(tmp_path):
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"\x12\x34garbage" * 100)
    proc = run_cli("serve", "--model", str(bad), "--metrics-port", "0")
    assert_one_line_failure(proc, "not a loadable ONNX model")


def test_model_not_matching_the_interface_exits_nonzero_with_one_line(tmp_path):
    p = write_policy_model(tmp_path / "m.onnx", input_names=("rgb", "depth", "seg", "pose"))
    proc = run_cli("serve", "--model", str(p), "--metrics-port", "0")
    assert_one_line_failure(proc, "inputs are")


def test_endpoint_in_use_exits_nonzero_with_one_line(model_path):
    port = free_port()
    with serve_process(model_path, port):
        proc = subprocess.run(
            serve_command(model_path, port), cwd=REPO, capture_output=True, text=True, timeout=60
        )
    assert_one_line_failure(proc, "cannot open Zenoh session", "Address already in use")


def test_bad_option_exits_nonzero_with_one_line(model_path):
    proc = run_cli("serve", "--model", str(model_path), "--max-batch", "0")
    assert_one_line_failure(proc, "--max-batch: must be >= 1")


def test_health_is_zero_only_when_a_service_answers(model_path):
    port = free_port()
    down = run_cli("health", "--connect", endpoint(port), "--timeout", "1")
    assert down.returncode == 1 and "unhealthy" in down.stderr
    with serve_process(model_path, port):
        up = run_cli("health", "--connect", endpoint(port))
    assert up.returncode == 0, up.stderr
    assert json.loads(up.stdout)["healthy"] is True


def test_health_wait_sees_a_service_that_starts_later(model_path):
    port = free_port()
    health = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gammapilot",
            "health",
            "--connect",
            endpoint(port),
            "--timeout",
            "1",
            "--wait",
            "40",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    with serve_process(model_path, port):
        out, err = health.communicate(timeout=60)
    assert health.returncode == 0, err
    assert json.loads(out)["healthy"] is True


def test_serve_help_lists_the_options():
    out = run_cli("serve", "--help").stdout
    for flag in (
        "--listen",
        "--connect",
        "--namespace",
        "--ort-threads",
        "--max-batch",
        "--max-queue-delay-ms",
        "--queue-bound",
        "--metrics-port",
    ):
        assert flag in out
