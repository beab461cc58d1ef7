"""Zenoh endpoint strings checked before Zenoh sees them.

A typo ends in one line that names the option (Zenoh's own error is a JSON5 parse trace that
names neither).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

EXAMPLE = "tcp/127.0.0.1:7447"
_FORM = re.compile(r"^(?P<proto>[a-z][a-z0-9+\-]*)/(?P<address>[^?#\s]+)(\?[^#\s]*)?(#\S*)?$")
# protocols whose address is host:port (IPv6 hosts in brackets)
_HOST_PORT = {"tcp", "udp", "tls", "quic", "ws"}
_PORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[^:\[\]]+):(?P<port>\d{1,5})$")


def check_endpoint(endpoint: str, option: str) -> str:
    """Return `endpoint` when it has Zenoh's form <protocol>/<address>.

    The address is host:port with a port in 0..65535 for tcp, udp, tls, quic and ws; any other
    endpoint raises ValueError naming `option`.
    """
    m = _FORM.match(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise ValueError(
            f"{option}: {endpoint!r} is not a Zenoh endpoint (expected <protocol>/<address>, "
            f"e.g. {EXAMPLE})"
        )
    if m["proto"] in _HOST_PORT:
        hp = _PORT.match(m["address"])
        if hp is None or int(hp["port"]) > 65535:
            raise ValueError(
                f"{option}: {endpoint!r} needs host:port with a port in 0..65535 (e.g. "
                f"{EXAMPLE})"
            )
    return endpoint


def check_endpoints(endpoints: Sequence[str], option: str) -> tuple[str, ...]:
    """Every endpoint checked by check_endpoint, as a tuple."""
    if isinstance(endpoints, str):
        endpoints = [endpoints]
    return tuple(check_endpoint(e, option) for e in endpoints)
