"""Would it work on a real robot? The shipped policy and the expert through each perturbation of
sim_harness/perturbation.py's PRESETS, at each strength, on the same held-out episodes.

Each row is `gammapilot closed-loop` with `--perturb NAME:LEVEL` (the service in its own
process, the metrics client, the rollout; the expert reference beside the model), so the
figures are what a user's own run gives. The unperturbed row comes first. Prints one table
(success, coverage against the unperturbed expert's plan, nodes found, contacts, how the
episodes ended) and writes OUT/robustness.md, OUT/robustness.json and OUT/robustness.png (success
against strength, one panel per perturbation). A setting already scored under OUT with the same
model, episodes and seed is reused, so a killed run resumes.

    .venv/bin/python benchmarks/bench_robustness.py [--episodes 10] [--levels mid high] \
        [--perturbations latency pose_lag] [--model LABEL=PATH[:RULE]] [--out runs/robustness]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

COLUMNS = (("success", "success_rate", "{:.0%}"),
           ("coverage vs expert %", "coverage_vs_expert_pct", "{:.1f}"),
           ("nodes found", "detection_rate", "{:.0%}"), ("contacts", "contacts", "{}"),
           ("done", "ends_done", "{}"), ("stopped", "ends_stopped", "{}"),
           ("time limit", "ends_time_limit", "{}"), ("lost", "ends_lost", "{}"))


def settings(names: list[str], levels: list[str]) -> list[tuple[str, str]]:
    """Return the (perturbation, level) pairs to score, the unperturbed one ("none", "") first."""
    return [("none", "")] + [(n, lv) for n in names for lv in levels]


def score(model, name: str, level: str, args, out: Path) -> list[dict]:
    """Return the closed-loop rows (model, then the expert) of one setting; reuse a stored one.

    A stored setting is reused when its model, episodes, seed, stream, step anchor and the
    perturbation's resolved fields (not only its preset's name) are this run's.
    """
    from gammapilot.common.atomic import atomic_write_text
    from gammapilot.pipeline.closed_loop import Evaluation, evaluate
    from gammapilot.sim_harness.perturbation import Perturbation, preset

    suffix = ("" if args.step_anchor == "command" else f"-anchor-{args.step_anchor}") + (
        "" if args.episodes == 10 else f"-{args.episodes}ep")
    folder = out / ((f"{name}-{level}" if level else name) + suffix)
    spec = [f"{name}:{level}"] if level else []
    want = {"model": str(model.path), "episodes": args.episodes, "seed": args.seed,
            "stream": args.stream, "step_anchor": args.step_anchor, "expert": not args.no_expert,
            "fields": Perturbation(**preset(name, level)).to_dict() if level else {}}
    if model.rollout_args:  # the client's options (threshold, ticks, tilt limit)
        want["rollout_args"] = list(model.rollout_args)
    stored = folder / "setting.json"
    if stored.is_file() and json.loads(stored.read_text()) == want:
        return json.loads((folder / "table.json").read_text())["rows"]
    ev = Evaluation(episodes=args.episodes, seed=args.seed, stream=args.stream,
                    references=not args.no_expert, reference_policies=("expert",),
                    pictures="none",
                    perturb=tuple(spec), progress=False, query_timeout_s=args.query_timeout_s,
                    step_anchor=args.step_anchor, workers=args.workers)
    rows = evaluate([model], ev, folder, echo=False)
    atomic_write_text(stored, json.dumps(want, indent=1, sort_keys=True) + "\n")
    return rows


def cell(row: dict, key: str, fmt: str) -> str:
    v = row.get(key)
    return "n/a" if v is None or (isinstance(v, float) and v != v) else fmt.format(v)


def table(results: list[dict]) -> str:
    """Format the results (one entry per setting and policy) as a Markdown table."""
    head = "| perturbation | level | what | policy | " + " | ".join(c[0] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 4)]
    for r in results:
        cells = [cell(r["row"], k, f) for _, k, f in COLUMNS]
        lines.append(f"| {r['perturbation']} | {r['level'] or '-'} | {r['what']} | "
                     f"{r['row']['policy']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(results: list[dict], names: list[str], levels: list[str], path: Path) -> None:
    """Success against strength, one panel per perturbation, the model and the expert."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gammapilot.common.atomic import atomic_path

    cols = min(5, len(names))
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.4 * rows), squeeze=False,
                             sharey=True)
    xs = ["none", *levels]
    base = {r["row"]["policy"]: r["row"]["success_rate"] for r in results
            if r["perturbation"] == "none"}
    for ax, name in zip(axes.flat, names, strict=False):
        for policy, style in ((p, "-o") for p in base):
            ys = [base[policy]] + [next((r["row"]["success_rate"] for r in results
                                         if r["perturbation"] == name and r["level"] == lv
                                         and r["row"]["policy"] == policy), float("nan"))
                                   for lv in levels]
            ax.plot(xs, [100 * y for y in ys], style, label=policy, ms=4)
        ax.set_title(name, fontsize=9)
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    for ax in axes.flat[len(names):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("success %", fontsize=9)
    axes.flat[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("closed-loop success under each perturbation, by strength", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from gammapilot.sim_harness.perturbation import LEVELS, PRESETS, Perturbation, preset

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, metavar="LABEL=PATH[:RULE]",
                   help="the policy (closed-loop --model; default the shipped one, stop rule "
                   "done)")
    p.add_argument("--episodes", type=int, default=10,
                   help="held-out episodes per setting (default 10: two per built-in scene)")
    p.add_argument("--seed", type=int, default=0, help="the episodes' seed (default 0)")
    p.add_argument("--stream", choices=("held_out", "valid"), default="held_out",
                   help="held_out (default) or valid (compare training recipes on these)")
    p.add_argument("--perturbations", nargs="+", choices=list(PRESETS), default=list(PRESETS),
                   metavar="NAME", help=f"which (default all: {', '.join(PRESETS)})")
    p.add_argument("--levels", nargs="+", choices=LEVELS, default=["mid", "high"],
                   help="which strengths (default mid high; low is also there)")
    p.add_argument("--step-anchor", choices=("command", "pose"), default="command",
                   help="rollout --step-anchor for both policies (default command: each step "
                   "starts at the last commanded target; pose: the paper's rule)")
    p.add_argument("--no-expert", action="store_true",
                   help="no expert row (half the time; the expert sees no image)")
    p.add_argument("--workers", type=int, default=1,
                   help="closed-loop --workers: episodes at once against the one service (the "
                   "same summaries as one at a time; default 1)")
    p.add_argument("--query-timeout-s", type=float, default=10.0,
                   help="per-query timeout of the rollout [s] (default 10)")
    p.add_argument("--out", default="runs/robustness", help="folder (default runs/robustness)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes: must be >= 1")
    from gammapilot.models import SHIPPED_NAME, shipped_model
    from gammapilot.pipeline.closed_loop import parse_model

    try:
        model = parse_model(args.model or f"{SHIPPED_NAME}={shipped_model()}:done")
    except ValueError as e:
        p.error(str(e))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = settings(args.perturbations, [lv for lv in LEVELS if lv in args.levels])
    results: list[dict] = []
    t_all = time.perf_counter()
    try:
        from tqdm import tqdm
        bar = tqdm(todo, unit="setting", disable=not sys.stderr.isatty())
    except ImportError:
        bar = todo
    for name, level in bar:
        t0 = time.perf_counter()
        what = "none" if not level else Perturbation(**preset(name, level)).describe()
        rows = score(model, name, level, args, out)
        for row in rows:
            results.append({"perturbation": name, "level": level, "what": what, "row": row})
        mine = next(r for r in rows if r["policy"] == model.label)
        print(f"{name}:{level or '-'} ({what}): {model.label} {mine['success_rate']:.0%}, "
              f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    text = table(results)
    print(text)
    from gammapilot.common.atomic import atomic_write_text

    levels = [lv for lv in LEVELS if lv in args.levels]
    stem = "robustness" + ("" if args.step_anchor == "command" else f"-anchor-{args.step_anchor}") \
        + ("" if args.episodes == 10 else f"-{args.episodes}ep")
    atomic_write_text(out / f"{stem}.md", text + "\n")
    atomic_write_text(out / f"{stem}.json", json.dumps(
        {"model": str(model.path), "episodes": args.episodes, "seed": args.seed,
         "stream": args.stream, "levels": levels, "step_anchor": args.step_anchor,
         "results": results}, indent=1) + "\n")
    plot(results, args.perturbations, levels, out / f"{stem}.png")
    print(f"wrote {out}/{stem}.md, .json, .png ({time.perf_counter() - t_all:.0f} s)",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
