"""One place that turns endpoints into a zenoh.Config, for every client-side session."""

from __future__ import annotations

import json
from collections.abc import Sequence

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)


def zenoh_config(
    connect: Sequence[str] = DEFAULT_CONNECT,
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
):
    """A peer-mode zenoh.Config that connects to `connect` and listens on `listen`.

    A malformed endpoint is a ValueError naming --listen or --connect. Multicast scouting is
    off unless asked (tests and hospitals' networks alike). Reconnection
    is retried quickly (Zenoh's default back-off grows to 4 s), so a restarted service is
    found again within about half a second.
    """
    import zenoh

    from contract.endpoints import check_endpoints

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps(check_endpoints(listen, "--listen")))
    conf.insert_json5("connect/endpoints", json.dumps(check_endpoints(connect, "--connect")))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    conf.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}),
    )
    return conf


def split_endpoints(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """'a,b' or ['a', 'b'] -> ('a', 'b'); None or '' -> ()."""
    if not text:
        return ()
    items = text.split(",") if isinstance(text, str) else list(text)
    return tuple(e.strip() for e in items if e.strip())


def add_endpoint_arguments(parser, listen_help: str, namespace_help: str) -> None:
    """--connect, --listen and --namespace, the same for every client-side command."""
    parser.add_argument(
        "--connect",
        default=",".join(DEFAULT_CONNECT),
        help="Zenoh endpoints to connect to (comma; default the service's)",
    )
    parser.add_argument(
        "--listen",
        default="tcp/127.0.0.1:0",
        help="Zenoh endpoints to listen on (comma; default an ephemeral loopback "
        f"port, {listen_help})",
    )
    parser.add_argument("--namespace", default="default", help=namespace_help)
