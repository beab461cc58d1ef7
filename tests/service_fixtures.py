"""Helpers shared by the service and client tests: free ports, observations, running services."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from gammapilot.contract.spec import example_observation

REPO = Path(__file__).resolve().parents[1]


WAIT_S = 10.0  # the bound on every wait for a thread, a session or a process in the tests


def wait_until(condition, what: str, timeout_s: float = WAIT_S) -> None:
    """Poll `condition()` until it holds; fail the test after `timeout_s` (never a timing
    assertion: the bound is only there so a broken test ends)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"never happened within {timeout_s} s: {what}"
        time.sleep(0.005)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def observation(seed: int = 0, size: int = 128) -> dict[str, np.ndarray]:
    """One valid observation (no batch axis)."""
    return {k: v[0] for k, v in example_observation(1, size, size, seed).items()}


def batch(n: int, seed: int = 0, size: int = 128) -> dict[str, np.ndarray]:
    return example_observation(n, size, size, seed)


def gated_service(config):
    """The real PolicyService whose model calls wait until the test sets `.gate` (so a test,
    not the clock, decides how long a worker stays busy); `.entered` counts the calls that
    reached the model."""
    import threading

    from gammapilot.service.server import PolicyService

    class GatedService(PolicyService):
        def __init__(self, cfg):
            super().__init__(cfg)
            self.gate = threading.Event()
            self.entered = 0
            self._entered_lock = threading.Lock()

        def _run_model(self, obs):
            with self._entered_lock:
                self.entered += 1
            if not self.gate.wait(60.0):
                raise RuntimeError("the test never opened the gate")
            return super()._run_model(obs)

    return GatedService(config)


def rss_mb(pid: int) -> float:
    """Resident set size of a process [MiB], from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def serve_command(model: Path, port: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "gammapilot",
        "serve",
        "--model",
        str(model),
        "--listen",
        endpoint(port),
        "--metrics-port",
        "0",
        *extra,
    ]


@contextlib.contextmanager
def serve_process(
    model: Path, port: int, *extra: str, ready_timeout_s: float = 30.0
) -> Iterator[subprocess.Popen]:
    """`gammapilot serve` in a subprocess, ready (answers info) when entered; stopped on exit."""
    from gammapilot.service.health import HealthCheckError, fetch_card

    proc = subprocess.Popen(
        serve_command(model, port, *extra),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        deadline = time.monotonic() + ready_timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"service exited early: {proc.stderr.read()[-2000:]}")
            try:
                fetch_card([endpoint(port)], timeout_s=0.5)
                break
            except HealthCheckError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def end_process(proc, pub=None) -> None:
    """A test's clean-up of a subprocess it talks to: close its publisher (None: none), kill
    the process if it still runs and reap it."""
    if pub is not None:
        pub.close()
    if proc.poll() is None:
        proc.kill()
        proc.wait()
