"""`gammapilot rollout`: closed-loop episodes through the inference service, as telemetry.

The expert and zero references run too; everything is published as telemetry on Zenoh. The
command maps its flags to sim_harness.rollout.run_rollouts, which runs them. Standard
library only at module level.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `rollout` subcommand to the CLI's subparsers."""
    r = sub.add_parser(
        "rollout",
        help="run closed-loop scanning episodes and publish their telemetry",
        description="Closed-loop rollouts on held-out episodes: render, ask the policy for dp, "
        "move 1/N of it per tick through IK until the policy stops (its learned stop, or "
        "the motion rule for a model without one), publish each tick on "
        "gammapilot/<ns>/rollout/<run>/step and a summary per episode. A model trained for "
        "another camera, image size or standoff is refused. Run `gammapilot metrics` beside "
        "it for the report.",
    )
    r.add_argument(
        "--policy", default="service", help="comma list of service, expert, zero (default: service)"
    )
    r.add_argument(
        "--no-references", action="store_true", help="do not add the expert and zero reference runs"
    )
    r.add_argument("--episodes", type=int, default=3, help="episodes per policy (default 3)")
    r.add_argument("--workers", type=int, default=1,
                   help="episodes run at once, one process each, against the one service "
                   "(whose batcher takes their requests together); the same summaries as "
                   "one at a time (default 1)")
    r.add_argument("--seed", type=int, default=0, help="dataset seed; episodes are held out")
    # sim_harness.rollout.STREAMS' names (not imported: the parser is built without the sim
    # group's modules; tests/test_rollout.py checks they agree)
    r.add_argument("--stream", choices=list(STREAM_NAMES), default="held_out",
                   help="the seed's episode draws: held_out (default; what reports score), "
                   "valid (the validation demonstrations' episodes: tune on these) or train")
    r.add_argument(
        "--scene",
        default=None,
        help="built-in scene index (default: cycle the 5 built-ins); a mesh file here is "
        "read as --mesh FILE",
    )
    from gammapilot.sim_harness.scene_args import add_mesh_arguments

    add_mesh_arguments(r)
    from gammapilot.common.zenoh_flags import add_endpoint_arguments

    add_endpoint_arguments(
        r,
        "so peers such as the metrics client can reach this process",
        "service and telemetry namespace",
    )
    r.add_argument("--run", default=None, help="run name (default: rollout-<time>)")
    r.add_argument("--timeout-s", type=float, default=2.0, help="per-query timeout [s]")
    r.add_argument(
        "--ready-timeout-s", type=float, default=30.0, help="how long to wait for the service [s]"
    )
    r.add_argument(
        "--wait-metrics-s",
        type=float,
        default=0.0,
        help="wait up to this long for a telemetry subscriber before starting; none by then "
        "is a warning (default 0: no wait, no check)",
    )
    r.add_argument(
        "--require-metrics",
        action="store_true",
        help="refuse to run without a telemetry subscriber (`gammapilot metrics`) after "
        f"--wait-metrics-s (default {REQUIRE_WAIT_S:g} s with this flag)",
    )
    r.add_argument(
        "--image-size",
        type=int,
        default=128,
        help="render size without a service (with one, its model's size is used)",
    )
    r.add_argument("--horizon", type=int, default=10, help="N without a service")
    r.add_argument(
        "--rate-hz",
        type=float,
        default=10.0,
        help="control rate without a service (with one, its model's rate)",
    )
    r.add_argument("--no-images", action="store_true", help="telemetry without camera images")
    r.add_argument("--depth", action="store_true",
                   help="telemetry with the camera's depth image too, for `metrics --rrd` "
                   "(telemetry version 3: a metrics client older than it refuses the steps)")
    r.add_argument("--no-counts", action="store_true",
                   help="do not simulate the gamma probe's counts (telemetry without them; the "
                   "sources are still drawn and in the summary)")
    from gammapilot.sim_harness.generate_cli import (
        REFINE_MOVES,
        add_handoff_arguments,
        add_refine_set_argument,
    )

    r.add_argument("--refine", choices=REFINE_MOVES, default="none",
                   help="the expert's plan with its second look after the raster where the "
                   "counts leave a node open (generate --refine; default none); the time "
                   "limit follows the longer plan")
    add_refine_set_argument(r)
    add_handoff_arguments(r, "")
    r.add_argument("--posterior", action="store_true",
                   help="keep the posterior over where a node lies (client/posterior.py), "
                   "updated from every tick's counts; its last state in each summary's "
                   "`posterior` (p_present, the mean position, the spread) and its cost per "
                   "tick in `timing_ms_per_tick`")
    from gammapilot.sim_harness.perturbation import add_perturb_argument

    add_perturb_argument(r)
    r.add_argument("--stop-rule", default="auto", choices=["auto", "done", "motion", "both"],
                   help="how the learned policy ends a scan: done (its learned stop), motion "
                        "(|dp| < 1.5 mm for 5 ticks), both, or auto (done when the model has "
                        "one, else motion; default)")
    r.add_argument("--done-threshold", type=float, default=0.5,
                   metavar="P", help="the learned stop ends a scan when done >= P ... (default "
                   "%(default)s)")
    r.add_argument("--done-ticks", type=int, default=2, metavar="K",
                   help="... for K ticks in a row (default %(default)s)")
    r.add_argument("--orientation", default="policy", choices=["policy", "surface", "limit"],
                   help="the learned policy's rotation as it is (policy, default), turned so "
                        "the probe axis lies on the surface normal fitted to the depth where "
                        "it looks (surface), or turned back only where it leans more than "
                        "--tilt-limit-deg from that normal (limit); surface and limit need a "
                        "model whose spec carries the camera K")
    r.add_argument("--tilt-limit-deg", type=float, default=10.0, metavar="DEG",
                   help="--orientation limit: the most the probe axis may lean from the fitted "
                        "normal (default %(default)s)")
    r.add_argument("--step-anchor", default="command", choices=["command", "pose"],
                   help="where each tick's step starts, for the learned policy and the expert: "
                        "the target commanded last while the reported pose is within 1 cm of "
                        "it (command, default: a robot that reports its pose late does not "
                        "drag the probe back) or the tip pose the robot reports (pose: the "
                        "paper's rule)"),
    r.add_argument("--label", default="service", metavar="NAME",
                   help="the learned policy's name in telemetry and reports (default service)")
    r.set_defaults(func=_rollout)


