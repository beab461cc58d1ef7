"""The physics limit: how often the expert's scan finds one sentinel node, and how well it
localises it, against the node's depth and activity.

    .venv/bin/python benchmarks/bench_physics_limit.py [--episodes 10] [--plot runs/limit.png]

Held-out episodes (scene, target area, camera as `gammapilot rollout` draws them) keep their
drawn injection site and background; the drawn nodes are replaced by one node per trial, under
a uniform point of the target area, at each depth and activity of the grid. The probe follows
the expert's planned path (what the expert executes in the closed loop, without rendering),
counts are drawn per tick, and client/localise.py finds what it can. A trial with no node
counts the false positives. Prints, per depth (rows) and activity (columns): detection %, then
the median localisation error [mm] (3-D / x-y) of the found nodes; and the false positives per
episode.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def trial(world, ep, probe, depth_m, activity_mbq, rng):
    """(found: bool, 3-D error m, x-y error m, false positives) of one node (or none when
    activity is 0) under this episode's target area."""
    from client.localise import Scan, localise, match
    from contract.gamma import probe_axis
    from sim_harness.radiotracer import INJECTION, ProbeCounter, _points_in

    src = ep.sources
    keep = [i for i, k in enumerate(src.kind) if k == INJECTION]
    pos, surf, nrm = (a[keep] for a in (src.position_world, src.surface_world,
                                        src.normal_world))
    depth, act, kind = src.depth_m[keep], src.activity_mbq[keep], [INJECTION] * len(keep)
    if activity_mbq > 0:
        p, n, hit = world.project_down(_points_in(ep.polygon, rng, 1))
        if not hit[0]:
            return None
        pos = np.vstack([pos, p - depth_m * n])
        surf, nrm = np.vstack([surf, p]), np.vstack([nrm, n])
        depth, act = np.append(depth, depth_m), np.append(act, activity_mbq)
        kind.append("node")
    sources = dataclasses.replace(src, position_world=pos, surface_world=surf, normal_world=nrm,
                                  depth_m=depth, activity_mbq=act, kind=tuple(kind))
    poses = ep.planned.pose_world
    counts = ProbeCounter(world, sources, probe, 10.0, rng).counts(poses)
    scan = Scan(poses[:, :3], probe_axis(poses), ep.planned.surface_world, counts, 0.1)
    injection = ({"position": pos[0], "surface": surf[0], "normal": nrm[0]} if keep else None)
    found, _ = localise(scan, probe, injection)
    nodes = [i for i, k in enumerate(kind) if k == "node"]
    m = match(found, pos[nodes], act[nodes], depth[nodes])
    if not nodes:
        return False, np.nan, np.nan, m["false_positives"]
    err, lat = m["localisation_errors_mm"][0], m["lateral_errors_mm"][0]
    return (err is not None, np.nan if err is None else err, np.nan if lat is None else lat,
            m["false_positives"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10, help="held-out episodes (cycling the "
                    "five built-in scenes)")
    ap.add_argument("--depths-cm", type=float, nargs="*", default=[0.5, 1.0, 2.0, 3.0])
    ap.add_argument("--activities-mbq", type=float, nargs="*", default=[0.25, 0.5, 1.0, 2.0, 4.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default=None, help="also write the curves to this PNG")
    args = ap.parse_args()

    from tqdm import tqdm

    from sim_harness.collect import GeneratorConfig, draw_episode, world_for
    from sim_harness.rollout import HELD_OUT

    gen = GeneratorConfig(seed=args.seed)
    worlds: dict = {}
    cells = [(d, a) for d in args.depths_cm for a in args.activities_mbq] + [(0.0, 0.0)]
    results: dict = {c: [] for c in cells}
    try:
        eps = []
        for e in range(args.episodes):
            world = world_for(gen.scenes[e % len(gen.scenes)], worlds)
            ep, _, _ = draw_episode(world, np.random.default_rng([args.seed, HELD_OUT + e]), gen,
                                    record=False)
            eps.append((world, ep))
        for k, (d, a) in enumerate(tqdm(cells, desc="depth x activity")):
            for e, (world, ep) in enumerate(eps):
                r = trial(world, ep, gen.radiation.probe, d / 100, a,
                          np.random.default_rng([args.seed, e, k]))
                if r is not None:
                    results[(d, a)].append(r)
    finally:
        for w in worlds.values():
            w.close()
    print_tables(results, args.depths_cm, args.activities_mbq)
    if args.plot:
        plot(results, args.depths_cm, args.activities_mbq, args.plot)
        print(f"wrote {args.plot}")
    return 0


def print_tables(results, depths, activities) -> None:
    head = "depth cm " + "".join(f"{a:>14.2f}" for a in activities)
    print(f"detection % (of {len(results[(depths[0], activities[0])])} episodes), by activity "
          "[MBq]:")
    print(head)
    for d in depths:
        row = [100 * np.mean([r[0] for r in results[(d, a)]]) for a in activities]
        print(f"{d:8.1f} " + "".join(f"{v:14.0f}" for v in row))
    print("median localisation error mm, 3-D / x-y, of the found:")
    print(head)
    for d in depths:
        cells = []
        for a in activities:
            e3 = [r[1] for r in results[(d, a)] if r[0]]
            e2 = [r[2] for r in results[(d, a)] if r[0]]
            cells.append(f"{np.median(e3):.1f} / {np.median(e2):.1f}" if e3 else "-")
        print(f"{d:8.1f} " + "".join(f"{c:>14s}" for c in cells))
    fp_node = np.mean([r[3] for c, rs in results.items() if c != (0.0, 0.0) for r in rs])
    fp_none = np.mean([r[3] for r in results[(0.0, 0.0)]])
    print(f"false positives per episode: {fp_none:.2f} without a node, {fp_node:.2f} beside one")


def plot(results, depths, activities, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from contract.atomic import atomic_path

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    for d in depths:
        det = [100 * np.mean([r[0] for r in results[(d, a)]]) for a in activities]
        err = [np.median([r[1] for r in results[(d, a)] if r[0]] or [np.nan]) for a in activities]
        ax[0].plot(activities, det, "o-", label=f"{d:g} cm deep")
        ax[1].plot(activities, err, "o-", label=f"{d:g} cm deep")
    for a, label in zip(ax, ("detection [%]", "median 3-D localisation error [mm]"),
                        strict=True):
        a.set_xscale("log")
        a.set_xlabel("node activity [MBq]")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle("the expert's scan: the physics limit", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
