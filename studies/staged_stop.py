"""Does a learned raster before the count-aware policy end more of its scans? In process
(onnxruntime, no service), on the validation seed stream against the count-aware expert's
plan (`closed-loop --refine gain`'s episodes). Prints a table.

A "staged" row runs the raster policy (RASTER) until its learned stop fires (done >=
--raster-threshold two ticks in a row), then, latched, the count-aware policy (REFINE) until
its own stop (done >= THRESHOLD two ticks in a row); an "alone" row runs REFINE from the
start. Both see the same scan memory and counts.

    .venv/bin/python studies/staged_stop.py --episodes 60 --row alone:0.2 --row staged:0.2 \\
        --row alone:0.1 --row staged:0.1

A row is MODE:THRESHOLD (MODE alone or staged; THRESHOLD REFINE's done threshold).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

_MODELS: dict = {}


def _policy(mode: str, threshold: float, raster_threshold: float):
    from gammapilot.client.scan_policy import Guess, ScanPolicy, ScanPolicyConfig

    raster, refine = _MODELS["raster"], _MODELS["refine"]

    def answer(model, obs):
        return model.run({k: np.asarray(obs[k])[None] for k in model.spec.obs_keys})

    class Staged(ScanPolicy):
        name = "staged"

        def reset(self, episode=None):
            super().reset(episode)
            self.latched, self.run, self.latch_tick = mode == "alone", 0, None

        def predict(self, obs):
            if not self.latched:
                d, s, done = answer(raster, obs)
                self.run = self.run + 1 if done[0] >= raster_threshold else 0
                if self.run < 2:
                    return Guess(d[0], s[0], 0.0)
                self.latched, self.latch_tick = True, self.tick
            d, s, done = answer(refine, obs)
            return Guess(d[0], s[0], float(done[0]))

    return Staged(refine.spec, ScanPolicyConfig(stop_rule="done", done_threshold=threshold))


def _job(job: tuple[str, float, float, int, str, str]) -> dict:
    from gammapilot.client.metrics import episode_metrics
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import Harness, RolloutConfig

    mode, threshold, raster_threshold, episode, raster, refine = job
    if not _MODELS:
        from gammapilot.service.model import PolicyModel

        _MODELS.update(raster=PolicyModel(raster, intra_threads=1),
                       refine=PolicyModel(refine, intra_threads=1))
        base = GeneratorConfig(seed=0)
        spec = _MODELS["refine"].spec
        gen = dataclasses.replace(base, image_height=spec.height, image_width=spec.width,
                                  action_horizon=spec.action_horizon,
                                  refine=dataclasses.replace(base.refine, move="gain"))
        steps: list = []
        _MODELS["steps"] = steps
        _MODELS["harness"] = Harness(gen, RolloutConfig(seed=0, stream="valid",
                                                        telemetry_images=False),
                                     lambda kind, p, e: steps.append(p) if kind == "step"
                                     else None)
    steps = _MODELS["steps"]
    steps.clear()
    policy = _policy(mode, threshold, raster_threshold)
    summary = _MODELS["harness"].run_episode(policy, episode, stream="valid")
    m = episode_metrics(steps, summary)
    return {"episode": episode, "end_reason": summary["end_reason"], "success": m["success"],
            "duration_s": m["duration_s"], "latch_tick": policy.latch_tick,
            "found": m.get("detectable_found", 0), "detectable": m.get("nodes_detectable", 0)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--raster", default="models/scan-v1.onnx", help="the raster policy")
    ap.add_argument("--refine", default="runs/scan-count/model.onnx",
                    help="the count-aware policy (configs/scan-count.toml's model)")
    ap.add_argument("--raster-threshold", type=float, default=0.5,
                    help="the raster policy's done threshold (default %(default)s: its card's)")
    ap.add_argument("--episodes", type=int, default=60, help="validation-stream episodes")
    ap.add_argument("--first", type=int, default=0, help="the first episode (default 0)")
    ap.add_argument("--row", action="append", required=True, metavar="MODE:THRESHOLD")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    rows = []
    for text in args.row:
        mode, _, thr = text.partition(":")
        if mode not in ("alone", "staged"):
            ap.error(f"--row {text}: MODE must be alone or staged")
        jobs = [(mode, float(thr), args.raster_threshold, e, args.raster, args.refine)
                for e in range(args.first, args.first + args.episodes)]
        with mp.get_context("spawn").Pool(args.workers) as pool:
            eps = pool.map(_job, jobs, chunksize=1)
        rows.append((text, eps))
        print(json.dumps({"row": text, "episodes": eps}), flush=True)
    print("| row | episodes | success | time limits | nodes found | duration s |")
    print("|---|---|---|---|---|---|")
    for text, eps in rows:
        found = sum(e["found"] for e in eps)
        det = sum(e["detectable"] for e in eps)
        print(f"| {text} | {len(eps)} | {np.mean([e['success'] for e in eps]):.0%} | "
              f"{sum(e['end_reason'] == 'time_limit' for e in eps)} | {found} / {det} | "
              f"{np.mean([e['duration_s'] for e in eps]):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
