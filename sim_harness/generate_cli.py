"""`gammapilot generate`: the demonstration dataset from the command line (and `generate merge`).

Imports only the standard library at module level, like every cli module.
"""

from __future__ import annotations

import argparse

# --refine: sim_harness.refine.MOVES (that module needs numpy; a test checks they agree)
REFINE_MOVES = ("none", "cross", "dwell", "gain")
REFINE_SET_HELP = ("a refine setting (sim_harness.refine.RefineConfig's field, VALUE as JSON), "
                   "e.g. --refine-set transit_speed_m_s=0.03 --refine-set "
                   "'gain_options=[\"near\",\"along\"]'; repeatable")


def add_refine_set_argument(ap: argparse.ArgumentParser) -> None:
    """Add --refine-set KEY=VALUE (sim_harness.refine.with_settings reads them)."""
    ap.add_argument("--refine-set", action="append", default=[], metavar="KEY=VALUE",
                    help=REFINE_SET_HELP)


def add_handoff_arguments(ap: argparse.ArgumentParser, what: str) -> None:
    """Add --handoff and --handoff-set KEY=VALUE (rollout's and closed-loop's)."""
    ap.add_argument("--handoff", action="store_true",
                    help=f"{what}when the learned policy's stop fires, the planner looks again "
                    "where the counts of its scan leave a node open (--refine's moves, planned "
                    "from the ticks it ran), then the scan ends; needs --refine (e.g. gain). "
                    "The references run as they are")
    ap.add_argument("--handoff-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a refine setting for the hand-off's planning only, over --refine-set "
                    "and its own default (open_lr=4), e.g. --handoff-set open_lr=9; repeatable")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `generate` subcommand to the CLI's subparsers."""
    g = sub.add_parser(
        "generate",
        help="generate expert demonstrations into an HDF5 dataset (or: generate merge ...)",
        description="Generate the paper's expert scanning demonstrations (default: 250 from 5 "
        "scenes) into one robomimic-style HDF5 file. Resumable: rerun the same command after "
        "a kill. `gammapilot generate merge A.h5 B.h5 ... --out X.h5` joins shards. "
        "--mesh FILE (repeatable) adds a user's own tissue mesh as a scene, placed by --scale, "
        "--fit-size, --rotate-deg, --offset, --max-faces as in `scene show`; the dataset "
        "records each mesh in full (path, placement, sha256).",
    )
    g.add_argument("action", nargs="?", choices=["merge"], help="merge: join shard files")
    g.add_argument("inputs", nargs="*", help="with merge: the shard files to join")
    g.add_argument("--out", default="runs/data/demos.h5",
                   help="dataset file to write (default %(default)s)")
    g.add_argument("--n-demos", type=int, default=250, help="demonstrations (default 250)")
    g.add_argument(
        "--scenes",
        default=None,
        help="built-in scenes, e.g. 0,1,2,3 (default: all five, or none when --mesh is given)",
    )
    from gammapilot.sim_harness.scene_args import add_mesh_arguments

    add_mesh_arguments(g, repeat=True)
    g.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    g.add_argument("--splits", default=None, metavar="SPLIT,...",
                   help="make only the demonstrations of these splits of the --n-demos draw "
                   "(train, valid, test; default all), e.g. train,valid when nothing will read "
                   "the test split: the same train and valid demonstrations, in 64 %% of the "
                   "time")
    g.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    g.add_argument("--shard", default=None, help="i/n: make only shard i of n (0-based)")
    g.add_argument("--image-size", type=int, default=128, help="square image side [px]")
    g.add_argument("--horizon", type=int, default=10, help="action horizon N [ticks]")
    g.add_argument("--rate-hz", type=float, default=10.0, help="control rate (default 10)")
    g.add_argument("--speed-cm-s", type=float, default=1.0, help="tip speed (default 1 cm/s)")
    g.add_argument("--spacing-cm", type=float, default=2.2, help="swath spacing (default 2.2)")
    g.add_argument(
        "--cover",
        choices=["clipped", "full"],
        default="clipped",
        help="clipped: the paper's raster; full: every point within half a spacing",
    )
    g.add_argument(
        "--sweep-angle-deg",
        type=float,
        default=0.0,
        help="turn the raster lines away from the image rows (default 0)",
    )
    g.add_argument("--no-counts", action="store_true",
                   help="do not simulate the gamma probe's counts (the sources are still drawn "
                   "and recorded)")
    g.add_argument("--refine", choices=REFINE_MOVES, default="none",
                   help="the expert's second look after the raster where its counts leave a "
                   "node open: cross (a pass across the raster through each), dwell, gain "
                   "(each move chosen by its expected information per second), or none "
                   "(default: the paper's raster alone); docs/radiotracer.md")
    add_refine_set_argument(g)
    g.add_argument("--posterior", action="store_true",
                   help="also record the node posterior after every tick's counts "
                   "(client/posterior.py: obs/posterior_p, obs/posterior_mean_world, "
                   "obs/posterior_spread_m): what a count-aware learner may read")
    g.add_argument("--preview", type=int, default=4, help="demonstrations in the picture")
    g.add_argument("--keep-parts", action="store_true", help="keep the per-demo files")
    g.set_defaults(func=_generate)
    from gammapilot.contract.paths import declare_outputs

    declare_outputs(g, files=("out",))


