"""`gammapilot closed-loop` and `gammapilot pipeline`.

Standard library only at module level (see gammapilot.py); the handlers import the rest when
they run.
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `closed-loop` and `pipeline` subcommands to the CLI's subparsers."""
    c = sub.add_parser(
        "closed-loop",
        help="score exported policies in closed loop through the service, on the same "
        "held-out episodes (one table)",
        description="For each --model: `gammapilot serve` in its own process, `gammapilot "
        "metrics` listening and `gammapilot rollout` on the same held-out episodes (the "
        "expert and zero references beside the first model). Prints and writes one table "
        "(OUT/table.md, OUT/table.json): success, coverage vs the expert, errors, time, how "
        "the episodes ended, and the nodes found from the probe's counts; OUT/<label>/report "
        "holds each model's report with a picture per episode.",
    )
    c.add_argument("--model", action="append", default=[],
                   metavar="LABEL=PATH[:RULE[:ORIENTATION[:THRESHOLD[:TICKS]]]]",
                   help="a policy (repeatable): RULE the stop rule (auto, done, motion, both; "
                   "default auto), ORIENTATION policy, surface, limit or limitDEG, THRESHOLD "
                   "and TICKS the learned stop's (rollout --done-threshold/--done-ticks); "
                   "e.g. scan=models/scan-v1.onnx:done")
    c.add_argument("--shipped", action="store_true",
                   help="also score the shipped policy (models/scan-v1.onnx, stop rule done) "
                   "after the --model ones")
    c.add_argument("--episodes", type=int, default=50,
                   help="held-out episodes per policy (default 50: 10 per built-in scene)")
    c.add_argument("--seed", type=int, default=0,
                   help="the episode stream's seed (default 0; held out of every dataset)")
    from gammapilot.sim_harness.rollout_cli import STREAM_NAMES

    c.add_argument("--stream", choices=[s for s in STREAM_NAMES if s != "train"],
                   default="held_out",
                   help="held_out (default: the draws no dataset holds, what the README's "
                   "table scores) or valid (the validation demonstrations' episodes: compare "
                   "and tune on these, never on the held-out ones)")
    c.add_argument("--out", default="runs/closed_loop", help="report folder (default "
                   "runs/closed_loop)")
    c.add_argument("--no-references", action="store_true",
                   help="no expert and zero rows")
    c.add_argument("--query-timeout-s", type=float, default=10.0,
                   help="per-query timeout of the rollout [s] (default 10; an answer later than "
                   "this loses the episode)")
    c.add_argument("--video", action="store_true",
                   help="record camera images and write an MP4 per episode (slower)")
    from gammapilot.client.cli import PICTURES

    c.add_argument("--pictures", choices=PICTURES, default="all",
                   help="which episodes get their top view and count-rate map in the reports: "
                   "all (default), failed (those that did not succeed; the pipeline's choice, "
                   "a third of the evaluation's CPU saved) or none")
    c.add_argument("--scene", default=None,
                   help="only this built-in scene (default: cycle the five)")
    from gammapilot.sim_harness.scene_args import add_mesh_arguments

    add_mesh_arguments(c)
    from gammapilot.sim_harness.perturbation import add_perturb_argument

    add_perturb_argument(c)
    c.add_argument("--workers", type=int, default=1,
                   help="rollout --workers: episodes at once, one process each, against the "
                   "model's service (default 1; the same summaries either way)")
    c.add_argument("--step-anchor", default="command", choices=["command", "pose"],
                   help="rollout --step-anchor for every policy: where each tick's step starts "
                   "(command, default: the last commanded target; pose: the reported pose)")
    from gammapilot.sim_harness.generate_cli import (  # not the planner's import
        REFINE_MOVES,
        add_handoff_arguments,
        add_refine_set_argument,
    )

    c.add_argument("--refine", default="none", choices=REFINE_MOVES,
                   help="rollout --refine for every policy: the expert's plan with its "
                   "count-aware moves after the raster (the reference a count-aware policy is "
                   "measured against: its labels, time limit and nodes); default none")
    add_handoff_arguments(c, "rollout --handoff for every model: ")
    add_refine_set_argument(c)
    c.set_defaults(func=_closed_loop)

    p = sub.add_parser(
        "pipeline",
        help="from nothing to a scored policy: generate, train the members, export the "
        "ensemble, evaluate in closed loop, report",
        description="Run a recipe (e.g. configs/scan.toml, the shipped policy's): `generate` "
        "the demonstrations, `train` each member (side by side while the cores allow), "
        "`export` them as one ensemble, score it with `closed-loop` on the held-out episodes "
        "of each seed, and write OUT/report.md and OUT/card.json. Each step's output is "
        "reused when present and made from the same inputs, so a killed run resumes; each "
        "step prints its wall time.",
    )
    p.add_argument("recipe", nargs="?", default="configs/scan.toml",
                   help="recipe file (default configs/scan.toml)")
    p.add_argument("--out", default=None, help="run folder (default runs/<recipe name>)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="change a recipe field for this run, e.g. --set train.seed=1 or --set "
                   "generate.n_demos=40 (VALUE as JSON, else a string); repeatable")
    p.add_argument("--steps", default=None, metavar="LIST",
                   help="only these steps, e.g. generate,train (default: all of generate, "
                   "train, export, evaluate, report)")
    p.add_argument("--ship", default=None, metavar="FILE.onnx",
                   help="after the report, copy the model there with its card (FILE.card.json "
                   "and FILE.md beside it), e.g. models/scan-v1.onnx")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_pipeline)


