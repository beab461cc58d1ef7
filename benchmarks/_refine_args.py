"""Shared by the refine benchmarks: the command-line flags of sim_harness.refine.RefineConfig.

Every flag defaults to RefineConfig's own value; `refine_settings` turns the parsed flags into
RefineConfig's keyword arguments (in its units: m, not the flags' cm and mm).
"""

from __future__ import annotations

import argparse


def add_refine_arguments(ap: argparse.ArgumentParser) -> None:
    """Add the refine settings' flags (all but `move`, which each benchmark takes its way)."""
    from gammapilot.sim_harness.refine import GAIN_OPTIONS, RefineConfig

    d = RefineConfig()
    ap.add_argument("--open-lr", type=float, default=d.open_lr,
                    help=f"the 2 ln LR from which a candidate is looked at again "
                    f"(default {d.open_lr:g})")
    ap.add_argument("--ambiguity-mm", type=float, default=1000 * d.ambiguity_m,
                    help="move cross: a found node this ambiguous is looked at again")
    ap.add_argument("--cross-half-cm", type=float, default=100 * d.cross_half_m,
                    help="move cross: a crossing pass's reach to each side")
    ap.add_argument("--dwell-s", type=float, default=d.dwell_s)
    ap.add_argument("--rounds", type=int, default=d.rounds,
                    help="localise and look again at most this many times")
    ap.add_argument("--reaches-cm", type=float, nargs="+",
                    default=[100 * r for r in d.reaches_m],
                    help="move gain: the crossing passes' reaches it weighs")
    ap.add_argument("--min-gain-nats", type=float, default=d.min_gain_nats,
                    help="move gain: the least expected information gain a move is taken for")
    ap.add_argument("--resolution-mm", type=float, default=1000 * d.resolution_m,
                    help="move gain: what is worth knowing of a position")
    ap.add_argument("--gain-options", nargs="+", default=list(d.gain_options),
                    choices=GAIN_OPTIONS, help="move gain: the kinds of move it weighs (cross: "
                    "a crossing pass; dwell; near: a crossing pass at --near-standoff-cm; along: "
                    "a pass along the raster's lines there; tilt: a crossing pass there and back, "
                    "the probe tilted to either side)")
    ap.add_argument("--tilt-deg", type=float, default=d.tilt_deg,
                    help="move gain: the tilt option's tilt to either side")
    ap.add_argument("--search-passes", type=int, default=d.search_passes,
                    help="move gain: at most this many passes along the lines, nearer the "
                    "tissue, over where the scan would not see a node at the detection limit "
                    f"(default {d.search_passes})")
    ap.add_argument("--search-lr", type=float, default=d.search_lr,
                    help="move gain: 'would not see': its expected 2 ln LR below this")
    ap.add_argument("--search-min-share", type=float, default=d.search_min_share,
                    help="move gain: a search pass only where at least this share of the "
                    f"target area would not see the node (0: wherever any; default "
                    f"{d.search_min_share:g})")
    ap.add_argument("--decide-lr", type=float, default=d.decide_lr,
                    help="move gain: a candidate at least this sure (2 ln LR), and no more "
                    "ambiguous than --decide-ambiguity-mm, gets no move (0: none, every "
                    f"one is weighed; default {d.decide_lr:g})")
    ap.add_argument("--decide-ambiguity-mm", type=float, default=1000 * d.decide_ambiguity_m,
                    help="move gain: see --decide-lr")
    ap.add_argument("--budget-x", type=float, default=d.budget_x,
                    help="move gain: the whole scan at most this many times the raster's "
                    "duration, moves that would end later not taken (0: no budget; default "
                    f"{d.budget_x:g})")
    ap.add_argument("--transit-speed-cm-s", type=float, default=100 * d.transit_speed_m_s,
                    help="move gain: the speed between passes (to a pass, down and up; 0: the "
                    "expert's 1 cm/s)")
    ap.add_argument("--pass-speeds-cm-s", type=float, nargs="+",
                    default=[100 * v for v in d.pass_speeds_m_s],
                    help="move gain: the speeds each pass is weighed at (0: the expert's 1 cm/s; "
                    "the moves to and from it at least as fast)")
    ap.add_argument("--near-standoff-cm", type=float, default=100 * d.near_standoff_m,
                    help="move gain: the standoff of its near and along passes (at least the "
                    "safety filter's 1 cm)")


def refine_settings(args: argparse.Namespace) -> dict:
    """RefineConfig's keyword arguments (but `move`) from the flags of add_refine_arguments.

    Settings RefineConfig refuses end the command with its message (exit status 1).
    """
    from gammapilot.sim_harness.refine import RefineConfig

    kw = _settings(args)
    try:
        RefineConfig(move="gain", **kw)
    except ValueError as e:
        raise SystemExit(f"error: refine settings: {e}") from None
    return kw


def _settings(args: argparse.Namespace) -> dict:
    return {"open_lr": args.open_lr, "ambiguity_m": args.ambiguity_mm / 1000,
            "cross_half_m": args.cross_half_cm / 100, "dwell_s": args.dwell_s,
            "rounds": args.rounds, "reaches_m": tuple(r / 100 for r in args.reaches_cm),
            "min_gain_nats": args.min_gain_nats, "resolution_m": args.resolution_mm / 1000,
            "gain_options": tuple(args.gain_options),
            "near_standoff_m": args.near_standoff_cm / 100,
            "search_passes": args.search_passes, "search_lr": args.search_lr,
            "search_min_share": args.search_min_share,
            "decide_lr": args.decide_lr, "decide_ambiguity_m": args.decide_ambiguity_mm / 1000,
            "budget_x": args.budget_x,
            "transit_speed_m_s": args.transit_speed_cm_s / 100,
            "pass_speeds_m_s": tuple(v / 100 for v in args.pass_speeds_cm_s),
            "tilt_deg": args.tilt_deg}


def add_split_argument(ap: argparse.ArgumentParser) -> None:
    """Add --split-mm: the report's localisation of the whole scan with LocaliseConfig.split_m."""
    ap.add_argument("--split-mm", type=float, default=0.0,
                    help="the localisation of the whole scan (the report's) also tries each "
                    "found node as two this far apart, kept where the counts say so "
                    "(client.localise.LocaliseConfig.split_m; default 0: off, as the metrics "
                    "client localises)")
    ap.add_argument("--separation-xy", action="store_true",
                    help="the localisation of the whole scan takes a node within "
                    "LocaliseConfig.min_separation_m of another in x-y, at any depth, for "
                    "that node (LocaliseConfig.separation_xy; default: in 3-D)")


def localise_settings(args: argparse.Namespace):
    """The report's LocaliseConfig from the flag of add_split_argument."""
    from gammapilot.client.localise import LocaliseConfig

    if args.split_mm < 0:
        raise SystemExit(f"error: --split-mm: must be >= 0, got {args.split_mm:g}")
    return LocaliseConfig(split_m=args.split_mm / 1000, separation_xy=args.separation_xy)
