"""`gammapilot metrics`: the closed-loop report from rollout telemetry.

Standard library only at module level.
"""

from __future__ import annotations

import argparse

# which episodes get their top view and count-rate map (MetricsConfig.pictures)
PICTURES = ("all", "failed", "none")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `metrics` subcommand to the CLI's subparsers."""
    m = sub.add_parser(
        "metrics",
        help="listen to rollout telemetry and write the closed-loop report",
        description="Subscribe to gammapilot/<ns>/rollout/*/step and .../summary, compute per "
        "tick the paper's distance and angle errors against the expert, per episode coverage, "
        "standoff, tilt, path length, contacts, holds and success; write report.json, "
        "report.md, a PNG and an MP4 per episode (and with --rrd a Rerun recording).",
    )
    from gammapilot.common.zenoh_flags import add_endpoint_arguments

    add_endpoint_arguments(m, "so rollout harnesses can reach this process", "telemetry namespace")
    m.add_argument("--run", default=None, help="only this run (default: all)")
    m.add_argument(
        "--expect",
        type=int,
        default=0,
        help="stop after this many episode summaries (default: at the timeout)",
    )
    m.add_argument("--timeout-s", type=float, default=600.0, help="stop after this long [s]")
    m.add_argument(
        "--idle-s",
        type=float,
        default=0.0,
        help="stop this long after the last message (default: never)",
    )
    m.add_argument(
        "--grace-s",
        type=float,
        default=2.0,
        help="how long a summary waits for its episode's late steps [s] (Zenoh orders "
        "messages per key, not across keys)",
    )
    m.add_argument("--out-dir", default="runs/report", help="report folder (default %(default)s)")
    m.add_argument(
        "--footprint-radius-cm",
        type=float,
        default=None,
        help="probe footprint radius (default: half the swath spacing)",
    )
    m.add_argument("--no-video", action="store_true", help="skip the MP4s")
    m.add_argument("--pictures", choices=PICTURES, default="all",
                   help="which episodes get their top view and count-rate map (two PNGs, about "
                   "half a second of CPU an episode): all (default), failed (the episodes "
                   "that did not succeed) or none")
    m.add_argument(
        "--click-track",
        action="store_true",
        help="also write each episode's audible click track (<stem>.wav beside its video: "
        "one click per count, at the probe's count rate; episodes with counts)",
    )
    m.add_argument(
        "--rrd",
        metavar="FILE.rrd",
        default=None,
        help="also write a Rerun recording of every episode as its telemetry arrives (the "
        "viz extra; open it with `rerun FILE.rrd`, also while it grows)",
    )
    m.add_argument(
        "--scene-dir",
        default="runs/scenes",
        help="where the recording finds the tissue meshes the harness cached (default "
        "runs/scenes; without them the tissue is left out)",
    )
    m.set_defaults(func=_metrics)
    from gammapilot.contract.paths import declare_outputs

    declare_outputs(m, files=("rrd",), folders=("out_dir",))


def _metrics(args: argparse.Namespace) -> int:
    from gammapilot.client.metrics import CoverageRule
    from gammapilot.client.metrics_client import MetricsConfig, run_metrics
    from gammapilot.client.report import markdown_table
    from gammapilot.common.zenoh_config import client_defaults
    from gammapilot.common.zenoh_flags import client_settings

    for flag, value, least in (("--expect", args.expect, 0), ("--idle-s", args.idle_s, 0),
                               ("--grace-s", args.grace_s, 0)):
        if value < least:
            raise ValueError(f"{flag}: must be >= {least}, got {value}")
    if args.timeout_s <= 0:
        raise ValueError(f"--timeout-s: must be > 0, got {args.timeout_s}")
    radius = None if args.footprint_radius_cm is None else args.footprint_radius_cm / 100
    if radius is not None and radius <= 0:
        raise ValueError(f"--footprint-radius-cm: must be > 0, got {args.footprint_radius_cm}")
    if args.rrd is not None and not args.rrd.endswith(".rrd"):
        raise ValueError(f"--rrd: a recording ends in .rrd, got {args.rrd!r}")
    settings = client_settings(args)
    defaults = client_defaults(settings)
    cfg = MetricsConfig(
        connect=defaults["connect"],
        listen=defaults["listen"],
        zenoh_settings=settings,
        namespace=args.namespace,
        run=args.run,
        expect=args.expect,
        timeout_s=args.timeout_s,
        idle_s=args.idle_s,
        grace_s=args.grace_s,
        out_dir=args.out_dir,
        video=not args.no_video,
        pictures=args.pictures,
        click_track=args.click_track,
        rule=CoverageRule(footprint_radius_m=radius),
        rrd=args.rrd,
        scene_dir=args.scene_dir,
    )
    collector = run_metrics(cfg)
    if not collector.episodes:
        print("gammapilot metrics: no episode summaries arrived")
        return 1
    md, rows = collector.report()
    print(markdown_table(rows))
    print(f"report: {md}")
    if args.expect and len(collector.episodes) < args.expect:
        print(f"gammapilot metrics: only {len(collector.episodes)} of {args.expect} episodes")
        return 1
    return 0
