"""Prometheus metrics of one service instance, in its own registry (tests run several at once)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, start_http_server

# Round-trip latencies at batch 1 are well under a millisecond for a small model and ~10 ms for
# the paper's ResNet-34, so the buckets run from 100 us to 1 s.
LATENCY_BUCKETS_S = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 1.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


class ServiceMetrics:
    """Counters, histograms and gauges of the service; `serve(host, port)` exposes them."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "gammapilot_requests", "Inference requests answered, by status (ok or error code)",
            ["status"], registry=r,
        )
        self.latency = Histogram(
            "gammapilot_request_latency_seconds",
            "Time from a query's arrival to its reply being sent [s]",
            buckets=LATENCY_BUCKETS_S, registry=r,
        )
        self.batch_size = Histogram(
            "gammapilot_batch_size", "Samples per model call", buckets=BATCH_BUCKETS, registry=r,
        )
        self.queue_depth = Gauge(
            "gammapilot_queue_depth", "Requests waiting for a worker", registry=r,
        )
        self.in_flight = Gauge(
            "gammapilot_requests_in_flight", "Requests accepted and not yet answered", registry=r,
        )
        self.model_info = Info("gammapilot_model", "The model being served", registry=r)
        self.up = Gauge("gammapilot_up", "1 while the service takes queries", registry=r)
        self._server = None

    def serve(self, host: str, port: int) -> None:
        """Start the HTTP endpoint (/metrics); raises OSError when the port is taken."""
        self._server, _ = start_http_server(port, addr=host, registry=self.registry)

    @property
    def port(self) -> int | None:
        """The port the metrics endpoint listens on (None: not serving)."""
        return None if self._server is None else int(self._server.server_address[1])

    def close(self) -> None:
        """Stop serving the metrics endpoint."""
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