def _scene_args(args: argparse.Namespace) -> tuple[str, ...]:
    """Return the rollout flags for --scene / --mesh and the placement flags that were given."""
    out: list[str] = []
    for dest in ("scene", "mesh", "scale", "fit_size", "rotate_deg", "offset", "max_faces"):
        value = getattr(args, dest, None)
        if value is None:  # every one of these flags defaults to None: not given
            continue
        if isinstance(value, list | tuple):
            value = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
        out += [f"--{dest.replace('_', '-')}", str(value)]
    return tuple(out)


def _closed_loop(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gammapilot.pipeline.closed_loop import Evaluation, evaluate, parse_model, table

    if args.episodes < 1:
        raise ValueError(f"--episodes: must be >= 1, got {args.episodes}")
    if args.workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {args.workers}")
    if not args.query_timeout_s > 0:
        raise ValueError(f"--query-timeout-s: must be > 0, got {args.query_timeout_s}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    models = [parse_model(m) for m in args.model]
    if args.shipped:
        from gammapilot.models import SHIPPED_NAME, shipped_model

        models.append(parse_model(f"{SHIPPED_NAME}={shipped_model()}:done"))
    if not models:
        raise ValueError("--model: give at least one model (or --shipped)")
    if args.mesh is not None and not Path(args.mesh).is_file():
        raise ValueError(f"--mesh {args.mesh}: " + ("is a folder; give the mesh file"
                         if Path(args.mesh).is_dir() else "mesh file not found"))
    from gammapilot.sim_harness.perturbation import parse_perturbation

    parse_perturbation(args.perturb)  # a bad --perturb: now, not after the service is up
    from gammapilot.sim_harness.generate_cli import check_handoff, refine_config

    refine_config(args.refine, args.refine_set)  # a bad --refine-set: likewise
    check_handoff(args.handoff, args.refine, args.handoff_set)
    ev = Evaluation(episodes=args.episodes, seed=args.seed, stream=args.stream,
                    references=not args.no_references,
                    scene_args=_scene_args(args), query_timeout_s=args.query_timeout_s,
                    video=args.video, pictures=args.pictures, perturb=tuple(args.perturb),
                    step_anchor=args.step_anchor, workers=args.workers, refine=args.refine,
                    handoff=args.handoff, refine_set=tuple(args.refine_set),
                    handoff_set=tuple(args.handoff_set))
    rows = evaluate(models, ev, out)
    print(table(rows))
    print(f"wrote {out / 'table.md'}, {out / 'table.json'}; reports under {out}/<label>/report")
    return 0


def _pipeline(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gammapilot.pipeline.recipe import load_recipe
    from gammapilot.pipeline.run import STEPS, Pipeline

    steps = STEPS
    if args.steps is not None:
        steps = tuple(s.strip() for s in args.steps.split(",") if s.strip())
        bad = [s for s in steps if s not in STEPS]
        if bad or not steps:
            raise ValueError(f"--steps: {', '.join(bad) or 'none given'}: choose from "
                             f"{', '.join(STEPS)}")
    for flag, value in (("--out", args.out), ("--ship", args.ship)):
        if value is not None and Path(value).exists() and (flag == "--out") != Path(
                value).is_dir():
            raise ValueError(f"{flag} {value}: exists and is not a "
                             f"{'folder' if flag == '--out' else 'file'}")
    if args.ship is not None and Path(args.ship).suffix != ".onnx":
        raise ValueError(f"--ship {args.ship}: give the .onnx file to write")
    recipe = load_recipe(args.recipe, args.set)
    out = Path(args.out or f"runs/{recipe.name}")
    pipe = Pipeline(recipe, out, progress=not args.quiet)
    pipe.run(steps)
    if args.ship:
        print(pipe.ship(args.ship))
    print(json.dumps({"out": str(out), "report": str(out / "report.md")}))
    return 0
