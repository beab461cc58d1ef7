"""Closed-loop ticks per second (render + policy + safety + IK + telemetry) on this machine.

Rows: the expert policy in process (no network: the harness's own cost), and, with --model,
the learned policy through the inference service over TCP loopback (started here as its own
process), which is what `gammapilot rollout` runs. Telemetry is encoded each tick (as when
publishing). Prints a table; target >= 30 Hz for the default model.

    .venv/bin/python benchmarks/bench_rollout.py [--model runs/demo/policy.onnx] [--episodes 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import socket
import subprocess
import sys

from contract.telemetry import encode_step
from sim_harness.collect import GeneratorConfig
from sim_harness.rollout import ExpertPolicy, Harness, RolloutConfig, ServicePolicy


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(policy, gen: GeneratorConfig, episodes: int) -> dict:
    h = Harness(
        gen, RolloutConfig(), lambda k, p, e: encode_step(p, "b", e, "x") if k == "step" else None
    )
    ticks, wall, parts = 0, 0.0, {}
    for e in range(episodes):
        h.draw(e)  # build the world and draw outside the timing
        s = h.run_episode(policy, e)
        ticks += s["ticks"]
        wall += s["wall_s"]
        for k, v in s["timing_ms_per_tick"].items():
            parts[k] = parts.get(k, 0.0) + v * s["ticks"]
    h.close()
    return {
        "ticks": ticks,
        "hz": ticks / wall,
        "ms": 1000 * wall / ticks,
        **{k: v / ticks for k, v in parts.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="an exported policy.onnx for the service row")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per row")
    ap.add_argument("--image-size", type=int, default=128, help="render size without a model")
    args = ap.parse_args()
    gen = dataclasses.replace(
        GeneratorConfig(), image_height=args.image_size, image_width=args.image_size
    )
    rows = [("expert (in process)", args.image_size, measure(ExpertPolicy(10), gen, args.episodes))]
    if args.model:
        from client.policy_client import PolicyClient

        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gammapilot",
                "serve",
                "--model",
                args.model,
                "--listen",
                endpoint,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            with PolicyClient(connect=endpoint, timeout_s=5.0) as client:
                spec = client.wait_ready(60.0)["spec"]
                g = dataclasses.replace(
                    gen,
                    image_height=int(spec["height"]),
                    image_width=int(spec["width"]),
                    action_horizon=int(spec["action_horizon"]),
                )
                rows.append(
                    (
                        "service (TCP loopback)",
                        int(spec["height"]),
                        measure(ServicePolicy(client), g, args.episodes),
                    )
                )
        finally:
            proc.terminate()
            proc.wait(10)
    print(f"cores: {os.cpu_count()}")
    cols = ("render", "policy", "safety", "ik", "telemetry")
    print(
        f"{'policy':24s} {'px':>4s} {'ticks':>6s} {'Hz':>6s} {'ms/tick':>8s} "
        + " ".join(f"{c:>9s}" for c in cols)
    )
    for name, px, r in rows:
        print(
            f"{name:24s} {px:4d} {r['ticks']:6d} {r['hz']:6.1f} {r['ms']:8.1f} "
            + " ".join(f"{r[c]:9.2f}" for c in cols)
        )
    print("(per-part columns: ms per tick; the remainder is contact and standoff checks)")


if __name__ == "__main__":
    main()
