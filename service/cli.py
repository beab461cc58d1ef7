"""`gammapilot serve`, `gammapilot health` and `gammapilot router`.

Run the inference service, check that it answers, run a Zenoh router for a deployment over
several machines.
"""

from __future__ import annotations

import argparse

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"  # service.config.DEFAULT_LISTEN (not imported: stdlib only)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `serve`, `health` and `router` subcommands to the CLI's subparsers."""
    from gammapilot.common.zenoh_flags import add_security_arguments

    p = sub.add_parser(
        "serve", help="serve an ONNX policy over Zenoh",
        description="Serve an ONNX policy on gammapilot/<ns>/policy/infer (and /info, /alive).",
    )
    p.add_argument("--model", default=None,
                   help="policy.onnx from `gammapilot export` (default: the shipped scan "
                   "policy, models/scan-v1.onnx)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on, repeatable (default {DEFAULT_LISTEN}; "
                   "'none' listens on nothing)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (a router or another peer), repeatable")
    p.add_argument("--mode", choices=["peer", "client"], default=None,
                   help="Zenoh mode (default peer; client needs --connect to a router)")
    p.add_argument("--multicast-scouting", action="store_true",
                   help="discover peers by UDP multicast (off by default)")
    p.add_argument("--namespace", default="default", help="key namespace (default 'default')")
    p.add_argument("--instance", default=None,
                   help="replica name in the liveliness key (default host-pid-random)")
    p.add_argument("--ort-threads", type=int, default=0,
                   help="onnxruntime intra-op threads per run (default 0: one per core)")
    p.add_argument("--ort-spin", action="store_true",
                   help="let onnxruntime's threads spin between runs (a little lower latency on "
                        "cores the service has to itself; default off: on shared cores the "
                        "spinning takes the CPU from everything else)")
    p.add_argument("--workers", type=int, default=2,
                   help="model calls run concurrently (default 2)")
    p.add_argument("--max-batch", type=int, default=8,
                   help="samples per model call; 1 turns micro-batching off (default 8)")
    p.add_argument("--max-queue-delay-ms", type=float, default=0.0,
                   help="extra wait for a batch to fill [ms] (default 0: batch what is queued)")
    p.add_argument("--queue-bound", type=int, default=64,
                   help="requests allowed to wait; beyond, an immediate 'busy' (default 64)")
    p.add_argument("--inline-when-idle", action=argparse.BooleanOptionalAction, default=True,
                   help="a lone request (nothing queued, a worker free) runs at once on the "
                   "thread that received it, no hand-off to a worker; requests arriving "
                   "meanwhile queue, batched, as ever (default on; --no-inline-when-idle: "
                   "every request goes through the queue)")
    p.add_argument("--direct-callback", action="store_true",
                   help="decode requests on Zenoh's receiving thread, not the service's own "
                   "(one thread hand-off less; every request then runs on a worker)")
    p.add_argument("--max-request-mb", type=float, default=None,
                   help="largest request payload [MiB] (default: 4 requests of --max-batch "
                   "observations of the model's size, 4.3 MB for 128 x 128 and batch 8)")
    p.add_argument("--bulk-budget-mb", type=float, default=None,
                   help="bytes [MiB] that requests larger than one full batch may hold in the "
                   "service at once; beyond, an immediate 'busy' (default: 2 x the request limit)")
    p.add_argument("--metrics-host", default="127.0.0.1",
                   help="address of the Prometheus endpoint (default 127.0.0.1)")
    p.add_argument("--metrics-port", type=int, default=9464,
                   help="port of the Prometheus endpoint, 0 for none (default 9464)")
    p.add_argument("--drain-timeout", type=float, default=10.0,
                   help="on SIGTERM, how long to finish queries in flight [s] (default 10)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    add_security_arguments(p)
    p.set_defaults(func=_serve)

    h = sub.add_parser("health", help="exit 0 only when a service answers its info query")
    h.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint of the service or a router (default {DEFAULT_LISTEN})")
    h.add_argument("--namespace", default="default", help="key namespace (default 'default')")
    h.add_argument("--instance", default=None,
                   help="healthy only when this replica (serve --instance) answers, not any "
                   "replica behind the router (default: any)")
    h.add_argument("--timeout", type=float, default=3.0, help="seconds to wait (default 3)")
    h.add_argument("--wait", type=float, default=0.0,
                   help="keep trying for this many seconds before giving up (default 0)")
    h.add_argument("--quiet", action="store_true", help="print nothing on success")
    add_security_arguments(h)
    h.set_defaults(func=_health)

    r = sub.add_parser(
        "router", help="run a Zenoh router (from zenoh-python) for replicas on several machines",
        description="A Zenoh router (mode 'router'), opened by zenoh-python: replicas "
        "(`serve --mode client --connect ENDPOINT`), harnesses and metrics clients connect to "
        "it. Runs until SIGINT or SIGTERM.",
    )
    r.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN})")
    r.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to connect to, repeatable")
    r.add_argument("--multicast-scouting", action="store_true",
                   help="discover peers by UDP multicast (off by default)")
    r.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    add_security_arguments(r)
    r.set_defaults(func=_router)


