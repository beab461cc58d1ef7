"""What `gammapilot metrics --rrd` costs per tick: a metrics Collector taking one episode's
telemetry with and without a Rerun recording, on made-up steps (a probe sweeping a 4 cm line over
a flat patch, camera images of the given size), so it needs neither Zenoh nor the simulator.

    .venv/bin/python benchmarks/bench_recording.py [--ticks 300] [--sizes 32 128] [--repeat 3]

Per tick: the wall time of `Collector.on_message` for a step (decode, keep, and with --rrd log
it: most steps only hold their tick, the step that fills a batch sends it, in the p99) and the
process's CPU time per tick (Rerun's encoder and file-writer threads included),
the recording's share of it and that share of a 10 Hz control period; per episode, the CPU
time the recording adds when the episode is scored (scene, covered area tick by tick); the
file's size per tick. The harness publishes and never waits for the client, so the recording
slows the closed loop only if the client falls behind (or takes the harness's cores): the last
column says how many 10 Hz episodes one core of the client keeps up with, recording included.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

CONTROL_HZ = 10.0


def episode(ticks: int, size: int, rng: np.random.Generator) -> tuple[list[bytes], bytes]:
    """Encoded step messages and the summary of one made-up episode."""
    from gammapilot.contract.telemetry import encode_step, encode_summary

    K = np.array([[size, 0, size / 2], [0, size, size / 2], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, 3] = [0.02, -0.1, 0.15]
    steps = []
    for i, x in enumerate(np.linspace(0.0, 0.04, ticks)):
        steps.append(encode_step({
            "tick": np.array([i], np.int64), "time_s": np.array([i / CONTROL_HZ]),
            "tip_pose_world": np.array([x, 0.02, 0.03, 0, 1, 0, 0.0]),
            "tip_pose_cam": np.array([0, 0, 0.1, 1, 0, 0, 0.0]),
            "pred_delta": (rng.normal(0, 1e-3, 7)).astype(np.float32),
            "expert_delta": np.array([0.004, 0, 0, 0, 0, 0, 0.0]),
            "standoff_m": np.array([0.03]), "tilt_rad": np.array([0.01]),
            "hit_xy": np.array([x, 0.02]), "flags": np.zeros(7, np.uint8), "K": K,
            "T_world_cam": T,
            "rgb": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
            "mask": (rng.random((size, size)) > 0.5).astype(np.uint8),
        }, "bench", 0, "service"))
    summary = encode_summary({
        "run": "bench", "episode": 0, "policy": "service", "scene": "none", "ticks": ticks,
        "end_reason": "stopped", "polygon_xy": [[0, 0], [0.04, 0], [0.04, 0.04], [0, 0.04]],
        "planned_hits_xy": [[x, 0.02] for x in np.linspace(0, 0.04, 41)],
        "planned_tip_path_world": [[x, 0.02, 0.03] for x in np.linspace(0, 0.04, 41)],
        "expert_path_length_m": 0.04, "standoff_target_m": 0.03, "swath_spacing_m": 0.022,
        "duration_s": ticks / CONTROL_HZ, "time_limit_s": 2 * ticks / CONTROL_HZ,
        "control_rate_hz": CONTROL_HZ,
    })
    return steps, summary


def run(steps: list[bytes], summary: bytes, folder: Path, record: bool) -> dict[str, float]:
    """One episode through a Collector: wall time per step, and the process's CPU time (the
    recording's background threads included) per tick, at scoring and at closing."""
    from gammapilot.client.metrics_client import Collector, MetricsConfig
    from gammapilot.client.telemetry_recording import TelemetryRecording

    rrd = folder / f"bench-{time.monotonic_ns()}.rrd"
    recording = TelemetryRecording(rrd, scene_dir=folder) if record else None
    collector = Collector(MetricsConfig(out_dir=str(folder), video=False), recording)
    collector._draw = lambda *args: None  # the report's picture is not what is measured
    per_tick = []
    cpu0 = time.process_time()
    for payload in steps:
        t0 = time.perf_counter()
        collector.on_message("step", payload)
        per_tick.append(time.perf_counter() - t0)
    if recording is not None:  # what the steps cost (held ticks, the writer thread) counts for them
        recording.flush()
        recording.rec.flush()
    cpu_steps = time.process_time() - cpu0
    collector.on_message("summary", summary)
    cpu0 = time.process_time()
    collector.flush(force=True)
    if recording is not None:
        recording.close()
    cpu_scored = time.process_time() - cpu0
    ms = 1e3 * np.asarray(per_tick)
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "cpu_per_tick": 1e3 * cpu_steps / len(steps), "cpu_scored": 1e3 * cpu_scored,
            "bytes_per_tick": rrd.stat().st_size / len(steps) if record else 0.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=300, help="ticks per episode")
    ap.add_argument("--sizes", type=int, nargs="+", default=[32, 128], help="image sides [px]")
    ap.add_argument("--repeat", type=int, default=3, help="episodes per configuration (median)")
    args = ap.parse_args()

    import logging

    logging.getLogger("gammapilot.metrics").setLevel(logging.ERROR)
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for size in args.sizes:
            steps, summary = episode(args.ticks, size, rng)
            run(steps, summary, folder, True)  # warm-up: imports, first recording
            base = [run(steps, summary, folder, False) for _ in range(args.repeat)]
            rec = [run(steps, summary, folder, True) for _ in range(args.repeat)]

            def med(rs, key):
                return float(np.median([r[key] for r in rs]))

            extra = med(rec, "cpu_per_tick") - med(base, "cpu_per_tick")
            rows.append((size, med(base, "median"), med(rec, "median"), med(rec, "p99"),
                         med(base, "cpu_per_tick"), med(rec, "cpu_per_tick"), extra,
                         100 * extra / (1e3 / CONTROL_HZ),
                         med(rec, "cpu_scored") - med(base, "cpu_scored"),
                         med(rec, "bytes_per_tick") / 1024,
                         int((1e3 / CONTROL_HZ) / med(rec, "cpu_per_tick"))))
    load = os.getloadavg()[0]
    print(f"\nrecording benchmark: metrics Collector, one episode of {args.ticks} ticks with RGB "
          f"+ mask, median of {args.repeat} episodes per row; {os.cpu_count()} cores, load "
          f"average {load:.1f} at the end (wall times stretch with the load, CPU times less)")
    print("| image px | step ms, no rrd | step ms, rrd | p99 ms, rrd | CPU ms/tick, no rrd "
          "| CPU ms/tick, rrd | rrd CPU ms/tick | of a 10 Hz tick | rrd CPU ms at scoring "
          "| KiB/tick | 10 Hz episodes per client core |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} x {r[0]} | {r[1]:.2f} | {r[2]:.2f} | {r[3]:.1f} | {r[4]:.2f} | "
              f"{r[5]:.2f} | {r[6]:.2f} | {r[7]:.1f}% | {r[8]:.0f} | {r[9]:.1f} | {r[10]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
