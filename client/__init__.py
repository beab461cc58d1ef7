"""The client SDK (PolicyClient) and the metrics client that turns rollout telemetry into a report.
"""
