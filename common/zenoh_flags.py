"""The Zenoh command-line flags every command that opens a session shares, and their settings.

The commands are serve, health, router, metrics and rollout; the flags give a
common.zenoh_config.ZenohSettings.

Here rather than in one room's cli.py because the service's commands and the client-side ones
(metrics in client/, rollout in sim_harness/) need the same flags and none of those rooms may
import another's (tests/test_layout.py); here rather than in contract/ because flags are the
command line's, not the wire's. It imports the standard library and common.zenoh_config only:
`gammapilot --help` imports it while building its parser.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from gammapilot.common.zenoh_config import DEFAULT_CONNECT, ZenohSettings


def split_endpoints(text: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """Split endpoints: 'a,b' or ['a', 'b'] (items may hold commas too) -> ('a', 'b').

    None -> None (not given); '' -> ().
    """
    if text is None:
        return None
    items = [text] if isinstance(text, str) else list(text)
    return tuple(e.strip() for item in items for e in item.split(",") if e.strip())


def add_security_arguments(parser: Any) -> None:
    """--zenoh-config and the TLS flags, the same for every command that opens a session."""
    g = parser.add_argument_group(
        "Zenoh configuration and TLS",
        "A Zenoh JSON5 configuration file may hold anything Zenoh reads (TLS, access control, "
        "user/password, timeouts); the endpoint, mode and TLS flags given here override it.",
    )
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh configuration file (JSON5)")
    g.add_argument("--tls-ca", metavar="PEM", help="CA certificate that signs the peers' "
                   "certificates (for tls/ endpoints)")
    g.add_argument("--tls-cert", metavar="PEM", help="this process's certificate")
    g.add_argument("--tls-key", metavar="PEM", help="this process's private key")
    g.add_argument("--mtls", action="store_true",
                   help="mutual TLS: both sides show a certificate signed by --tls-ca")


def settings_from_args(args: Any, **fields: Any) -> ZenohSettings:
    """Return ZenohSettings from add_security_arguments' flags, plus `fields`.

    `fields`: mode, listen, connect, multicast_scouting as the command read them (None: not
    given).
    """
    return ZenohSettings(
        config_file=getattr(args, "zenoh_config", None), tls_ca=getattr(args, "tls_ca", None),
        tls_cert=getattr(args, "tls_cert", None), tls_key=getattr(args, "tls_key", None),
        mtls=bool(getattr(args, "mtls", False)), **fields,
    )


def add_endpoint_arguments(parser: Any, listen_help: str, namespace_help: str) -> None:
    """Add --connect, --listen, --namespace and the security flags of client-side commands.

    The commands (metrics, rollout) connect to the service or a router and listen on an
    ephemeral loopback port so that peers (harness, metrics client) reach each other.
    """
    parser.add_argument(
        "--connect", default=None,
        help="Zenoh endpoints to connect to (comma; default the service's, "
        f"{DEFAULT_CONNECT[0]}, or --zenoh-config's)",
    )
    parser.add_argument(
        "--listen", default=None,
        help="Zenoh endpoints to listen on (comma; default an ephemeral loopback port of the "
        f"connect endpoint's protocol, {listen_help}; 'none' for none)",
    )
    parser.add_argument("--namespace", default="default", help=namespace_help)
    add_security_arguments(parser)


def client_settings(args: Any) -> ZenohSettings:
    """Return the settings of a client-side command (add_endpoint_arguments' flags)."""
    listen = args.listen
    if listen is not None and listen.strip().lower() == "none":
        listen = ""
    return settings_from_args(args, connect=split_endpoints(args.connect),
                              listen=split_endpoints(listen))
