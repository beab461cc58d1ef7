"""The one builder of every gammapilot Zenoh session's configuration.

The sessions are serve, health, router, metrics, rollout and PolicyClient;
common/zenoh_flags.py holds the command-line flags that fill it.

Standard library only at module level: it is imported while `gammapilot --help` builds its
parser, in installs that lack zenoh. zenoh is imported, and `--zenoh-config FILE` read (by
Zenoh itself, `zenoh.Config.from_file`), when a session's configuration is built:

    conf = ZenohSettings(connect=("tls/localhost:7447",), tls_ca="ca.pem").build()

What a session gets, weakest first: this project's defaults (peer mode, explicit endpoints,
multicast scouting off, quick reconnection), then `--zenoh-config FILE` (Zenoh's own
configuration file, JSON5, JSON or YAML: whatever it sets wins over the defaults), then what
the command line says explicitly (endpoints, mode, the TLS flags), which wins over the file.
Each default and each flag goes into Zenoh's configuration with `Config.insert_json5`.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from gammapilot.contract.endpoints import check_endpoints
from gammapilot.contract.paths import input_file

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
TLS_PROTOCOLS = ("tls", "quic")  # endpoints whose links use transport/link/tls
_TLS = "transport/link/tls"
_OPTION = "--zenoh-config"


# --- Zenoh's configuration ------------------------------------------------------------------

def config_value(conf: Any, key: str) -> Any:
    """Return the value at `key` ("transport/link/tls") of a zenoh.Config, as Python data.

    A key no one has set holds Zenoh's default, often None.
    """
    return json.loads(conf.get_json(key))


def zenoh_reason(error: Exception) -> str:
    """Return Zenoh's message for `error` in one line.

    With the line and column when it gives them, without the Rust source locations it appends.
    """
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", " ".join(str(error).split()))
    syntax = re.match(r"--> (\d+):(\d+) .*?= (.*)$", text)  # the JSON5 parser's
    if syntax:
        return f"line {syntax[1]} column {syntax[2]}: {syntax[3]}"
    schema = re.search(r'msg: "(.*)", location: Some\(Location \{ line: (\d+), column: '
                       r"(\d+) \}\)", text)  # a value Zenoh's schema refuses
    if schema:
        return f"line {schema[2]} column {schema[3]}: {schema[1]}"
    return text[:300]


def read_config_file(path: str, option: str = _OPTION) -> tuple[Any, Callable[[str], bool]]:
    """Read a Zenoh configuration file: (its zenoh.Config, whether the file itself sets a key).

    Raises ValueError naming `option` and the file when it is missing or Zenoh refuses it.
    """
    import zenoh

    file = input_file(path, "Zenoh configuration file", option)
    try:
        conf = zenoh.Config.from_file(str(file))
    except Exception as e:  # zenoh.ZError: not a configuration Zenoh takes
        raise ValueError(f"{option} {path}: Zenoh refuses this configuration: "
                         f"{zenoh_reason(e)}") from None
    return conf, _sets(zenoh, file, conf)


def _sets(zenoh: Any, file: Path, conf: Any) -> Callable[[str], bool]:
    """Return whether `file` itself sets a key, so that it wins over this project's defaults.

    Zenoh fills every key a file leaves out with its own default, so its Config cannot tell. A
    JSON5 (or JSON) file's text is read, by Zenoh's own parser, as the free-form `metadata`
    section of a second configuration: that is the file as written. A YAML file sets what
    differs from Zenoh's defaults.
    """
    try:
        text = file.read_text(encoding="utf-8").lstrip("\ufeff")
        written = config_value(zenoh.Config.from_json5("{metadata: " + text + "\n}"),
                               "metadata")
    except Exception:  # YAML, or text only Zenoh's file reader takes
        written = None
    if isinstance(written, dict):
        return lambda key: _lookup(written, key)[0]
    defaults = zenoh.Config()
    return lambda key: config_value(conf, key) != config_value(defaults, key)


def _lookup(conf: dict, key: str) -> tuple[bool, Any]:
    node: Any = conf
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


# --- settings -------------------------------------------------------------------------------

def protocol_of(endpoint: str) -> str:
    """Return an endpoint's protocol, lower case: "tcp" for "tcp/127.0.0.1:7447"."""
    return endpoint.split("/", 1)[0].lower()


