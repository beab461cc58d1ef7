"""Zenoh key expressions of the service and the rollout telemetry (docs/wire.md lists them)."""

from __future__ import annotations

import re

DEFAULT_NAMESPACE = "default"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def check_chunk(value: str, what: str) -> str:
    """Return `value` if it is a valid namespace, instance or run name, else raise ValueError.

    A valid name is 1-64 of [A-Za-z0-9_.-], so no wildcards or slashes; `what` names it in the
    error.
    """
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(
            f"{what}: {value!r} must be 1-64 characters of letters, digits, '_', '.', '-'"
        )
    return value


def infer_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Queryable: wire request in, wire response (or error reply) out."""
    return f"gammapilot/{check_chunk(namespace, 'namespace')}/policy/infer"


def replica_infer_key(namespace: str = DEFAULT_NAMESPACE, instance: str | None = None) -> str:
    """Return the queryable key of one replica (the same protocol as `infer_key`).

    A client can so choose the replica; instance None: the wildcard over all of them.
    """
    ns = check_chunk(namespace, "namespace")
    inst = "*" if instance is None else check_chunk(instance, "instance")
    return f"gammapilot/{ns}/policy/replica/{inst}/infer"


def instance_of(key_expr: str) -> str:
    """Return the instance name in a liveliness (`alive_key`) key expression: its last chunk."""
    return str(key_expr).rsplit("/", 1)[-1]


def info_key(namespace: str = DEFAULT_NAMESPACE) -> str:
    """Queryable: JSON model card."""
    return f"gammapilot/{check_chunk(namespace, 'namespace')}/policy/info"


def alive_key(namespace: str = DEFAULT_NAMESPACE, instance: str | None = None) -> str:
    """Liveliness token of one replica, or (instance None) the wildcard matching all of them."""
    ns = check_chunk(namespace, "namespace")
    inst = "*" if instance is None else check_chunk(instance, "instance")
    return f"gammapilot/{ns}/policy/alive/{inst}"


def rollout_step_key(namespace: str = DEFAULT_NAMESPACE, run: str | None = None) -> str:
    """Publication of one closed-loop tick (run None: wildcard over runs)."""
    ns = check_chunk(namespace, "namespace")
    r = "*" if run is None else check_chunk(run, "run")
    return f"gammapilot/{ns}/rollout/{r}/step"


def rollout_summary_key(namespace: str = DEFAULT_NAMESPACE, run: str | None = None) -> str:
    """Publication of an episode summary (run None: wildcard over runs)."""
    ns = check_chunk(namespace, "namespace")
    r = "*" if run is None else check_chunk(run, "run")
    return f"gammapilot/{ns}/rollout/{r}/summary"
