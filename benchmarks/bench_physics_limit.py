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
from _refine_args import (
    add_refine_arguments,
    add_split_argument,
    localise_settings,
    refine_settings,
)


def trial(world, ep, gen, depth_m, activity_mbq, rng, moves=("none",), refine_kw=None,
          pair_m=None, report=None):
    """One node (none when activity is 0; two, `pair_m` apart, when given) under this
    episode's target area, the expert's scan over it (the raster, then each refine move of
    `moves`, the raster's counts the same for each), localised: per move a dict with found
    (the share of the nodes found), err / lat (3-D / x-y error, mm, the found nodes' mean;
    NaN when none), fp (false positives), ambiguity (mm: how far a position about as likely
    lies), offset (the first node's
    x-y distance to the nearest point the probe axis met, m), lines (1: a single raster line,
    the scan under 1 cm wide across its sweep; 2: more), ticks (the raster's), scan_ticks
    (the whole scan's) and crb / crb_lat (the Cramer-Rao bound on the nodes' 3-D / x-y
    position from the whole scan, RMS, mm; inf: the scan does not constrain it). None when a
    node's point misses the tissue. report: the LocaliseConfig of the whole scan's
    localisation (default LocaliseConfig())."""
    import copy

    from gammapilot.client.localise import (
        LocaliseConfig,
        injection_template,
        localise,
        match,
        position_bound,
    )
    from gammapilot.sim_harness.radiotracer import INJECTION, ProbeCounter, _points_in
    from gammapilot.sim_harness.refine import (
        RefineConfig,
        expert_heading,
        planned_scan,
        refine,
    )

    src = ep.sources
    keep = [i for i, k in enumerate(src.kind) if k == INJECTION]
    pos, surf, nrm = (a[keep] for a in (src.position_world, src.surface_world,
                                        src.normal_world))
    depth, act, kind = src.depth_m[keep], src.activity_mbq[keep], [INJECTION] * len(keep)
    if activity_mbq > 0:
        xy = _points_in(ep.polygon, rng, 1)
        if pair_m is not None and len(xy):
            xy = _pair_in(ep.polygon, xy[0], pair_m, rng)
        p, n, hit = world.project_down(xy)
        if not len(xy) or not hit.all():
            return None
        pos = np.vstack([pos, p - depth_m * n])
        surf, nrm = np.vstack([surf, p]), np.vstack([nrm, n])
        depth = np.append(depth, np.full(len(p), depth_m))
        act = np.append(act, np.full(len(p), activity_mbq))
        kind += ["node"] * len(p)
    sources = dataclasses.replace(src, position_world=pos, surface_world=surf, normal_world=nrm,
                                  depth_m=depth, activity_mbq=act, kind=tuple(kind))
    probe, rate = gen.radiation.probe, gen.expert.control_rate_hz
    injection = ({"position": pos[0], "surface": surf[0], "normal": nrm[0]} if keep else None)
    region = np.asarray(ep.polygon.exterior.coords)
    nodes = [i for i, k in enumerate(kind) if k == "node"]
    hits = ep.planned.surface_world[np.all(np.isfinite(ep.planned.surface_world), axis=1), :2]
    out = {}
    for move in moves:
        counter = ProbeCounter(world, sources, probe, rate, copy.deepcopy(rng))
        raster = planned_scan(ep.planned, counter, 1.0 / rate)
        path, scan, _ = refine(
            ep.planned, raster, lambda p, c=counter: planned_scan(p, c, 1.0 / rate), ep.plane,
            world, probe, injection, region, LocaliseConfig().threshold,
            RefineConfig(move=move, **(refine_kw or {})), gen.expert,
            expert_heading(world, ep.polygon), gen.coverage.angle_deg)
        found, _ = localise(scan, probe, injection, report or LocaliseConfig(), region_xy=region)
        m = match(found, pos[nodes], act[nodes], depth[nodes])
        r = {"fp": m["false_positives"], "lines": 1 if _width_across(hits) < 0.01 else 2,
             "ticks": len(ep.planned.time_s), "scan_ticks": len(path.time_s), "found": False,
             "err": np.nan, "lat": np.nan, "ambiguity": np.nan, "offset": np.nan,
             "crb": np.nan, "crb_lat": np.nan}
        if nodes:
            r["offset"] = float(np.min(np.linalg.norm(hits - pos[nodes[0], :2], axis=1)))
            fixed, amp = [np.full(len(scan.counts), scan.dt)], [sources.background_cps]
            if injection is not None:
                fixed.append(injection_template(scan, probe, injection))
                amp.append(act[0])
            cov = position_bound(scan, probe, pos[nodes], act[nodes], np.stack(fixed),
                                 np.array(amp))
            r["crb"] = float(np.mean(1000 * np.sqrt(np.trace(cov, axis1=1, axis2=2))))
            r["crb_lat"] = float(np.mean(1000 * np.sqrt(cov[:, 0, 0] + cov[:, 1, 1])))
            got = [j for j, x in enumerate(m["localisation_errors_mm"]) if x is not None]
            if got:  # found: the share of the nodes found; errors: their mean
                near = [min(range(len(found)), key=lambda k, j=j: np.linalg.norm(
                    found[k].position - pos[nodes[j]])) for j in got]
                r.update(found=len(got) / len(nodes),
                         err=float(np.mean([m["localisation_errors_mm"][j] for j in got])),
                         lat=float(np.mean([m["lateral_errors_mm"][j] for j in got])),
                         ambiguity=float(np.mean([1000 * found[k].ambiguity_m for k in near])))
        out[move] = r
    return out


