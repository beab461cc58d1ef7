"""`gammapilot health`: does a service answer `info`? Used by the container's HEALTHCHECK.

Kept in the service package (not the client) because the service image carries only contract
and service.
"""

from __future__ import annotations

import json
import time
from typing import Any

import zenoh

from gammapilot.common.zenoh_config import ZenohSettings
from gammapilot.contract import keys

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)


class HealthCheckError(RuntimeError):
    """No service answered `info` in time, or its answer was not a model card."""


def fetch_card(
    connect: list[str] | tuple[str, ...] | ZenohSettings,
    namespace: str = keys.DEFAULT_NAMESPACE, timeout_s: float = 3.0, wait_s: float = 0.0,
    instance: str | None = None,
) -> dict[str, Any]:
    """Fetch the model card of one replica reachable through `connect`.

    Raises HealthCheckError.

    Args:
        connect: Endpoints, or the ZenohSettings of the session (--zenoh-config, TLS).
        namespace: The service's Zenoh namespace.
        timeout_s: Bounds one query [s].
        wait_s: With wait_s > 0 the check is retried until a replica answers or wait_s seconds
            have passed (for scripts that just started a service) [s].
        instance: Only that replica's card counts (every replica is asked), so a replica's own
            check through a router does not pass on a sibling's answer.
    """
    key = keys.info_key(namespace)
    if instance is not None:
        keys.check_chunk(instance, "--instance")
    target = zenoh.QueryTarget.ALL if instance is not None else zenoh.QueryTarget.DEFAULT
    # every replica answers on the same key: Zenoh's default (auto: latest) consolidation would
    # keep one of their replies, so asking for one instance needs them all
    consolidation = (zenoh.ConsolidationMode.NONE if instance is not None
                     else zenoh.ConsolidationMode.DEFAULT)
    deadline = time.monotonic() + wait_s
    settings = connect if isinstance(connect, ZenohSettings) else ZenohSettings(
        connect=tuple(connect))
    conf = settings.build("peer", (), DEFAULT_CONNECT)  # ValueError: one line
    connect = settings.endpoints((), DEFAULT_CONNECT)[1]
    try:
        with zenoh.open(conf) as session:
            while True:
                replies = []
                for reply in session.get(key, target=target, consolidation=consolidation,
                                          timeout=timeout_s):
                    if instance is None or _instance_of(reply) == instance:
                        replies.append(reply)
                        if instance is not None:
                            break  # its card: the others need not be waited for
                if replies or time.monotonic() >= deadline:
                    break
                time.sleep(0.1)
    except zenoh.ZError as e:
        raise HealthCheckError(f"cannot open a Zenoh session to {list(connect)}: {e}") from None
    for reply in replies:
        if reply.ok is not None:
            try:
                card = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                raise HealthCheckError(f"{key} answered with something that is not JSON") from None
            if isinstance(card, dict) and "model_version" in card:
                return card
            raise HealthCheckError(f"{key} answered without a model_version")
    if replies:
        raise HealthCheckError(f"{key} answered with an error")
    who = "no service" if instance is None else f"no replica {instance!r}"
    raise HealthCheckError(f"{who} answered {key} via {list(connect)} within {timeout_s} s")


def _instance_of(reply: Any) -> str | None:
    """Return the instance named in a reply's model card (None: an error reply or no card)."""
    if reply.ok is None:
        return None
    try:
        card = json.loads(reply.ok.payload.to_bytes())
    except ValueError:
        return None
    return card.get("instance") if isinstance(card, dict) else None
