"""Closed-loop success of one trained run under several stop rules, on the validation seed
stream (never the held-out one the reports use), in process (no service): how many ticks of
done >= threshold end a scan. Prints a table.

    .venv/bin/python benchmarks/stop_rule_sweep.py runs/train/memory --episodes 20 \\
        --rule done:0.5:2 --rule done:0.5:4 --rule done:0.7:3 --rule both:0.5:3

A rule is STOP_RULE:THRESHOLD:TICKS (client.scan_policy.ScanPolicyConfig stop_rule,
done_threshold, done_ticks).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gammapilot.dagger.loop import _map, score
from gammapilot.training.dataset import dataset_attrs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a training run directory")
    ap.add_argument("--data", default="runs/data/demos.h5", help="its demonstrations file")
    ap.add_argument("--episodes", type=int, default=20, help="validation-stream episodes")
    ap.add_argument("--rule", action="append", required=True, metavar="RULE:THRESHOLD:TICKS")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    gen_json = json.dumps(dataset_attrs(args.data)["generator_config"])
    rows = []
    for text in args.rule:
        rule, threshold, ticks = text.split(":")
        stop = {"stop_rule": rule, "done_threshold": float(threshold), "done_ticks": int(ticks)}
        jobs = [dict(run=args.run, gen_json=gen_json, seed=0, episode=e, stream="valid",
                     beta=0.0, name="sweep", iteration=0, stop=stop)
                for e in range(args.episodes)]
        s = score(_map(jobs, args.workers, text, True))
        rows.append((text, s))
        print(f"{text}: success {s['success']:.0%}", flush=True)
    print("| stop rule:threshold:ticks | episodes | success | coverage vs expert % | ends |")
    print("|---|---|---|---|---|")
    for text, s in rows:
        print(f"| {text} | {s['episodes']} | {s['success']:.0%} | "
              f"{100 * s['coverage_vs_expert']:.1f} | {s['end_reasons']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
