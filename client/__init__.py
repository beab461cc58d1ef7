"""The client SDK (PolicyClient) and the metrics client (rollout telemetry -> report)."""
