"""Shared pieces of the service benchmarks: the model to serve, a service subprocess, stats."""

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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the ONNX test fixture lives with the tests (tests/)


def fixture_model(out_dir: Path, conv_layers: int) -> Path:
    """The test fixture policy (optionally with a small CNN), written under out_dir."""
    from tests.onnx_fixtures import write_policy_model

    return write_policy_model(out_dir / f"fixture-conv{conv_layers}.onnx",
                              conv_layers=conv_layers)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def service_process(model: Path, port: int, *extra: str) -> Iterator[subprocess.Popen]:
    """`gammapilot serve` on tcp/127.0.0.1:<port>, ready when entered, SIGTERM on exit."""
    from gammapilot.client import NoServiceError, PolicyClient

    cmd = [sys.executable, "-m", "gammapilot", "serve", "--model", str(model), "--listen",
           f"tcp/127.0.0.1:{port}", "--metrics-port", "0", "--log-level", "warning", *extra]
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        with PolicyClient(connect=f"tcp/127.0.0.1:{port}") as client:
            try:
                client.wait_ready(60)
            except NoServiceError:
                raise RuntimeError(f"service did not start: {proc.stderr.read()}") from None
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean())}


def timed(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def print_table(headers: list[str], rows: list[list[object]]) -> None:
    cells = [[str(h) for h in headers]] + [[f"{c:.3f}" if isinstance(c, float) else str(c)
                                            for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    for j, r in enumerate(cells):
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))
        if j == 0:
            print("  ".join("-" * w for w in widths))
