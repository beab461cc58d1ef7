"""What a second look buys: node detection from the expert's raster alone, and with the
count-aware refine moves of sim_harness/refine.py (a crossing pass or a dwell over each
candidate the counts leave open), on the same held-out episodes and the same counts.

    .venv/bin/python benchmarks/bench_refine.py [--episodes 50] [--moves none cross dwell]

Held-out episodes as `gammapilot rollout` draws them (seed 0: scene, target area, camera and
the radiotracer's 0-3 nodes beside the injection site). The probe follows the expert's planned
path (what it executes in the closed loop, without rendering); its counts are drawn per tick
from the episode's count stream, the raster's the same for every move; an extension's
continue that stream. client/localise.py finds the nodes from the whole scan, as the metrics
client does. Prints per move: the detectable nodes (>= 1 MBq at <= 2 cm) found, the median
localisation error of those, the false positives per episode, the episodes with every
detectable node found, the refine moves made, the time they add against the raster's and the
CPU time of deciding and planning them (the refine rounds: localising, weighing, planning; on
this machine, beside whatever else runs). Robot reachability of the extension is not checked
here (the raster's is).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _refine_args import (
    add_refine_arguments,
    add_split_argument,
    localise_settings,
    refine_settings,
)


def episode(world, ep, gen, seed: int, stream: str, e: int, moves: list[str],
            cfg_kw: dict, report=None) -> dict:
    """One episode's figures per move (found, errors, false positives, moves, added time).

    report: the LocaliseConfig of the whole scan's localisation (default LocaliseConfig()).
    """
    from gammapilot.client.localise import LocaliseConfig, localise, match
    from gammapilot.sim_harness.radiotracer import ProbeCounter
    from gammapilot.sim_harness.refine import (
        RefineConfig,
        expert_heading,
        injection_of,
        planned_scan,
        refine,
    )
    from gammapilot.sim_harness.rollout import episode_counts_rng

    src = ep.sources
    nodes = [i for i, k in enumerate(src.kind) if k == "node"]
    injection = injection_of(src)
    region = np.asarray(ep.polygon.exterior.coords)
    probe, rate = gen.radiation.probe, gen.expert.control_rate_hz
    heading = expert_heading(world, ep.polygon)
    out = {}
    for move in moves:
        counter = ProbeCounter(world, src, probe, rate, episode_counts_rng(seed, stream, e))
        raster = planned_scan(ep.planned, counter, 1.0 / rate)
        t0 = time.perf_counter()
        measure = lambda p, c=counter: planned_scan(p, c, 1.0 / rate)  # noqa: E731
        path, scan, made = refine(ep.planned, raster, measure, ep.plane, world, probe,
                                  injection, region, LocaliseConfig().threshold,
                                  RefineConfig(move=move, **cfg_kw), gen.expert, heading,
                                  gen.coverage.angle_deg)
        plan_s = time.perf_counter() - t0
        found, _ = localise(scan, probe, injection, report or LocaliseConfig(), region_xy=region)
        m = match(found, src.position_world[nodes], src.activity_mbq[nodes], src.depth_m[nodes])
        out[move] = {**m, "moves": sum(made), "added_s": path.duration_s - ep.planned.duration_s,
                     "raster_s": float(ep.planned.duration_s), "plan_s": plan_s,
                     "missed": _missed(src, nodes, m, injection, found),
                     "false": _false(src, nodes, m, injection, found)}
    return out


def _false(src, nodes, m, injection, found) -> list[dict]:
    """Per false positive: its 2 ln LR, activity, ambiguity and x-y distances (mm) to the
    injection site and the nearest true node (None: none)."""
    out = []
    for i in m["false_positive_index"]:
        f = found[i]
        xy = np.asarray(f.position[:2])
        near = [float(np.linalg.norm(src.position_world[j, :2] - xy)) for j in nodes]
        out.append({"lr": f.lr, "activity_mbq": f.activity_mbq,
                    "ambiguity_mm": 1000 * f.ambiguity_m,
                    "injection_mm": None if injection is None else 1000 * float(
                        np.linalg.norm(np.asarray(injection["position"])[:2] - xy)),
                    "node_mm": 1000 * min(near) if near else None})
    return out


def _missed(src, nodes, m, injection, found) -> list[dict]:
    """The detectable nodes a scan missed, each with what may hide it: the nearest other node,
    the injection site and the nearest found node (x-y distances, mm)."""
    pos = src.position_world[nodes]
    out = []
    for j, (err, det) in enumerate(zip(m["localisation_errors_mm"], m["detectable"],
                                       strict=True)):
        if not det or err is not None:
            continue
        def xy_mm(q, j=j):
            return float(1000 * np.linalg.norm(np.asarray(q)[:2] - pos[j, :2]))
        out.append({"activity_mbq": float(src.activity_mbq[nodes[j]]),
                    "depth_mm": float(1000 * src.depth_m[nodes[j]]),
                    "other_node_mm": min((xy_mm(pos[k]) for k in range(len(pos)) if k != j),
                                         default=None),
                    "injection_mm": None if injection is None else xy_mm(injection["position"]),
                    "found_mm": min((xy_mm(f.position) for f in found), default=None)})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50,
                    help="held-out episodes (cycling the five built-in scenes; default 50)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stream", choices=["held_out", "valid"], default="held_out",
                    help="held_out (default) or valid: tune the settings there, never on the "
                    "held-out episodes")
    from gammapilot.sim_harness.refine import MOVES

    ap.add_argument("--moves", nargs="+", default=list(MOVES), choices=MOVES,
                    help="refine moves to compare (none: the raster alone; default all)")
    add_refine_arguments(ap)
    add_split_argument(ap)
    ap.add_argument("--misses", action="store_true",
                    help="also list each missed detectable node with the nearest other node, "
                    "the injection site and the nearest found node")
    ap.add_argument("--false-positives", action="store_true",
                    help="also list each false positive with its 2 ln LR, activity, ambiguity "
                    "and its distances to the injection site and the nearest true node")
    args = ap.parse_args()

    from tqdm import tqdm

    from gammapilot.sim_harness.collect import GeneratorConfig, draw_episode, world_for
    from gammapilot.sim_harness.rollout import STREAMS

    if args.episodes < 1:
        ap.error(f"--episodes: must be >= 1, got {args.episodes}")
    cfg_kw = refine_settings(args)
    report = localise_settings(args)
    gen = GeneratorConfig(seed=args.seed)
    worlds: dict = {}
    rows: dict[str, list[dict]] = {m: [] for m in args.moves}
    try:
        for e in tqdm(range(args.episodes), desc="episodes", disable=None):  # off in a log
            world = world_for(gen.scenes[e % len(gen.scenes)], worlds)
            ep, _, _ = draw_episode(world, np.random.default_rng(
                [args.seed, STREAMS[args.stream] + e]), gen, record=False)
            for move, r in episode(world, ep, gen, args.seed, args.stream, e, args.moves,
                                   cfg_kw, report).items():
                rows[move].append(r)
    finally:
        for w in worlds.values():
            w.close()
    print(f"{args.episodes} episodes of seed {args.seed}'s {args.stream} stream; refine "
          f"settings {cfg_kw}; split {args.split_mm:g} mm; separation "
          f"{'x-y' if args.separation_xy else '3-D'}; nodes >= 1 MBq at <= 2 cm")
    print("| move | detectable nodes found | median error mm | false pos./ep. | episodes all "
          "found | moves/ep. | added time % of the raster's | planning s/ep. (median) |")
    print("|---|---|---|---|---|---|---|---|")
    for move, rs in rows.items():
        det = sum(r["nodes_detectable"] for r in rs)
        got = sum(r["detectable_found"] for r in rs)
        errs = [x for r in rs for x, d in zip(r["localisation_errors_mm"], r["detectable"],
                                             strict=True) if d and x is not None]
        fp = np.mean([r["false_positives"] for r in rs])
        allf = np.mean([r["all_detectable_found"] for r in rs])
        added = 100 * sum(r["added_s"] for r in rs) / sum(r["raster_s"] for r in rs)
        print(f"| {move} | {got} of {det} ({100 * got / max(det, 1):.0f} %) | "
              f"{np.median(errs) if errs else float('nan'):.1f} | {fp:.2f} | {100 * allf:.0f} % | "
              f"{np.mean([r['moves'] for r in rs]):.2f} | {added:.0f} | "
              f"{np.median([r['plan_s'] for r in rs]):.2f} |")
    if args.misses:
        for move, rs in rows.items():
            missed = [x for r in rs for x in r["missed"]]
            near = sum(1 for x in missed if x["other_node_mm"] is not None
                       and x["other_node_mm"] < 25)
            print(f"\n{move}: {len(missed)} detectable nodes missed, {near} of them within "
                  "25 mm of another node (x-y mm; MBq, depth mm):")
            for x in missed:
                f = {k: "-" if v is None else f"{v:.0f}" for k, v in x.items()
                     if k.endswith("_mm") and k != "depth_mm"}
                print(f"  {x['activity_mbq']:.2f} MBq at {x['depth_mm']:.0f} mm: another node "
                      f"{f['other_node_mm']}, injection {f['injection_mm']}, nearest found "
                      f"{f['found_mm']}")
    if args.false_positives:
        for move, rs in rows.items():
            fps = [x for r in rs for x in r["false"]]
            print(f"\n{move}: {len(fps)} false positives (x-y mm; beyond the match radius of "
                  "every true node, or a second find of one):")
            for x in fps:
                f = {k: "-" if x[k] is None else f"{x[k]:.0f}" for k in ("injection_mm", "node_mm")}
                print(f"  2 ln LR {x['lr']:.0f}, {x['activity_mbq']:.2f} MBq, ambiguity "
                      f"{x['ambiguity_mm']:.0f} mm: injection {f['injection_mm']}, nearest node "
                      f"{f['node_mm']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
