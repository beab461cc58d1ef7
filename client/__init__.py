"""Clients of the gammapilot service: the inference client, the scan policy and the metrics client.

PolicyClient does inference over Zenoh; the scan policy a robot's loop runs
(`client.scan_policy`: reset / select_action) holds the scan memory and the step and stop
rules; the metrics client turns rollout telemetry into a report.

Imports contract, common and zenoh only; the rollout harness and the metrics client build on
it. The names below load on first use, so `client.scan_policy` (numpy only) works where zenoh is
not installed (DAgger's in-process rollouts). The SDK (client.policy_client, client.scan_policy)
needs the `client` extra (zenoh) alone; the metrics client, its reports, the localisation and
the recordings need the `metrics` extra (and `viz` for Rerun).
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
