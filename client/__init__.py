"""Clients of the gammapilot service: PolicyClient (inference over Zenoh), the scan policy a
robot's loop runs (`client.scan_policy`: reset / select_action, holding the scan memory and the
step and stop rules) and the metrics client (rollout telemetry -> report).

Imports contract and zenoh only; the rollout harness and the metrics client build on it. The
names below load on first use, so `client.scan_policy` (numpy only) works where zenoh is not
installed (DAgger's in-process rollouts).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "NoServiceError",
    "PendingPrediction",
    "PolicyClient",
    "PolicyClientError",
    "Prediction",
    "ServerError",
    "ServiceTimeoutError",
    "spec_from_info",
]


def __getattr__(name: str) -> Any:
    if name in __all__:
        return getattr(importlib.import_module("gammapilot.client.policy_client"), name)
    raise AttributeError(f"module 'gammapilot.client' has no attribute {name!r}")
