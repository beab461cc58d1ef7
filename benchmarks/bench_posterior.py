"""The node posterior during the scan: what it says at the scan's end, and its CPU per tick.

    .venv/bin/python benchmarks/bench_posterior.py [--episodes 50] [--stream held_out] \
        [--refine none|gain] [--grid-mm 4]

Held-out episodes as `gammapilot rollout` draws them (0-3 nodes beside the injection site);
the probe follows the expert's planned path (the raster, or with --refine gain the count-aware
expert's whole plan) without rendering, its counts drawn per tick from the episode's count
stream, and client/posterior.py's posterior (built as `gammapilot rollout --posterior` builds
it: sim_harness.rollout.episode_posterior) is updated tick by tick. Per episode kind (a
detectable node, >= 1 MBq at <= 2 cm; only fainter or deeper nodes; none): the share whose
posterior says a node is there (p_present >= 0.5, and >= 0.95), beside the share where the
localiser, fitting the whole scan afterwards, finds one; the x-y distance from the
posterior's mean to the nearest detectable node; and the CPU time of an update
(time.process_time, per tick, on this machine beside whatever else runs). A progress bar on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def episode(world, ep, gen, seed: int, stream: str, e: int, grid_m: float) -> dict:
    """One episode's posterior at the end, the localiser's verdict, and ms per update."""
    from gammapilot.client.gamma import probe_axis
    from gammapilot.client.localise import DetectionRule, localise
    from gammapilot.sim_harness.radiotracer import ProbeCounter
    from gammapilot.sim_harness.refine import injection_of, planned_scan
    from gammapilot.sim_harness.rollout import episode_counts_rng, episode_posterior

    src, rate = ep.sources, gen.expert.control_rate_hz
    counter = ProbeCounter(world, src, gen.radiation.probe, rate,
                           episode_counts_rng(seed, stream, e))
    scan = planned_scan(ep.planned, counter, 1.0 / rate)
    post = episode_posterior(gen, world, ep, grid_m)
    axis = probe_axis(ep.planned.pose_world)
    ms = []
    for t in range(len(scan.counts)):
        t0 = time.process_time()
        post.update(scan.face[t], axis[t], scan.counts[t : t + 1], scan.dt)
        ms.append(1000 * (time.process_time() - t0))
    found, _ = localise(scan, gen.radiation.probe, injection_of(src),
                        region_xy=np.asarray(ep.polygon.exterior.coords))
    nodes = [i for i, k in enumerate(src.kind) if k == "node"]
    ok = DetectionRule().detectable(src.activity_mbq[nodes], src.depth_m[nodes])
    det = [i for i, d in zip(nodes, ok, strict=True) if d]
    s = post.summary()
    err = (float(np.min(np.linalg.norm(src.position_world[det, :2]
                                       - np.array(s["mean_world_m"][:2]), axis=1)))
           if det else np.nan)
    kind = "a detectable node" if det else ("only fainter nodes" if nodes else "no node")
    return {"kind": kind, "p": s["p_present"], "localised": bool(found), "err_m": err,
            "hypotheses": s["hypotheses"], "ms": ms}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50, help="episodes (default 50)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stream", choices=["held_out", "valid"], default="held_out",
                    help="the episodes: held_out (default) or valid")
    ap.add_argument("--refine", choices=["none", "gain"], default="none",
                    help="the expert's plan: the raster (default) or with the count-aware "
                    "moves (--refine gain)")
    ap.add_argument("--grid-mm", type=float, default=4.0,
                    help="the posterior's x-y grid step (default 4)")
    args = ap.parse_args()
    if args.episodes < 1 or not args.grid_mm > 0:
        raise SystemExit("bench_posterior: --episodes must be >= 1 and --grid-mm > 0")

    from tqdm import tqdm

    from gammapilot.sim_harness.collect import GeneratorConfig, draw_episode, world_for
    from gammapilot.sim_harness.refine import RefineConfig
    from gammapilot.sim_harness.rollout import STREAMS, episode_counts_rng

    base = GeneratorConfig(seed=args.seed)
    gen = dataclasses.replace(base, refine=RefineConfig(move=args.refine))
    worlds: dict = {}
    rows = []
    try:
        for e in tqdm(range(args.episodes), desc="episodes"):
            world = world_for(gen.scenes[e % len(gen.scenes)], worlds)
            ep, _, _ = draw_episode(
                world, np.random.default_rng([args.seed, STREAMS[args.stream] + e]), gen,
                record=False, counts_rng=episode_counts_rng(args.seed, args.stream, e))
            if ep.sources is None:
                continue
            rows.append(episode(world, ep, gen, args.seed, args.stream, e, args.grid_mm / 1000))
    finally:
        for w in worlds.values():
            w.close()
    print(f"\n{len(rows)} {args.stream} episodes, the expert's plan: {args.refine}, grid "
          f"{args.grid_mm:g} mm")
    print("| episodes | n | posterior: a node (p >= 0.5) | (p >= 0.95) | localiser: a node "
          "found | median x-y error of the posterior mean mm |")
    print("|---|---|---|---|---|---|")
    for kind in ("a detectable node", "only fainter nodes", "no node"):
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        err = [r["err_m"] for r in rs if np.isfinite(r["err_m"])]
        shares = [100 * np.mean([r["p"] >= 0.5 for r in rs]),
                  100 * np.mean([r["p"] >= 0.95 for r in rs]),
                  100 * np.mean([r["localised"] for r in rs])]
        print(f"| {kind} | {len(rs)} | " + " | ".join(f"{x:.0f} %" for x in shares)
              + (f" | {1000 * np.median(err):.1f} |" if err else " | - |"))
    ms = np.concatenate([r["ms"] for r in rows])
    hyp = [r["hypotheses"] for r in rows]
    print(f"\nhypotheses per episode: median {np.median(hyp):.0f}, max {max(hyp)}; CPU per "
          f"update ({len(ms)} ticks): median {np.median(ms):.2f} ms, p95 "
          f"{np.percentile(ms, 95):.2f} ms, max {ms.max():.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