# ServiceConfig fields whose `gammapilot serve` flag is not --<field with dashes>
_FLAG_OF_FIELD = {"ort_intra_threads": "--ort-threads", "max_request_bytes": "--max-request-mb",
                  "bulk_budget_bytes": "--bulk-budget-mb",
                  "drain_timeout_s": "--drain-timeout", "zenoh_config": "--zenoh-config"}


def config_from_args(args: argparse.Namespace):
    """Return the ServiceConfig that `gammapilot serve` flags describe.

    A bad value is a ValueError that names the flag (ServiceConfig's own message names the
    field).
    """
    try:
        return _config(args)
    except ValueError as e:
        field, sep, rest = str(e).partition(": ")
        if sep and field.isidentifier():
            flag = _FLAG_OF_FIELD.get(field, "--" + field.replace("_", "-"))
            raise ValueError(f"{flag}: {rest}") from None
        raise


def _config(args: argparse.Namespace):
    from gammapilot.service.config import ServiceConfig, default_instance_name

    file = getattr(args, "zenoh_config", None)
    listen = args.listen
    if listen is None:  # the file's endpoints, else the default
        listen = None if file else (DEFAULT_LISTEN,)
    else:
        listen = tuple(e for e in listen if e.lower() != "none")
    return ServiceConfig(
        model=args.model, listen=listen, connect=tuple(args.connect) or (None if file else ()),
        mode=args.mode or (None if file else "peer"),
        zenoh_config=file, tls_ca=args.tls_ca, tls_cert=args.tls_cert, tls_key=args.tls_key,
        mtls=args.mtls, multicast_scouting=args.multicast_scouting, namespace=args.namespace,
        instance=args.instance or default_instance_name(), ort_intra_threads=args.ort_threads,
        ort_spin=args.ort_spin,
        workers=args.workers, max_batch=args.max_batch, inline_when_idle=args.inline_when_idle,
        direct_callback=args.direct_callback,
        max_queue_delay_ms=args.max_queue_delay_ms, queue_bound=args.queue_bound,
        max_request_bytes=None if args.max_request_mb is None
        else int(args.max_request_mb * 1024 * 1024),
        bulk_budget_bytes=None if args.bulk_budget_mb is None
        else int(args.bulk_budget_mb * 1024 * 1024),
        metrics_host=args.metrics_host, metrics_port=args.metrics_port,
        drain_timeout_s=args.drain_timeout,
    )


def _serve(args: argparse.Namespace) -> int:
    import gc
    import signal
    import threading

    from gammapilot.service.logs import setup_logging
    from gammapilot.service.server import PolicyService

    log = setup_logging(args.log_level)
    if args.model is None:
        from gammapilot.models import SHIPPED_NAME, shipped_model

        args.model = str(shipped_model())
        if not shipped_model().is_file():
            raise ValueError(f"--model: not given, and the shipped model {args.model} is not "
                             "installed here; pass --model FILE.onnx")
        # one JSON log line like every other (a container's log stays machine-readable)
        log.info("serving the shipped model; --model FILE.onnx serves another",
                 extra={"model_name": SHIPPED_NAME, "model": args.model})
    config = config_from_args(args)
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        log.info("signal received; shutting down", extra={"signal": signal.Signals(signum).name})
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    service = PolicyService(config).start()  # ModelLoadError / ServiceStartError: one line
    # What start-up allocated (modules, the model) lives as long as the process: keep it out
    # of the collector's scans, which otherwise show up as latency spikes.
    gc.collect()
    gc.freeze()
    try:
        while not stop.wait(0.5):  # a timed wait keeps the main thread responsive to signals
            pass
    finally:
        drained = service.stop()
    return 0 if drained else 1


def _health(args: argparse.Namespace) -> int:
    import json
    import sys

    from gammapilot.service.health import HealthCheckError, fetch_card

    if args.timeout <= 0:
        raise ValueError(f"--timeout: must be > 0, got {args.timeout}")
    if args.wait < 0:
        raise ValueError(f"--wait: must be >= 0, got {args.wait}")

    from gammapilot.common.zenoh_flags import settings_from_args

    settings = settings_from_args(args, connect=tuple(args.connect) if args.connect else None)
    try:
        card = fetch_card(settings, args.namespace, args.timeout, args.wait, args.instance)
    except HealthCheckError as e:
        print(f"gammapilot health: unhealthy: {e}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(json.dumps({"healthy": True, "instance": card.get("instance"),
                          "model_version": card.get("model_version"),
                          "uptime_s": card.get("uptime_s")}))
    return 0


def _router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from gammapilot.common.zenoh_flags import settings_from_args
    from gammapilot.service.logs import setup_logging
    from gammapilot.service.router import ZenohRouter, run_router

    log = setup_logging(args.log_level)
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        log.info("signal received; stopping the router",
                 extra={"signal": signal.Signals(signum).name})
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    settings = settings_from_args(
        args, listen=tuple(args.listen) if args.listen else None,
        connect=tuple(args.connect) if args.connect else None,
        multicast_scouting=True if args.multicast_scouting else None)
    router = ZenohRouter(settings=settings)
    run_router(router, stop)
    return 0
