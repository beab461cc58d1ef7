"""`gammapilot rollout`: closed-loop episodes through the inference service (and the expert and
zero references), published as telemetry on Zenoh. Standard library only at module level."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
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
    r.add_argument("--seed", type=int, default=0, help="dataset seed; episodes are held out")
    r.add_argument(
        "--scene",
        default=None,
        help="built-in scene index (default: cycle the 5 built-ins); a mesh file here is "
        "read as --mesh FILE",
    )
    from gammapilot.sim_harness.scene_args import add_mesh_arguments

    add_mesh_arguments(r)
    from gammapilot.contract.zenoh_config import add_endpoint_arguments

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
    r.add_argument("--label", default="service", metavar="NAME",
                   help="the learned policy's name in telemetry and reports (default service)")
    r.set_defaults(func=_rollout)


REQUIRE_WAIT_S = 10.0  # --require-metrics without --wait-metrics-s waits this long [s]


def wait_for_subscriber(publishers, wait_s: float, require: bool, key: str) -> bool:
    """Wait up to wait_s for every publisher to be routed to a subscriber (or the first ticks
    are lost); whether they are. None by then: RuntimeError with `require`, else a warning on
    stderr when there was a wait (without one, discovery has had no time to happen)."""
    import sys
    import time

    def matched() -> bool:
        return all(p.matching_status.matching for p in publishers)

    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and not matched():
        time.sleep(0.05)
    if matched():
        return True
    what = f"no telemetry subscriber on {key} after {wait_s:g} s"
    if require:
        raise RuntimeError(f"--require-metrics: {what}; start `gammapilot metrics` first")
    if wait_s > 0:
        print(f"gammapilot rollout: warning: {what}; the episodes' telemetry goes nowhere "
              "(start `gammapilot metrics` first, or pass --require-metrics to refuse)",
              file=sys.stderr, flush=True)
    return False


def episode_scenes(args: argparse.Namespace) -> tuple:
    """The scenes the episodes cycle: --scene N, --mesh FILE with its placement flags (or a
    path given to --scene), or () for the default built-ins."""
    from gammapilot.sim_harness.scene_args import builtin_scenes, mesh_scenes_from_args

    scene = args.scene
    if scene is not None and args.mesh:
        raise ValueError("--scene and --mesh: give one scene, not both")
    if scene is not None and not scene.strip().isdigit():
        args.mesh, scene = scene, None  # a mesh path, as before --mesh existed
    return mesh_scenes_from_args(args) or builtin_scenes(scene, "--scene")


class ModelMismatchError(ValueError):
    """The served model assumes another camera or probe than the episodes have; `field`,
    `model` and `episodes` hold what differs."""

    def __init__(self, field: str, model: str, episodes: str) -> None:
        self.field, self.model, self.episodes = field, model, episodes
        super().__init__(
            f"the model assumes {field} {model}, the episodes have {episodes}; it was not "
            "trained for this camera or probe"
        )


def check_model_fits(spec, gen, render_size: tuple[int, int] | None = None) -> None:
    """Refuse (ModelMismatchError) a model whose spec (contract.spec.PolicySpec) differs from
    the episodes of generator config `gen` rendered at render_size (default: gen's image size):
    camera_K (the model's, scaled to the render size, against the episodes' camera),
    standoff_m or image size. A camera_K or standoff_m of None assumes nothing and fits."""
    import math

    import numpy as np

    from gammapilot.sim_harness.camera import intrinsics_from_fov

    h, w = render_size or (gen.image_height, gen.image_width)
    if spec.camera_K is not None:
        K = np.asarray(spec.camera_K, np.float64)
        sx, sy = w / spec.width, h / spec.height  # pixel centres: u' = (u + 0.5) * s - 0.5
        scaled = np.array([[K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5],
                           [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
        ours = intrinsics_from_fov(gen.camera.fov_deg, w, h)
        if not np.allclose(scaled, ours, rtol=1e-4, atol=1e-3):
            raise ModelMismatchError("camera_K", _k_text(scaled, h, w), _k_text(ours, h, w))
    if spec.standoff_m is not None and not math.isclose(
        spec.standoff_m, gen.expert.standoff_m, rel_tol=1e-6, abs_tol=1e-9
    ):
        raise ModelMismatchError(
            "standoff_m", f"{spec.standoff_m:g} m", f"{gen.expert.standoff_m:g} m"
        )
    if (spec.height, spec.width) != (h, w):  # after K: a lens that differs is named first
        raise ModelMismatchError("image size", f"{spec.height}x{spec.width}", f"{h}x{w}")


def _k_text(K, h: int, w: int) -> str:
    return (f"fx={K[0, 0]:.2f} fy={K[1, 1]:.2f} cx={K[0, 2]:.2f} cy={K[1, 2]:.2f} "
            f"at {h}x{w}")


def _named(policy, name: str):
    policy.name = name  # the instance's name in telemetry, the class keeps its own
    return policy


def _connect_service(args: argparse.Namespace, connect, settings=None):
    """(PolicyClient, the served model's PolicySpec); a RuntimeError when none answers.
    `settings`: the rollout's contract.zenoh_config.ZenohSettings (file, TLS); the client
    connects only, it does not listen."""
    from gammapilot.client.policy_client import PolicyClient, PolicyClientError, spec_from_info

    zs = None if settings is None else settings.replace(listen=())
    client = PolicyClient(connect=connect, namespace=args.namespace, timeout_s=args.timeout_s,
                          zenoh_settings=zs)
    try:
        return client, spec_from_info(client.wait_ready(args.ready_timeout_s))
    except PolicyClientError as e:
        client.close()
        raise RuntimeError(f"no usable inference service on {list(connect)}: {e}") from None


def _rollout(args: argparse.Namespace) -> int:
    import dataclasses
    import json
    import time

    import zenoh

    from gammapilot.client.scan_policy import ScanPolicyConfig
    from gammapilot.contract import keys
    from gammapilot.contract.telemetry import encode_step, encode_summary
    from gammapilot.contract.zenoh_config import client_defaults, client_settings
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import (
        ExpertPolicy,
        Harness,
        RolloutConfig,
        ServicePolicy,
        ZeroPolicy,
    )
    from gammapilot.sim_harness.scene_args import check_sizes

    check_sizes(args, {"--episodes": ">= 1", "--horizon": ">= 1", "--rate-hz": "> 0",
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
                                    tilt_limit_deg=args.tilt_limit_deg)
    except ValueError as e:  # "field: problem"; the field is the flag with underscores
        field, _, problem = str(e).partition(":")
        raise ValueError(f"--{field.replace('_', '-')}:{problem}") from None
    scenes = episode_scenes(args)
    settings = client_settings(args)
    defaults = client_defaults(settings)
    conf = settings.build(**defaults)  # a bad endpoint, file or TLS flag: now
    connect = tuple(settings.endpoints(defaults["listen"], defaults["connect"])[1])
    size, horizon, rate_hz = (args.image_size, args.image_size), args.horizon, args.rate_hz
    client, spec = None, None
    if "service" in policies:
        client, spec = _connect_service(args, connect, settings)
        size, horizon = (spec.height, spec.width), spec.action_horizon
        rate_hz = spec.control_rate_hz
    base = GeneratorConfig(seed=args.seed)
    gen = dataclasses.replace(
        base,
        scenes=scenes or base.scenes,
        image_height=size[0],
        image_width=size[1],
        action_horizon=horizon,
        expert=dataclasses.replace(base.expert, control_rate_hz=rate_hz),
        radiation=dataclasses.replace(base.radiation, counts=not args.no_counts),
    )
    if spec is not None:
        try:
            check_model_fits(spec, gen)
        except ModelMismatchError:
            client.close()
            raise
    cfg = RolloutConfig(episodes=args.episodes, seed=args.seed, telemetry_images=not args.no_images,
                        telemetry_depth=args.depth)
    aborted = 0
    try:
        with zenoh.open(conf) as session:
            block = zenoh.CongestionControl.BLOCK
            step_pub = session.declare_publisher(
                keys.rollout_step_key(args.namespace, run), congestion_control=block
            )
            sum_pub = session.declare_publisher(
                keys.rollout_summary_key(args.namespace, run), congestion_control=block
            )
            wait_s = args.wait_metrics_s or (REQUIRE_WAIT_S if args.require_metrics else 0.0)
            wait_for_subscriber((step_pub, sum_pub), wait_s, args.require_metrics,
                                keys.rollout_step_key(args.namespace, run))

            shown = ("policy", "episode", "scene", "ticks", "end_reason", "holds_ik", "contacts")
            harness = Harness(gen, cfg)  # one world per scene, shared by the policies
            try:
                for name in policies:
                    policy = {
                        "service": lambda: _named(ServicePolicy(client, spec, scan_cfg), label),
                        "expert": lambda: ExpertPolicy(horizon),
                        "zero": ZeroPolicy,
                    }[name]()

                    def publish(kind, payload, episode, name=policy.name):
                        if kind == "step":
                            step_pub.put(encode_step(payload, run, episode, name))
                        else:
                            sum_pub.put(encode_summary(payload))

                    harness.publish = publish
                    for e in range(cfg.episodes):
                        s = harness.run_episode(policy, e, run=run)
                        aborted += s["end_reason"].startswith("service_lost")
                        print(json.dumps({k: s[k] for k in shown}), flush=True)
            finally:
                harness.close()
            time.sleep(0.3)  # let the last publications leave before the session closes
    finally:
        if client is not None:
            client.close()
    if aborted:
        print(f"gammapilot rollout: {aborted} episode(s) aborted: the service was lost")
        return 1
    return 0
