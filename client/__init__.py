"""Clients of the gammapilot service: PolicyClient (inference over Zenoh), the scan policy a
robot's loop runs (`client.scan_policy`: reset / select_action, holding the scan memory and the
step and stop rules) and the metrics client (rollout telemetry -> report).

Imports contract and zenoh only; the rollout harness and the metrics client build on it.
"""

from client.policy_client import (
    NoServiceError,
    PolicyClient,
    PolicyClientError,
    Prediction,
    ServerError,
    ServiceTimeoutError,
    spec_from_info,
)

__all__ = [
    "NoServiceError",
    "PolicyClient",
    "PolicyClientError",
    "Prediction",
    "ServerError",
    "ServiceTimeoutError",
    "spec_from_info",
]