def _pair_in(polygon, first: np.ndarray, distance_m: float, rng) -> np.ndarray:
    """Return [2, 2]: `first` and a point `distance_m` from it in a uniform direction, both
    under the target area (as the episodes draw their nodes); [0, 2] when 20 directions miss."""
    import shapely

    for _ in range(20):
        phi = rng.uniform(0, 2 * np.pi)
        second = first + distance_m * np.array([np.cos(phi), np.sin(phi)])
        if shapely.contains_xy(polygon, second[0], second[1]):
            return np.vstack([first, second])
    return np.zeros((0, 2))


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
    ap.add_argument("--stream", choices=["held_out", "valid"], default="held_out",
                    help="the episodes: held_out (default) or valid (tune settings there)")
    from gammapilot.sim_harness.refine import MOVES

    ap.add_argument("--moves", nargs="+", default=["none"], choices=MOVES,
                    help="the expert's scan: none (the raster alone, default) and/or the "
                    "count-aware expert's refine moves (sim_harness/refine.py) after it, on the "
                    "same trials and raster counts")
    add_refine_arguments(ap)
    ap.add_argument("--pair-cm", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                    help="two nodes per trial instead of one, this far apart (uniform; the "
                    "second in a uniform direction from the first, both under the target area)")
    add_split_argument(ap)
    ap.add_argument("--plot", default=None, help="also write the curves to this PNG")
    args = ap.parse_args()

    from tqdm import tqdm

    from gammapilot.sim_harness.collect import GeneratorConfig, draw_episode, world_for
    from gammapilot.sim_harness.rollout import STREAMS

    gen = GeneratorConfig(seed=args.seed)
    refine_kw = refine_settings(args)
    report = localise_settings(args)
    worlds: dict = {}
    cells = [(d, a) for d in args.depths_cm for a in args.activities_mbq] + [(0.0, 0.0)]
    results: dict = {m: {c: [] for c in cells} for m in args.moves}
    try:
        eps = []
        for e in range(args.episodes):
            world = world_for(gen.scenes[e % len(gen.scenes)], worlds)
            ep, _, _ = draw_episode(
                world, np.random.default_rng([args.seed, STREAMS[args.stream] + e]), gen,
                record=False)
            eps.append((world, ep))
        for k, (d, a) in enumerate(tqdm(cells, desc="depth x activity")):
            for e, (world, ep) in enumerate(eps):
                rng = np.random.default_rng([args.seed, e, k])
                pair = None if args.pair_cm is None else rng.uniform(*args.pair_cm) / 100
                r = trial(world, ep, gen, d / 100, a, rng, args.moves, refine_kw, pair, report)
                for move, rm in (r or {}).items():
                    results[move][(d, a)].append(rm)
    finally:
        for w in worlds.values():
            w.close()
    what = "two nodes" if args.pair_cm else "one node"
    for move, res in results.items():
        print(f"\n== {what} per trial; the expert's scan with refine moves: {move} ==")
        print_tables(res, args.depths_cm, args.activities_mbq)
    if len(results) > 1:
        print_comparison(results)
    if args.plot:
        plot(results, args.depths_cm, args.activities_mbq, args.plot, what)
        print(f"wrote {args.plot}")
    return 0