REQUIRE_WAIT_S = 10.0  # --require-metrics without --wait-metrics-s waits this long [s]
STREAM_NAMES = ("held_out", "valid", "train")  # --stream: sim_harness.rollout.STREAMS' keys


def episode_scenes(args: argparse.Namespace) -> tuple:
    """Return the scenes the episodes cycle, or () for the default built-ins.

    From --scene N, or --mesh FILE with its placement flags (or a path given to --scene).
    """
    from gammapilot.sim_harness.scene_args import builtin_scenes, mesh_scenes_from_args

    scene = args.scene
    if scene is not None and args.mesh:
        raise ValueError("--scene and --mesh: give one scene, not both")
    if scene is not None and not scene.strip().isdigit():
        args.mesh, scene = scene, None  # a mesh path, as before --mesh existed
    return mesh_scenes_from_args(args) or builtin_scenes(scene, "--scene")


def _rollout(args: argparse.Namespace) -> int:
    import json
    import time

    from gammapilot.client.scan_policy import ScanPolicyConfig
    from gammapilot.common.settings import parse_set
    from gammapilot.common.zenoh_flags import client_settings
    from gammapilot.contract import keys
    from gammapilot.sim_harness.generate_cli import check_handoff, refine_config
    from gammapilot.sim_harness.perturbation import parse_perturbation
    from gammapilot.sim_harness.rollout import RolloutConfig, run_rollouts
    from gammapilot.sim_harness.scene_args import check_sizes

    check_sizes(args, {"--episodes": ">= 1", "--workers": ">= 1", "--horizon": ">= 1",
                       "--rate-hz": "> 0",
                       "--timeout-s": "> 0", "--ready-timeout-s": "> 0",
                       "--wait-metrics-s": ">= 0"})
    policies = [p.strip() for p in args.policy.split(",") if p.strip()]
    if not args.no_references:
        policies += [p for p in ("expert", "zero") if p not in policies]
    unknown = set(policies) - {"service", "expert", "zero"}
    if unknown:
        raise ValueError(f"--policy: unknown {sorted(unknown)}; use service, expert, zero")
    run = keys.check_chunk(args.run or time.strftime("rollout-%Y%m%d-%H%M%S"), "run")
    label = keys.check_chunk(args.label, "label")
    if label in ("expert", "zero"):
        raise ValueError(f"--label: {label!r} is a reference policy's name; choose another")
    try:
        scan_cfg = ScanPolicyConfig(stop_rule=args.stop_rule, done_threshold=args.done_threshold,
                                    done_ticks=args.done_ticks, orientation=args.orientation,
                                    tilt_limit_deg=args.tilt_limit_deg,
                                    step_anchor=args.step_anchor)
    except ValueError as e:  # "field: problem"; the field is the flag with underscores
        field, _, problem = str(e).partition(":")
        raise ValueError(f"--{field.replace('_', '-')}:{problem}") from None
    scenes = episode_scenes(args)
    perturbation = parse_perturbation(args.perturb)
    refine_config(args.refine, args.refine_set)  # bad settings refused before any session
    check_handoff(args.handoff, args.refine, args.handoff_set)
    if args.posterior and args.no_counts:
        raise ValueError("--posterior: it is updated from the counts; drop --no-counts")
    shown = ("policy", "episode", "stream", "scene", "ticks", "end_reason", "holds_ik",
             "contacts")
    summaries = run_rollouts(
        policies,
        run=run,
        rollout=RolloutConfig(episodes=args.episodes, seed=args.seed, stream=args.stream,
                              telemetry_images=not args.no_images, telemetry_depth=args.depth,
                              perturbation=perturbation, posterior=args.posterior,
                              handoff=args.handoff,
                              handoff_settings=tuple(parse_set(args.handoff_set,
                                                               "--handoff-set"))),
        scenes=scenes,
        scan=scan_cfg,
        label=label,
        namespace=args.namespace,
        zenoh_settings=client_settings(args),
        timeout_s=args.timeout_s,
        ready_timeout_s=args.ready_timeout_s,
        wait_metrics_s=args.wait_metrics_s or (REQUIRE_WAIT_S if args.require_metrics else 0.0),
        require_metrics=args.require_metrics,
        image_size=args.image_size,
        horizon=args.horizon,
        rate_hz=args.rate_hz,
        counts=not args.no_counts,
        refine=args.refine,
        refine_settings=parse_set(args.refine_set, "--refine-set"),
        workers=args.workers,
        on_episode=lambda s: print(json.dumps({k: s[k] for k in shown}), flush=True),
    )
    aborted = sum(s["end_reason"].startswith("service_lost") for s in summaries)
    if aborted:
        print(f"gammapilot rollout: {aborted} episode(s) aborted: the service was lost")
        return 1
    return 0