@dataclasses.dataclass(frozen=True)
class ZenohSettings:
    """How to open one Zenoh session.

    A field left None is not given: the file's value, else the default (mode peer, the
    command's default endpoints). `tls_*` and `mtls` are the short form of Zenoh's
    transport/link/tls (one certificate and key for both the listening and the connecting side
    of this process).
    """

    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    multicast_scouting: bool | None = None
    config_file: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    mtls: bool = False
    retry_max_ms: int = 500  # the reconnection back-off's ceiling (Zenoh's default grows to 4 s)
    # transport/shared_memory/enabled where the file does not say (None: Zenoh's default, on).
    # The service turns it off: with it on, every local peer's 16 MiB pool stays mapped in the
    # service after that peer has gone (docs/results/2026-12-service-memory-under-flood.md)
    shared_memory: bool | None = None

    def __post_init__(self) -> None:
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, check_endpoints(value, f"--{name}"))
        if self.mode is not None and self.mode not in ("peer", "client", "router"):
            raise ValueError(f"--mode: must be peer, client or router, got {self.mode!r}")

    @property
    def uses_tls(self) -> bool:
        """Tell whether any TLS setting is given."""
        return bool(self.tls_ca or self.tls_cert or self.tls_key or self.mtls)

    def replace(self, **changes: Any) -> ZenohSettings:
        """Return a copy with `changes` applied (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    def build(
        self, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()
    ) -> Any:
        """Build the zenoh.Config of a session.

        Zenoh's reading of the file (else Zenoh's defaults), then this command's defaults (`mode`,
        `listen`, `connect`) and gammapilot's where the file does not say, then the command line
        over both. A bad combination (a TLS flag without a tls/ endpoint, a certificate without its
        key, a file that is not there or that Zenoh refuses) is a ValueError that names the flag or
        the file.
        """
        import zenoh

        if self.config_file:
            conf, file_sets = read_config_file(self.config_file)
        else:
            conf, file_sets = zenoh.Config(), lambda key: False

        def put(key: str, explicit: Any, default: Any, flag: str) -> Any:
            if explicit is not None:
                _insert(conf, key, explicit, flag)
            elif not file_sets(key):
                _insert(conf, key, default, self._source())
            return config_value(conf, key)

        eff_mode = put("mode", self.mode, mode, "--mode")
        listen_eps = put("listen/endpoints", _listify(self.listen),
                         list(check_endpoints(listen, "--listen")), "--listen")
        connect_eps = put("connect/endpoints", _listify(self.connect),
                          list(check_endpoints(connect, "--connect")), "--connect")
        put("scouting/multicast/enabled", self.multicast_scouting, False, "--multicast-scouting")
        put("connect/retry", None, {"period_init_ms": 100, "period_max_ms": self.retry_max_ms,
                                    "period_increase_factor": 2}, "")
        if self.shared_memory is not None:
            put("transport/shared_memory/enabled", None, self.shared_memory, "")
        self._apply_tls(conf)
        eff_mode = eff_mode or "peer"  # Zenoh's own default
        self._check_tls(conf, _for_mode(listen_eps, eff_mode), _for_mode(connect_eps, eff_mode))
        return conf

    def _source(self) -> str:
        return f"{_OPTION} {self.config_file}" if self.config_file else "zenoh"

    def _apply_tls(self, conf: Any) -> None:
        for flag, path in (("--tls-ca", self.tls_ca), ("--tls-cert", self.tls_cert),
                           ("--tls-key", self.tls_key)):
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{flag}: {path}: no such file")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("--tls-cert and --tls-key: give both (this side's certificate and "
                             "its private key)")
        if self.tls_ca is not None:
            _insert(conf, f"{_TLS}/root_ca_certificate", self.tls_ca, "--tls-ca")
        if self.tls_cert is not None:
            for side in ("listen", "connect"):
                _insert(conf, f"{_TLS}/{side}_certificate", self.tls_cert, "--tls-cert")
                _insert(conf, f"{_TLS}/{side}_private_key", self.tls_key, "--tls-key")
        if self.mtls:
            _insert(conf, f"{_TLS}/enable_mtls", True, "--mtls")

    def _check_tls(self, conf: Any, listen: list, connect: list) -> None:
        tls_eps = [e for e in (*listen, *connect)
                   if isinstance(e, str) and protocol_of(e) in TLS_PROTOCOLS]
        if self.uses_tls and not tls_eps:
            raise ValueError(
                "--tls-ca/--tls-cert/--tls-key/--mtls: no tls/ endpoint to use them on (give "
                "--listen or --connect tls/HOST:PORT); refusing to run in the clear")
        tls = config_value(conf, _TLS) or {}
        for e in listen:
            if isinstance(e, str) and protocol_of(e) in TLS_PROTOCOLS and not (
                tls.get("listen_certificate") and tls.get("listen_private_key")
            ):
                raise ValueError(f"--listen {e}: a TLS listener needs a certificate and key "
                                 "(--tls-cert and --tls-key, or listen_certificate and "
                                 f"listen_private_key under {_TLS} in {_OPTION})")
        if tls.get("enable_mtls") and any(
            isinstance(e, str) and protocol_of(e) in TLS_PROTOCOLS for e in connect
        ) and not (tls.get("connect_certificate") and tls.get("connect_private_key")):
            raise ValueError("--mtls: connecting with mutual TLS needs this side's certificate "
                             "and key (--tls-cert and --tls-key)")

    def endpoints(
        self, listen: Sequence[str] = (), connect: Sequence[str] = ()
    ) -> tuple[list, list]:
        """(listen, connect) endpoints the session will have, for messages and logs."""
        conf = self.build("peer", listen, connect)
        mode = config_value(conf, "mode") or "peer"
        return (_for_mode(config_value(conf, "listen/endpoints"), mode),
                _for_mode(config_value(conf, "connect/endpoints"), mode))


def _insert(conf: Any, key: str, value: Any, source: str) -> None:
    """Insert `value` at `key` of zenoh.Config `conf`.

    Zenoh's refusal is a ValueError naming `source` (the flag, or where the value came from).
    """
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as e:  # zenoh.ZError
        where = f"{source}: " if source else ""
        raise ValueError(f"{where}Zenoh refuses {key} = {json.dumps(value)}: "
                         f"{zenoh_reason(e)}") from None


def _listify(value: tuple[str, ...] | None) -> list[str] | None:
    return None if value is None else list(value)


def _for_mode(endpoints: Any, mode: Any) -> list:
    """Zenoh lets endpoints be a list or a {mode: list} object."""
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(mode, [])
    return list(endpoints) if isinstance(endpoints, list) else []


def client_defaults(settings: ZenohSettings) -> dict[str, Any]:
    """Return the defaults of a client-side session (pass them to build()).

    Peer mode, connect to the service's default endpoint, listen on an ephemeral loopback port
    of the first connect endpoint's protocol (tls/ under TLS, so that a peer reaching this one
    authenticates too).
    """
    _, connect = ZenohSettings(config_file=settings.config_file,
                               connect=settings.connect).endpoints((), DEFAULT_CONNECT)
    first = connect[0] if connect and isinstance(connect[0], str) else DEFAULT_CONNECT[0]
    proto = protocol_of(first) if protocol_of(first) in ("tcp", *TLS_PROTOCOLS) else "tcp"
    return {"mode": "peer", "listen": (f"{proto}/127.0.0.1:0",), "connect": DEFAULT_CONNECT}