def print_comparison(results) -> None:
    """The detection figure's pool side by side: one row per move (the same trials)."""
    print("\nthe pool (nodes >= 1 MBq at <= 2 cm), the same trials and raster counts per move:")
    print("| move | trials | detection % | one line | >= 2 lines | median error mm (3-D / x-y) "
          "| median Cramer-Rao bound mm (3-D / x-y) | false pos./ep. | median scan time x "
          "the raster's |")
    print("|---|---|---|---|---|---|---|---|---|")
    for move, res in results.items():
        pool = _pool(res)
        fp = np.mean([r["fp"] for r in pool] + [r["fp"] for r in res[(0.0, 0.0)]])
        one = [r for r in pool if r["lines"] == 1]
        more = [r for r in pool if r["lines"] == 2]
        ratio = np.median([r["scan_ticks"] / r["ticks"] for r in pool])
        print(f"| {move} | {len(pool)} | {_det(pool):.1f} | {_det(one):.1f} | {_det(more):.1f} | "
              f"{_median(pool, 'err'):.1f} / {_median(pool, 'lat'):.1f} | "
              f"{_median(pool, 'crb'):.1f} / {_median(pool, 'crb_lat'):.1f} | {fp:.2f} | "
              f"{ratio:.2f} |")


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
    print("median Cramer-Rao bound mm (RMS 3-D / x-y) of the same found nodes, from their scan:")
    print(head)
    for d in depths:
        cells = [f"{_median(results[(d, a)], 'crb'):.1f} / "
                 f"{_median(results[(d, a)], 'crb_lat'):.1f}"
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
                  f"{np.median([r['scan_ticks'] for r in rs]) / 10:.1f} s (its raster "
                  f"{np.median([r['ticks'] for r in rs]) / 10:.1f} s), median "
                  f"{np.median([r['scan_ticks'] / r['ticks'] for r in rs]):.2f} x its raster, "
                  f"{_share_within(rs, 1.3):.0f} % of them within 1.3 x")
    print(f"all: {len(pool)} trials, median "
          f"{np.median([r['scan_ticks'] / r['ticks'] for r in pool]):.2f} x its raster, "
          f"{_share_within(pool, 1.3):.0f} % of them within 1.3 x")


def _share_within(rs, factor: float) -> float:
    """Return the % of trials rs whose scan took at most `factor` times its raster's ticks."""
    return 100 * float(np.mean([r["scan_ticks"] <= factor * r["ticks"] for r in rs]))


def _by_offset(pool, lines):
    """(low, high [mm], the trials) of each offset bin, for scans of this many lines."""
    for lo, hi in itertools.pairwise(OFFSET_BINS_MM):
        yield lo, hi, [r for r in pool if r["lines"] == lines and lo <= 1000 * r["offset"] < hi]


def _pool(results):
    """The trials of the detection figure: nodes of >= 1 MBq at <= 2 cm."""
    return [r for (d, a), rs in results.items() if a >= 1.0 and 0 < d <= 2.0 for r in rs]


def plot(results, depths, activities, path, what="one node") -> None:
    """Detection and error against activity per depth (a colour per depth, a line style per
    move, the last move's Cramer-Rao bound as the error's floor), and detection by the node's
    offset from the raster."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from gammapilot.common.atomic import atomic_path

    fig, ax = plt.subplots(1, 3, figsize=(14, 4.4))
    styles = dict(zip(results, ("o-", "s--", "^-.", "d:"), strict=False))
    colours = {d: f"C{i}" for i, d in enumerate(depths)}
    last = list(results)[-1]
    for move, res in results.items():
        for d in depths:
            ax[0].plot(activities, [_det(res[(d, a)]) for a in activities], styles[move],
                       color=colours[d])
            ax[1].plot(activities, [_median(res[(d, a)], "err") for a in activities],
                       styles[move], color=colours[d])
            if move == last:
                ax[1].plot(activities, [_median(res[(d, a)], "crb") for a in activities], ":",
                           color=colours[d], lw=1)
    for a, label in zip(ax[:2], ("detection [%]", "median 3-D localisation error [mm]"),
                        strict=True):
        a.set_xscale("log")
        a.set_xticks(activities, [f"{x:g}" for x in activities])
        a.minorticks_off()
        a.set_xlabel("node activity [MBq]")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[1].set_yscale("log")
    ax[1].set_yticks([1, 2, 3, 5, 10, 20], ["1", "2", "3", "5", "10", "20"])
    depth_keys = [Line2D([], [], color=colours[d], label=f"{d:g} cm deep") for d in depths]
    move_keys = [Line2D([], [], color="k", ls=styles[m][1:], marker=styles[m][0],
                        label=f"refine: {m}") for m in results]
    ax[0].legend(handles=depth_keys + move_keys, fontsize=7)
    ax[1].legend(handles=move_keys + [Line2D([], [], color="k", ls=":", lw=1,
                                             label=f"Cramer-Rao bound ({last})")], fontsize=7)
    mid = [(lo + hi) / 2 for lo, hi in itertools.pairwise(OFFSET_BINS_MM)]
    for move, res in results.items():
        pool = _pool(res)
        for lines, name in ((1, "one raster line"), (2, ">= 2 raster lines")):
            det = [_det(rs) for _, _, rs in _by_offset(pool, lines)]
            ax[2].plot(mid, det, styles[move], color="C0" if lines == 1 else "C1",
                       label=f"{name}, {move}")
    ax[2].axhline(95, color="grey", lw=0.8, ls=":")
    ax[2].set_xlabel("node's x-y distance to the raster [mm]")
    ax[2].set_ylabel("detection [%]")
    ax[2].set_title(">= 1 MBq, <= 2 cm deep", fontsize=9)
    ax[2].grid(alpha=0.3)
    ax[2].legend(fontsize=7)
    fig.suptitle(f"the expert's scan, {what} per trial, after its raster: detection and "
                 "error by refine move", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
