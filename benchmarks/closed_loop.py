"""Closed-loop comparison of exported policies through the inference service, on the same
held-out episodes, as a user runs them: for each model, `gammapilot serve` in its own process,
`gammapilot metrics` listening and `gammapilot rollout` (the expert and zero references once, with
the first model). Prints one table (success, coverage vs the expert, errors, time, end reasons;
and, from the probe's counts, the nodes >= 1 MBq at <= 2 cm, the share found, the median
localisation error and the false positives per episode) and writes it with every report under
--out.

    .venv/bin/python benchmarks/closed_loop.py --episodes 50 \\
        --model one-frame=runs/cpu1.onnx --model memory-stop=runs/memory.onnx:done \\
        --model memory=runs/memory.onnx:motion      # the same model with the motion stop rule

A model is LABEL=PATH[:STOP_RULE[:ORIENTATION[:THRESHOLD[:TICKS]]]] (stop rule auto, done, motion
or both; default auto; orientation policy, surface, limit or limitDEG (`rollout --orientation`,
limit12 = `--orientation limit --tilt-limit-deg 12`); default policy;
the learned stop's done threshold and ticks in a row, `rollout --done-threshold/--done-ticks`,
default 0.5 and 2), e.g. `tuned=runs/policy.onnx:done:policy:0.35:2`.
Episodes cycle the five built-in scenes (50 episodes: 10 per scene).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

from service_common import free_port

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = (("success", "success_rate", "{:.0%}"), ("coverage vs expert %",
           "coverage_vs_expert_pct", "{:.1f}"), ("dist. err. cm", "distance_error_cm", "{:.2f}"),
           ("angle err. deg", "angle_error_deg", "{:.1f}"), ("tilt deg", "tilt_deg", "{:.1f}"),
           ("ticks uncounted %", "uncounted_pct", "{:.1f}"), ("duration s", "duration_s",
           "{:.1f}"), ("contacts", "contacts", "{}"), ("done", "ends_done", "{}"),
           ("stopped", "ends_stopped", "{}"), ("time limit", "ends_time_limit", "{}"),
           ("lost", "ends_lost", "{}"),
           # from the probe's counts (client/localise.py): nodes >= 1 MBq at <= 2 cm
           ("nodes", "nodes_detectable", "{}"), ("nodes found", "detection_rate", "{:.0%}"),
           ("loc. err. mm", "localisation_error_mm", "{:.1f}"),
           ("false pos./ep.", "false_positives_per_episode", "{:.2f}"))


def gammapilot(*args: str) -> list[str]:
    return [sys.executable, "-m", "gammapilot", *args]


def parse_model(text: str) -> tuple[str, Path, str, str, list[str]]:
    """LABEL=PATH[:RULE[:ORIENTATION[:THRESHOLD[:TICKS]]]] -> label, path, rule, orientation and
    the rollout's done-stop arguments."""
    label, sep, rest = text.partition("=")
    if not sep or not label:
        raise SystemExit(f"--model: expected LABEL=PATH[:STOP_RULE[:ORIENTATION[:THRESHOLD"
                         f"[:TICKS]]]], got {text!r}")
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", label):
        raise SystemExit(f"--model {label}: a label is 1-64 of A-Z a-z 0-9 _ . - (a Zenoh key "
                         "chunk)")
    path, *fields = rest.split(":")
    if len(fields) > 4:
        raise SystemExit(f"--model {label}: at most RULE:ORIENTATION:THRESHOLD:TICKS after the "
                         f"path, got {':'.join(fields)!r}")
    rule, orientation, threshold, ticks = (fields + [""] * 4)[:4]
    rule, orientation = rule or "auto", orientation or "policy"
    if rule not in ("auto", "done", "motion", "both"):
        raise SystemExit(f"--model {label}: stop rule must be auto, done, motion or both")
    stop: list[str] = []
    limit = re.fullmatch(r"limit(\d+(?:\.\d+)?)?", orientation)
    if limit:
        orientation = "limit"
        stop += ["--tilt-limit-deg", limit.group(1)] if limit.group(1) else []
    elif orientation not in ("policy", "surface"):
        raise SystemExit(f"--model {label}: orientation must be policy, surface, limit or "
                         f"limitDEG (e.g. limit12), got {orientation!r}")
    if threshold:
        try:
            ok = 0 < float(threshold) <= 1
        except ValueError:
            ok = False
        if not ok:
            raise SystemExit(f"--model {label}: the done threshold must be a number in (0, 1], "
                             f"got {threshold!r}")
        stop += ["--done-threshold", threshold]
    if ticks:
        if not ticks.isdigit() or int(ticks) < 1:
            raise SystemExit(f"--model {label}: the done ticks must be an integer >= 1, got "
                             f"{ticks!r}")
        stop += ["--done-ticks", ticks]
    if not Path(path).is_file():
        raise SystemExit(f"--model {label}: {path} not found")
    return label, Path(path), rule, orientation, stop


