"""Clients of the gammapilot service: PolicyClient (inference over Zenoh) and the metrics
client (rollout telemetry -> report).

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
