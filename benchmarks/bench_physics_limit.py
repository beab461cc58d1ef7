"""The physics limit: how often the expert's scan finds one sentinel node, and how well it
localises it, against the node's depth and activity.

    .venv/bin/python benchmarks/bench_physics_limit.py [--episodes 10] [--plot runs/limit.png]

Held-out episodes (scene, target area, camera as `gammapilot rollout` draws them) keep their
drawn injection site and background; the drawn nodes are replaced by one node per trial, under
a uniform point of the target area, at each depth and activity of the grid. The probe follows
the expert's planned path (what the expert executes in the closed loop, without rendering),
counts are drawn per tick, and client/localise.py finds what it can (under the target area,
0.5-3 cm deep). A trial with no node counts the false positives. Prints, per depth (rows) and
activity (columns): detection %, then the median localisation error [mm] (3-D / x-y) of the
found nodes; the false positives per episode; the detection figure (nodes >= 1 MBq at <= 2 cm,
pooled); and the same trials by the scan's shape (one raster line or more) and the node's
distance to the scanned line, with the found nodes' ambiguity (how far a position about as
likely lies): why the figure falls short where it does.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools

import numpy as np


def trial(world, ep, probe, depth_m, activity_mbq, rng):
    """One node (none when activity is 0) under this episode's target area, the expert's scan
    over it, localised: a dict with found (bool), err / lat (3-D / x-y error, m; NaN when
    missed), fp (false positives), ambiguity (m: how far a position about as likely lies),
    offset (the node's x-y distance to the nearest point the probe axis met, m) and lines (1:
    a single raster line, the scan under 1 cm wide across its sweep; 2: more)."""
    from gammapilot.client.gamma import probe_axis
    from gammapilot.client.localise import Scan, localise, match
    from gammapilot.sim_harness.radiotracer import INJECTION, ProbeCounter, _points_in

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
    found, _ = localise(scan, probe, injection,
                        region_xy=np.asarray(ep.polygon.exterior.coords))
    nodes = [i for i, k in enumerate(kind) if k == "node"]
    m = match(found, pos[nodes], act[nodes], depth[nodes])
    hits = ep.planned.surface_world[np.all(np.isfinite(ep.planned.surface_world), axis=1), :2]
    out = {"fp": m["false_positives"], "lines": 1 if _width_across(hits) < 0.01 else 2,
           "ticks": len(poses), "found": False, "err": np.nan, "lat": np.nan,
           "ambiguity": np.nan, "offset": np.nan}
    if nodes:
        out["offset"] = float(np.min(np.linalg.norm(hits - pos[nodes[0], :2], axis=1)))
        err, lat = m["localisation_errors_mm"][0], m["lateral_errors_mm"][0]
        if err is not None:
            i = min(range(len(found)), key=lambda k: np.linalg.norm(found[k].position
                                                                    - pos[nodes[0]]))
            out.update(found=True, err=err, lat=lat, ambiguity=1000 * found[i].ambiguity_m)
    return out


def _width_across(xy: np.ndarray) -> float:
    """Extent [m] of points [N, 2] across their main direction (a single raster line: ~0)."""
    if len(xy) < 2:
        return 0.0
    c = xy - xy.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return float(np.ptp(c @ vt[-1]))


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

    from gammapilot.sim_harness.collect import GeneratorConfig, draw_episode, world_for
    from gammapilot.sim_harness.rollout import HELD_OUT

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


def _det(rs) -> float:
    return 100 * float(np.mean([r["found"] for r in rs])) if rs else float("nan")


def _median(rs, key) -> float:
    v = [r[key] for r in rs if r["found"]]
    return float(np.median(v)) if v else float("nan")


OFFSET_BINS_MM = (0, 4, 8, 12, 16, 25)


def print_tables(results, depths, activities) -> None:
    head = "depth cm " + "".join(f"{a:>14.2f}" for a in activities)
    print(f"detection % (of {len(results[(depths[0], activities[0])])} episodes), by activity "
          "[MBq]:")
    print(head)
    for d in depths:
        print(f"{d:8.1f} " + "".join(f"{_det(results[(d, a)]):14.0f}" for a in activities))
    print("median localisation error mm, 3-D / x-y, of the found:")
    print(head)
    for d in depths:
        cells = [f"{_median(results[(d, a)], 'err'):.1f} / {_median(results[(d, a)], 'lat'):.1f}"
                 if any(r["found"] for r in results[(d, a)]) else "-" for a in activities]
        print(f"{d:8.1f} " + "".join(f"{c:>14s}" for c in cells))
    fp_node = np.mean([r["fp"] for c, rs in results.items() if c != (0.0, 0.0) for r in rs])
    fp_none = np.mean([r["fp"] for r in results[(0.0, 0.0)]])
    print(f"false positives per episode: {fp_none:.2f} without a node, {fp_node:.2f} beside one")
    pool = _pool(results)
    if not pool:
        return
    fp = np.mean([r["fp"] for r in pool] + [r["fp"] for r in results[(0.0, 0.0)]])
    print(f"\nthe detection target's pool, nodes >= 1 MBq at <= 2 cm ({len(pool)} trials): "
          f"detection {_det(pool):.1f} %, median error {_median(pool, 'err'):.1f} mm 3-D "
          f"({_median(pool, 'lat'):.1f} x-y), {fp:.2f} false positives per episode "
          "(with and without a node)")
    print("\nwhy, by the scan's shape and the node's offset from it (x-y distance to the "
          "nearest point the probe axis met), the same trials:")
    print(f"{'scan':>12} {'offset mm':>10} {'trials':>7} {'detected %':>11} {'err mm':>7} "
          f"{'ambiguity mm':>13}")
    for lines, name in ((1, "one line"), (2, ">= 2 lines")):
        for lo, hi, rs in _by_offset(pool, lines):
            if rs:
                print(f"{name:>12} {f'{lo}-{hi}':>10} {len(rs):7d} {_det(rs):11.0f} "
                      f"{_median(rs, 'err'):7.1f} {_median(rs, 'ambiguity'):13.1f}")
    for lines, name in ((1, "one line"), (2, ">= 2 lines")):
        rs = [r for r in pool if r["lines"] == lines]
        if rs:
            print(f"{name}: {len(rs)} trials ({100 * len(rs) / len(pool):.0f} %), detection "
                  f"{_det(rs):.1f} %, median error {_median(rs, 'err'):.1f} mm, median scan "
                  f"{np.median([r['ticks'] for r in rs]) / 10:.1f} s")


def _by_offset(pool, lines):
    """(low, high [mm], the trials) of each offset bin, for scans of this many lines."""
    for lo, hi in itertools.pairwise(OFFSET_BINS_MM):
        yield lo, hi, [r for r in pool if r["lines"] == lines and lo <= 1000 * r["offset"] < hi]


def _pool(results):
    """The trials of the detection figure: nodes of >= 1 MBq at <= 2 cm."""
    return [r for (d, a), rs in results.items() if a >= 1.0 and 0 < d <= 2.0 for r in rs]


def plot(results, depths, activities, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gammapilot.common.atomic import atomic_path

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for d in depths:
        ax[0].plot(activities, [_det(results[(d, a)]) for a in activities], "o-",
                   label=f"{d:g} cm deep")
        ax[1].plot(activities, [_median(results[(d, a)], "err") for a in activities], "o-",
                   label=f"{d:g} cm deep")
    for a, label in zip(ax[:2], ("detection [%]", "median 3-D localisation error [mm]"),
                        strict=True):
        a.set_xscale("log")
        a.set_xlabel("node activity [MBq]")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    pool = _pool(results)
    mid = [(lo + hi) / 2 for lo, hi in itertools.pairwise(OFFSET_BINS_MM)]
    for lines, name in ((1, "one raster line"), (2, ">= 2 raster lines")):
        bins = [rs for _, _, rs in _by_offset(pool, lines)]
        det, err = [_det(rs) for rs in bins], [_median(rs, "err") for rs in bins]
        ax[2].plot(mid, det, "o-", label=f"detection, {name}")
        ax[2].plot(mid, err, "s--", label=f"median error mm, {name}")
    ax[2].axhline(95, color="grey", lw=0.8, ls=":")
    ax[2].axhline(5, color="grey", lw=0.8, ls=":")
    ax[2].set_xlabel("node's x-y distance to the scanned line [mm]")
    ax[2].set_ylabel("detection [%] / error [mm]")
    ax[2].set_title(">= 1 MBq, <= 2 cm deep", fontsize=9)
    ax[2].grid(alpha=0.3)
    ax[2].legend(fontsize=7)
    fig.suptitle("the expert's scan: the physics limit", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