def _generate(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from gammapilot.sim_harness.generate import (
        format_stats,
        generate,
        parse_shard,
        preview_path,
        stats_path,
    )

    out = Path(args.out)
    if args.action == "merge":
        from gammapilot.sim_harness.dataset import merge

        if not args.inputs:
            raise ValueError("merge: give the shard files to join")
        counts = merge(args.inputs, out)
        print(json.dumps({"out": str(out), "splits": counts}))
        return 0
    if args.inputs:
        raise ValueError(f"unexpected arguments {args.inputs} (did you mean `generate merge`?)")
    cfg = generator_config(args)
    shard = parse_shard(args.shard)
    stats = generate(cfg, out, workers=args.workers, shard=shard, keep_parts=args.keep_parts)
    print(format_stats(stats))
    print(f"wrote {out}, {stats_path(out)}")
    if args.preview > 0:
        from gammapilot.sim_harness.preview import write_preview

        print(f"wrote {write_preview(out, preview_path(out), args.preview)}")
    return 0


def generator_config(args: argparse.Namespace):  # -> sim_harness.collect.GeneratorConfig
    """Return the generator config `generate`'s flags describe (sizes, scenes, meshes checked).

    The pipeline compares it with what a dataset records to decide whether to reuse it.
    """
    import dataclasses

    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.planner import CoverageConfig
    from gammapilot.sim_harness.scene_args import (
        builtin_scenes,
        check_distinct_names,
        check_sizes,
        mesh_scenes_from_args,
    )

    check_sizes(args, {"--n-demos": ">= 1", "--horizon": ">= 1", "--rate-hz": "> 0",
                       "--speed-cm-s": "> 0", "--spacing-cm": "> 0", "--preview": ">= 0"})
    meshes = mesh_scenes_from_args(args)
    if args.scenes is None:
        builtins = () if meshes else GeneratorConfig().scenes
    else:
        builtins = builtin_scenes(args.scenes)
    scenes = builtins + meshes
    if not scenes:
        raise ValueError("--scenes: no scene given (name built-in scenes or add --mesh FILE)")
    check_distinct_names(scenes)
    if args.posterior and args.no_counts:
        raise ValueError("--posterior: it is made from the counts; drop --no-counts")
    base = GeneratorConfig()
    cfg = GeneratorConfig(
        n_demos=args.n_demos,
        scenes=scenes,
        seed=args.seed,
        image_height=args.image_size,
        image_width=args.image_size,
        action_horizon=args.horizon,
        target=base.target,
        coverage=CoverageConfig(
            spacing_m=args.spacing_cm / 100, cover=args.cover, angle_deg=args.sweep_angle_deg
        ),
        expert=dataclasses.replace(
            base.expert, speed_m_s=args.speed_cm_s / 100, control_rate_hz=args.rate_hz
        ),
        radiation=dataclasses.replace(base.radiation, counts=not args.no_counts),
        splits=_splits(args.splits),
        refine=refine_config(args.refine, args.refine_set),
        posterior=args.posterior,
    )
    if args.refine != "none" and args.no_counts:
        raise ValueError("--refine: the second look decides from the counts; drop --no-counts")
    return cfg


def refine_config(move: str, items: list[str]):
    """Return the RefineConfig of --refine `move` and its --refine-set `items`.

    Bad settings: a ValueError naming the flag and the field.
    """
    from gammapilot.common.settings import parse_set
    from gammapilot.sim_harness.refine import RefineConfig, with_settings

    return with_settings(RefineConfig(move=move), parse_set(items, "--refine-set"))


def check_handoff(handoff: bool, move: str, items: list[str]) -> None:
    """Refuse --handoff without --refine's moves, and bad --handoff-set settings."""
    from gammapilot.common.settings import parse_set
    from gammapilot.sim_harness.refine import RefineConfig, handoff_settings

    if handoff and move == "none":
        raise ValueError("--handoff: the planner's second looks are --refine's moves; give "
                         "--refine gain (or cross, dwell)")
    if items and not handoff:
        raise ValueError("--handoff-set: the settings are the hand-off's; add --handoff")
    handoff_settings(RefineConfig(move=move), parse_set(items, "--handoff-set"))


def _splits(text: str | None) -> tuple[str, ...]:
    """Return the splits --splits names, in the draw's order (None: every split)."""
    from gammapilot.sim_harness.dataset import SPLITS

    if text is None:
        return SPLITS
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in SPLITS]
    if bad or not names:
        raise ValueError(f"--splits: a comma list of {', '.join(SPLITS)}, got {text!r}")
    # in the draw's order, so the same set gives the same config
    return tuple(s for s in SPLITS if s in names)
