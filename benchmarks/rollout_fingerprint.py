"""A fingerprint of closed-loop rollouts: every tick's record (poses, the policy's and the
expert's deltas, the executed step, standoff, tilt, counts, flags) and every summary, less the
timing, hashed per episode. Two code versions that print the same lines roll out the same
episodes bit for bit (the check behind a pure speed-up of the loop).

    .venv/bin/python benchmarks/rollout_fingerprint.py [--episodes 0 1 2 3] \
        [--model policy.onnx --service-episodes 0 1 2]

Rows: the expert and the zero policy in process, and with --model the learned policy through
the service (started here). Prints one line per policy and episode: ticks, end reason, hash.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import socket
import subprocess
import sys

import numpy as np

from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.rollout import (
    ExpertPolicy,
    Harness,
    RolloutConfig,
    ServicePolicy,
    ZeroPolicy,
)

_TIMING = ("wall_s", "timing_ms_per_tick")


def _feed(h: hashlib._Hash, value) -> None:
    """Hash a value's exact bytes (arrays with dtype and shape; None, floats and strings)."""
    if isinstance(value, np.ndarray):
        h.update(f"{value.dtype}{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    elif isinstance(value, dict):
        for k in sorted(value):
            h.update(str(k).encode())
            _feed(h, value[k])
    else:
        h.update(repr(value).encode())


def fingerprint(harness: Harness, policy, episode: int) -> tuple[dict, str]:
    """(summary, hex digest of every tick record and the summary less its timing)."""
    h = hashlib.sha256()

    def record(rec) -> None:
        for f in dataclasses.fields(rec):
            _feed(h, getattr(rec, f.name))

    s = harness.run_episode(policy, episode, recorder=record)
    _feed(h, json.loads(json.dumps({k: v for k, v in s.items() if k not in _TIMING})))
    return s, h.hexdigest()[:16]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, nargs="*", default=[0, 1, 2, 3],
                    help="held-out episodes of the expert and the zero policy")
    ap.add_argument("--model", default=None, help="an exported policy.onnx, served here")
    ap.add_argument("--service-episodes", type=int, nargs="*", default=[0, 1, 2])
    args = ap.parse_args()
    gen = GeneratorConfig()
    h = Harness(gen, RolloutConfig())
    rows = []
    try:
        for e in args.episodes:
            for pol in (ExpertPolicy(gen.action_horizon), ZeroPolicy()):
                s, d = fingerprint(h, pol, e)
                rows.append((pol.name, e, s["ticks"], s["end_reason"], d))
        if args.model:
            rows += _service_rows(args.model, gen, h, args.service_episodes)
    finally:
        h.close()
    for name, e, ticks, reason, d in rows:
        print(f"{name:8s} episode {e:3d} ticks {ticks:4d} {reason:12s} {d}")
    return 0


def _service_rows(model: str, gen: GeneratorConfig, h: Harness, episodes) -> list[tuple]:
    from gammapilot.client.policy_client import PolicyClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gammapilot", "serve", "--model", model, "--listen", endpoint,
         "--metrics-port", "0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = []
    try:
        with PolicyClient(connect=endpoint, timeout_s=30.0) as client:
            spec = client.wait_ready(120.0)["spec"]
            if (int(spec["height"]), int(spec["width"])) != (gen.image_height, gen.image_width):
                raise SystemExit("rollout_fingerprint: the model's image size is not the "
                                 "generator's default")
            for e in episodes:
                s, d = fingerprint(h, ServicePolicy(client), e)
                rows.append(("service", e, s["ticks"], s["end_reason"], d))
    finally:
        proc.terminate()
        proc.wait(10)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