def run_one(label: str, model: Path, rule: str, episodes: int, refs: bool, out: Path,
            seed: int, scene: str | None = None, orientation: str = "policy",
            query_timeout_s: float = 2.0, stop: list[str] | None = None) -> list[dict]:
    """Serve one model, roll it out, collect its report; returns the report's policy rows."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    serve = subprocess.Popen(gammapilot("serve", "--model", str(model), "--listen", endpoint,
                                        "--metrics-port", "0", "--log-level", "warning"),
                             cwd=ROOT, env=env)
    try:
        subprocess.run(gammapilot("health", "--connect", endpoint, "--wait", "60", "--quiet"),
                       cwd=ROOT, check=True, env=env)
        report = out / label
        metrics = subprocess.Popen(
            gammapilot("metrics", "--connect", endpoint, "--expect",
                       str(episodes * (3 if refs else 1)), "--timeout-s", "7200",
                       "--out-dir", str(report), "--no-video"),
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
        args = ["rollout", "--episodes", str(episodes), "--connect", endpoint, "--seed",
                str(seed), "--wait-metrics-s", "30", "--label", label, "--stop-rule", rule,
                "--orientation", orientation, "--run", "cmp", "--no-images",
                "--timeout-s", str(query_timeout_s), *(stop or [])]
        args += ["--scene", scene] if scene is not None else []
        try:
            subprocess.run(gammapilot(*args, *([] if refs else ["--no-references"])),
                           cwd=ROOT, check=True, env=env, stdout=subprocess.DEVNULL)
            if metrics.wait(timeout=600) != 0:
                raise SystemExit(f"{label}: the metrics client failed")
        finally:
            if metrics.poll() is None:
                metrics.kill()
        return json.loads((report / "report.json").read_text())["policies"]
    finally:
        serve.terminate()
        serve.wait(timeout=60)


def _finite(v) -> bool:
    return v is not None and not (isinstance(v, float) and not math.isfinite(v))


def table(rows: list[dict]) -> str:
    head = "| policy | episodes | " + " | ".join(c[0] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for r in rows:
        cells = [fmt.format(r[k]) if _finite(r.get(k)) else "n/a" for _, k, fmt in COLUMNS]
        lines.append(f"| {r['policy']} | {r['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", required=True,
                    metavar="LABEL=PATH[:RULE[:ORIENTATION[:THRESHOLD[:TICKS]]]]")
    ap.add_argument("--episodes", type=int, default=50, help="held-out episodes per policy")
    ap.add_argument("--seed", type=int, default=0, help="the dataset seed (held-out stream)")
    ap.add_argument("--out", default="runs/closed_loop", help="report folder")
    ap.add_argument("--no-references", action="store_true",
                    help="no expert and zero rows (e.g. more models beside an earlier run)")
    ap.add_argument("--scene", default=None,
                    help="only this built-in scene (default: cycle the five)")
    ap.add_argument("--query-timeout-s", type=float, default=2.0,
                    help="the rollout's per-query timeout [s] (longer on a loaded machine: an "
                    "answer later than this loses the episode)")
    args = ap.parse_args()
    if not args.query_timeout_s > 0:
        raise SystemExit(f"--query-timeout-s: must be > 0, got {args.query_timeout_s}")
    models = [parse_model(m) for m in args.model]
    out = Path(args.out)
    rows: list[dict] = []
    refs: list[dict] = []
    for i, (label, path, rule, orientation, stop) in enumerate(models):
        got = run_one(label, path, rule, args.episodes, i == 0 and not args.no_references, out,
                      args.seed, args.scene, orientation, args.query_timeout_s, stop)
        rows += [r for r in got if r["policy"] == label]
        if i == 0:
            refs = [r for r in got if r["policy"] in ("expert", "zero")]
        print(table([r for r in got if r["policy"] == label]).splitlines()[-1], flush=True)
    rows += refs
    text = table(rows)
    (out / "table.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
