"""Typed configuration of the inference service; every `gammapilot serve` flag maps to a field."""

from __future__ import annotations

import dataclasses
import os
import re
import secrets
import socket

from gammapilot.common.zenoh_config import ZenohSettings
from gammapilot.contract.endpoints import check_endpoints
from gammapilot.contract.keys import DEFAULT_NAMESPACE, check_chunk

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_METRICS_PORT = 9464  # the port Prometheus' registry lists for OpenTelemetry exporters


def default_instance_name() -> str:
    """host-pid-random, in the characters a key-expression chunk may hold.

    The random part keeps replicas apart where host and pid repeat (containers on the host
    network are all pid 1 on the same host name).
    """
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(3)}"


@dataclasses.dataclass
class ServiceConfig:
    """How to serve a policy.

    Times in seconds unless the name says otherwise. `max_batch` 1 turns micro-batching off.
    `metrics_port` 0 turns the Prometheus endpoint off.
    """

    model: str = "policy.onnx"
    # None (listen, connect, mode): --zenoh-config's, else the default (DEFAULT_LISTEN, none,
    # peer); what is given here overrides the file
    listen: tuple[str, ...] | None = (DEFAULT_LISTEN,)
    connect: tuple[str, ...] | None = ()
    mode: str | None = "peer"  # "peer" or "client" (client: connect to a router, listen on nothing)
    multicast_scouting: bool = False
    zenoh_config: str | None = None  # a Zenoh JSON5 configuration file (TLS, access control...)
    tls_ca: str | None = None  # the short form of the file's transport/link/tls
    tls_cert: str | None = None
    tls_key: str | None = None
    mtls: bool = False
    namespace: str = DEFAULT_NAMESPACE
    instance: str = dataclasses.field(default_factory=default_instance_name)
    ort_intra_threads: int = 0  # 0: onnxruntime's choice (one per core)
    ort_inter_threads: int = 1
    ort_spin: bool = False  # onnxruntime's threads spin between runs (cores of its own only)
    workers: int = 2  # batches run concurrently (onnxruntime releases the GIL)
    max_batch: int = 8  # samples per model call; 1 disables micro-batching
    max_queue_delay_ms: float = 0.0  # extra wait to fill a batch; 0: batch what is queued
    queue_bound: int = 64  # requests waiting; beyond it a query gets an immediate "busy"
    # a lone request (nothing queued, a worker's share of capacity free) runs at once on the
    # thread that received it, no hand-off to a worker; inline runs count against `workers`,
    # and requests arriving meanwhile queue (batched, or "busy") as ever. Off with a queue delay
    # or `direct_callback` (the model never runs on Zenoh's own thread)
    inline_when_idle: bool = True
    # decode and validate on Zenoh's receiving thread (zenoh.handlers.Callback indirect=False)
    # instead of the service's receiving threads: one thread hand-off less, but every request
    # then goes to a worker (no inline run)
    direct_callback: bool = False
    # None: derived from the model's spec, contract.wire.default_request_limit (4 requests of
    # max_batch observations); a request above it is refused before it is decoded
    max_request_bytes: int | None = None
    # the bytes that requests larger than one full batch (max_batch observations) may hold in
    # the service at once; beyond it such a request gets an immediate "busy" (one is always
    # let in). None: derived, 2 x the request limit. Requests of up to a full batch do not
    # count: queue_bound bounds them.
    bulk_budget_bytes: int | None = None
    metrics_host: str = "127.0.0.1"
    metrics_port: int = DEFAULT_METRICS_PORT
    drain_timeout_s: float = 10.0  # on shutdown, how long to wait for queries in flight

    def __post_init__(self) -> None:
        if self.listen is not None:
            self.listen = check_endpoints(self.listen, "listen")
        if self.connect is not None:
            self.connect = check_endpoints(self.connect, "connect")
        check_chunk(self.namespace, "namespace")
        check_chunk(self.instance, "instance")
        if self.mode not in ("peer", "client", None):
            raise ValueError(f"mode: must be 'peer' or 'client', got {self.mode!r}")
        if self.mode == "client" and not self.connect and not self.zenoh_config:
            raise ValueError("mode 'client' needs at least one --connect endpoint (a router)")
        positive = ("workers", "max_batch", "queue_bound", "max_request_bytes",
                    "bulk_budget_bytes")
        for name in positive:
            if name in ("max_request_bytes", "bulk_budget_bytes") and getattr(self, name) is None:
                continue
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)!r}")
        for name in ("ort_intra_threads", "ort_inter_threads", "metrics_port"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)!r}")
        if self.metrics_port > 65535:
            raise ValueError(f"metrics_port: must be in 0..65535, got {self.metrics_port!r}")
        if not 0 <= self.max_queue_delay_ms <= 1000:
            raise ValueError(
                f"max_queue_delay_ms: must be in [0, 1000], got {self.max_queue_delay_ms!r}"
            )
        defaults = self.zenoh_defaults()  # a bad file or TLS flag fails here, in one line
        self.zenoh_settings().build(**defaults)
        if self.drain_timeout_s < 0:
            raise ValueError(f"drain_timeout_s: must be >= 0, got {self.drain_timeout_s!r}")

    def zenoh_settings(self) -> ZenohSettings:
        """Return the replica's Zenoh session settings (common.zenoh_config builds the config).

        In client mode it listens on nothing unless told.
        """
        listen = self.listen
        if self.mode == "client" and listen in (None, (DEFAULT_LISTEN,)):
            listen = ()
        return ZenohSettings(
            mode=self.mode, listen=listen, connect=self.connect or None,
            multicast_scouting=True if self.multicast_scouting else None,
            config_file=self.zenoh_config,
            tls_ca=self.tls_ca, tls_cert=self.tls_cert, tls_key=self.tls_key, mtls=self.mtls,
            retry_max_ms=1000, shared_memory=False,
        )

    def zenoh_defaults(self) -> dict:
        """Return what the session gets where neither these settings nor the file say."""
        return {"mode": "peer", "listen": (DEFAULT_LISTEN,), "connect": ()}
