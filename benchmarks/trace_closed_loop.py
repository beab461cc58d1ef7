"""Why a closed-loop episode failed, tick by tick: a trained run in process (no service) on
validation-stream episodes (never the held-out ones the reports use), printing per episode its
end, coverage against the expert's and, every few ticks and wherever done rises, the policy's
done probability, |dp|, its tilt from the surface normal (over 15 degrees a tick does not count
for coverage), the length of the plan still ahead of the probe, the start of a skipped stretch
behind it (the revisit expert's "gap") and the plan index the probe is at.

    .venv/bin/python benchmarks/trace_closed_loop.py runs/train/coverage --episodes 0-19
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gammapilot.client.metrics import episode_metrics
from gammapilot.dagger.loop import _WORKER, _harness, _policy
from gammapilot.sim_harness.rollout import ExpertTracker
from gammapilot.training.dataset import dataset_attrs


def episodes(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a training run directory")
    ap.add_argument("--data", default="runs/data/demos.h5", help="its demonstrations file")
    ap.add_argument("--episodes", type=episodes, default=episodes("0-9"),
                    help="validation-stream episodes, e.g. 0-19 or 2,13 (default 0-9)")
    ap.add_argument("--every", type=int, default=3, help="print every this many ticks")
    ap.add_argument("--failures-only", action="store_true", help="trace only failed episodes")
    args = ap.parse_args()
    gen_json = json.dumps(dataset_attrs(args.data)["generator_config"])
    harness, policy = _harness(gen_json, 0, "revisit"), _policy(args.run)
    predict = policy.predict
    ok = 0
    for e in args.episodes:
        _, ep = harness.draw(e, None, "valid")
        tracker = ExpertTracker(ep, policy.spec.action_horizon, revisit=True)
        trace = []

        def traced(obs, tracker=tracker, trace=trace):
            guess = predict(obs)
            tip = tracker.camera.pose_in_world(np.asarray(obs["pose"], np.float64))
            tracker.delta(tip)  # locates the tip and marks what it passed
            trace.append((guess.done, 100 * float(np.linalg.norm(guess.delta[:3])),
                          100 * tracker.remaining_m(tip), tracker.gap(), tracker.k))
            return guess

        policy.predict = traced
        _WORKER["steps"].clear()
        _WORKER["summaries"].clear()
        summary = harness.run_episode(policy, e, run="trace", stream="valid")
        steps = list(_WORKER["steps"])
        m = episode_metrics(steps, summary)
        tilt = [math.degrees(float(s["tilt_rad"][0])) for s in steps]
        ok += bool(m["success"])
        print(f"episode {e}: {summary['end_reason']} after {len(trace)} ticks (plan "
              f"{len(tracker.planned)}), coverage {m['coverage_vs_expert']:.0%} of the expert's, "
              f"{'success' if m['success'] else 'FAILED'}")
        if args.failures_only and m["success"]:
            continue
        for t, (done, dp, rest, gap, k) in enumerate(trace):
            if t % args.every == 0 or (done or 0) > 0.1 or t >= len(trace) - 3:
                tl = f"{tilt[t]:5.1f}" if t < len(tilt) else "  nan"
                print(f"  tick {t:3d}  done {done if done is not None else float('nan'):.3f}"
                      f"  |dp| {dp:.2f} cm  tilt {tl} deg  plan left {rest:.2f} cm  gap {gap}"
                      f"  at {k}")
    print(f"success {ok} of {len(args.episodes)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
