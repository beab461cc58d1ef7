"""What node localisation costs a scan, with its fits compiled (client/_fits.py) and in numpy.

    .venv/bin/python benchmarks/bench_localise.py [--episodes 20] [--rounds 2]

Held-out episodes as `gammapilot rollout` draws them (seed 0); the probe follows the expert's
planned raster and its counts are drawn from the episode's count stream (as
benchmarks/bench_refine.py does, without rendering). Each scan is localised as the metrics
client localises it (client/localise.py, under the target area, with the injection site), once
with the compiled EM and Newton fits and once with the numpy form they replaced (kept here as
the reference), taking turns scan by scan. Prints the time per scan of each and
whether both found the same nodes at the same places.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import numpy as np


def fit_amplitudes_numpy(counts, F, iterations=80, init=None, upper=None):
    """The EM fit as numpy wrote it before it was compiled (the reference)."""
    F = np.asarray(F, float)
    denom = np.maximum(F.sum(-1), 1e-30)
    theta = np.ones(F.shape[:-1]) if init is None else np.array(init, float)
    theta = np.maximum(theta, 1e-9)
    for _ in range(iterations):
        lam = np.maximum(np.einsum("...j,...jt->...t", theta, F), 1e-12)
        theta = theta * np.einsum("...jt,...t->...j", F, counts / lam) / denom
        if upper is not None:
            theta = np.minimum(theta, upper[: theta.shape[-1]])
    return theta


def profile_amplitudes_numpy(counts, lam0, F, iterations=12):
    """The Newton fit of one more amplitude as numpy wrote it (the reference)."""
    a = np.maximum((counts - lam0).clip(0) @ F.T / np.maximum((F**2).sum(-1), 1e-30), 0.0)
    for _ in range(iterations):
        lam = lam0 + a[:, None] * F
        g = (counts * F / lam).sum(-1) - F.sum(-1)
        h = -(counts * F**2 / lam**2).sum(-1)
        a = np.maximum(a - g / np.minimum(h, -1e-30), 0.0)
    return a


@contextlib.contextmanager
def numpy_fits():
    """Run localise with the numpy fits."""
    import gammapilot.client.localise as loc

    saved = loc.fit_amplitudes, loc._profile_amplitudes
    loc.fit_amplitudes, loc._profile_amplitudes = fit_amplitudes_numpy, profile_amplitudes_numpy
    try:
        yield
    finally:
        loc.fit_amplitudes, loc._profile_amplitudes = saved


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20, help="held-out episodes (default 20)")
    ap.add_argument("--rounds", type=int, default=2, help="times each scan is localised by "
                    "each form (default 2; the median is reported)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.episodes < 1 or args.rounds < 1:
        ap.error("--episodes and --rounds: must be >= 1")

    from tqdm import tqdm

    from gammapilot.client.localise import localise
    from gammapilot.sim_harness.collect import GeneratorConfig, draw_episode, world_for
    from gammapilot.sim_harness.radiotracer import ProbeCounter
    from gammapilot.sim_harness.refine import injection_of, planned_scan
    from gammapilot.sim_harness.rollout import STREAMS, episode_counts_rng

    gen = GeneratorConfig(seed=args.seed)
    worlds: dict = {}
    scans = []
    try:
        for e in range(args.episodes):
            world = world_for(gen.scenes[e % len(gen.scenes)], worlds)
            ep, _, _ = draw_episode(world, np.random.default_rng(
                [args.seed, STREAMS["held_out"] + e]), gen, record=False)
            rate = gen.expert.control_rate_hz
            counter = ProbeCounter(world, ep.sources, gen.radiation.probe, rate,
                                   episode_counts_rng(args.seed, "held_out", e))
            scans.append((planned_scan(ep.planned, counter, 1.0 / rate),
                          injection_of(ep.sources), np.asarray(ep.polygon.exterior.coords)))
    finally:
        for w in worlds.values():
            w.close()
    probe = gen.radiation.probe
    localise(scans[0][0], probe, scans[0][1], region_xy=scans[0][2])  # the fits compiled first
    times: dict[str, list[float]] = {"compiled": [], "numpy": []}
    found: dict[str, list] = {"compiled": [], "numpy": []}
    for scan, injection, region in tqdm(scans, desc="scans", disable=None):
        for r in range(args.rounds):
            for form in times:
                with numpy_fits() if form == "numpy" else contextlib.nullcontext():
                    t0 = time.perf_counter()
                    nodes, _ = localise(scan, probe, injection, region_xy=region)
                    times[form].append(time.perf_counter() - t0)
                if r == 0:
                    found[form].append(nodes)
    same = sum(len(a) == len(b) for a, b in zip(found["compiled"], found["numpy"], strict=True))
    diff = max((float(np.abs(p.position - q.position).max())
                for a, b in zip(found["compiled"], found["numpy"], strict=True)
                if len(a) == len(b) for p, q in zip(a, b, strict=True)), default=0.0)
    ticks = statistics.median(len(s.counts) for s, _, _ in scans)
    print(f"{args.episodes} held-out scans of seed {args.seed} (median {ticks:.0f} ticks), "
          f"{args.rounds} rounds, the two forms taking turns")
    print("| fits | ms per scan, median | s for all scans |")
    print("|---|---|---|")
    for form, t in times.items():
        print(f"| {form} | {1000 * statistics.median(t):.0f} | {sum(t) / args.rounds:.1f} |")
    print(f"the same number of nodes in {same} of {len(scans)} scans; largest position "
          f"difference {1000 * diff:.2g} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
