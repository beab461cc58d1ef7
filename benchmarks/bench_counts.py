"""Cost of simulating the gamma probe's counts for one tick: the ray casts through the tissue
mesh (both ways per source), the response model and the Poisson draw, at the poses of expert
scans, by number of sources.

    .venv/bin/python benchmarks/bench_counts.py [--episodes 3] [--repeat 3]

Target (issue 13): <= 0.5 ms per tick, so the closed loop through the service keeps >= 50 Hz.
Prints a table: sources in the episode, ticks timed, median and p95 ms per tick.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3, help="held-out episodes per scene")
    ap.add_argument("--scenes", type=int, nargs="*", default=[0, 1])
    ap.add_argument("--repeat", type=int, default=3, help="passes over each scan's poses")
    args = ap.parse_args()

    from tqdm import tqdm

    from gammapilot.sim_harness.collect import GeneratorConfig, draw_episode, world_for
    from gammapilot.sim_harness.radiotracer import ProbeCounter
    from gammapilot.sim_harness.rollout import HELD_OUT

    gen = GeneratorConfig()
    worlds: dict = {}
    by_sources: dict[int, list[float]] = {}
    try:
        for scene in args.scenes:
            world = world_for(scene, worlds)
            for e in tqdm(range(args.episodes), desc=f"scene {scene}", leave=False):
                rng = np.random.default_rng([0, HELD_OUT + 100 * scene + e])
                ep, _, _ = draw_episode(world, rng, gen, record=False)
                counter = ProbeCounter(world, ep.sources, gen.radiation.probe, 10.0,
                                       np.random.default_rng(e))
                for _ in range(args.repeat):
                    for pose in ep.planned.pose_world:
                        t0 = time.perf_counter()
                        counter.counts(pose)
                        by_sources.setdefault(len(ep.sources.kind), []).append(
                            time.perf_counter() - t0)
    finally:
        for w in worlds.values():
            w.close()
    print(f"{'sources':>8s} {'ticks':>7s} {'median ms':>10s} {'p95 ms':>8s}")
    for n, t in sorted(by_sources.items()):
        ms = 1000 * np.asarray(t)
        print(f"{n:8d} {len(ms):7d} {np.median(ms):10.3f} {np.percentile(ms, 95):8.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
