"""The one builder of every gammapilot Zenoh session's configuration (serve, health, router,
metrics, rollout, PolicyClient); common/zenoh_flags.py holds the command-line flags that fill it.

Standard library only: it is imported while `gammapilot --help` builds its parser, in installs
that lack zenoh. The caller hands in `zenoh.Config`:

    conf = ZenohSettings(connect=("tls/localhost:7447",), tls_ca="ca.pem").build(zenoh.Config)

What a session gets, weakest first: this project's defaults (peer mode, explicit endpoints,
multicast scouting off, quick reconnection), then `--zenoh-config FILE` (Zenoh's own JSON5
configuration: whatever it sets wins over the defaults), then what the command line says
explicitly (endpoints, mode, the TLS flags), which wins over the file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

from gammapilot.contract.endpoints import check_endpoints

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
TLS_PROTOCOLS = ("tls", "quic")  # endpoints whose links use transport/link/tls
_TLS = "transport/link/tls"


# --- JSON5 ----------------------------------------------------------------------------------

class _Json5Error(ValueError):
    pass


class _Json5Reader:
    """JSON5 (https://spec.json5.org) as Zenoh's configuration files use it: comments, unquoted
    keys, single-quoted strings, trailing commas, hexadecimal, +/-Infinity and NaN."""

    _IDENT = re.compile(r"[A-Za-z_$][A-Za-z0-9_$]*")
    _NUMBER = re.compile(
        r"[+-]?(0[xX][0-9A-Fa-f]+|Infinity|NaN|(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?)"
    )
    _ESCAPES: ClassVar[dict[str, str]] = {
        "b": "\b", "f": "\f", "n": "\n", "r": "\r", "t": "\t", "v": "\v", "0": "\0"}

    def __init__(self, text: str) -> None:
        self.s, self.i = text, 0

    def fail(self, what: str) -> _Json5Error:
        line = self.s.count("\n", 0, self.i) + 1
        col = self.i - (self.s.rfind("\n", 0, self.i) + 1) + 1
        return _Json5Error(f"line {line} column {col}: {what}")

    def skip(self) -> None:
        s = self.s
        while self.i < len(s):
            c = s[self.i]
            if c in " \t\r\n\ufeff\u00a0\u2028\u2029":
                self.i += 1
            elif s.startswith("//", self.i):
                end = s.find("\n", self.i)
                self.i = len(s) if end < 0 else end + 1
            elif s.startswith("/*", self.i):
                end = s.find("*/", self.i + 2)
                if end < 0:
                    raise self.fail("unterminated comment")
                self.i = end + 2
            else:
                return

    def document(self) -> Any:
        value = self.value()
        self.skip()
        if self.i != len(self.s):
            raise self.fail("unexpected text after the value")
        return value

    def value(self) -> Any:
        self.skip()
        if self.i >= len(self.s):
            raise self.fail("unexpected end of file")
        c = self.s[self.i]
        if c == "{":
            return self.container("}", self.member, {})
        if c == "[":
            return self.container("]", lambda out: out.append(self.value()), [])
        if c in "\"'":
            return self.string()
        for word, val in (("true", True), ("false", False), ("null", None)):
            if self.s.startswith(word, self.i) and not self._ident_char(self.i + len(word)):
                self.i += len(word)
                return val
        m = self._NUMBER.match(self.s, self.i)
        if m:
            self.i = m.end()
            return self._number(m.group(0))
        raise self.fail(f"unexpected {c!r}")

    def _ident_char(self, i: int) -> bool:
        return i < len(self.s) and (self.s[i].isalnum() or self.s[i] in "_$")

    @staticmethod
    def _number(text: str) -> int | float:
        sign = -1 if text.startswith("-") else 1
        body = text.lstrip("+-")
        if body == "Infinity":
            return sign * math.inf
        if body == "NaN":
            return math.nan
        if body[:2] in ("0x", "0X"):
            return sign * int(body, 16)
        if re.fullmatch(r"\d+", body):
            return sign * int(body)
        return sign * float(body)

    def container(self, close: str, item, out):
        self.i += 1
        while True:
            self.skip()
            if self.s.startswith(close, self.i):
                self.i += 1
                return out
            item(out)
            self.skip()
            if self.s.startswith(",", self.i):
                self.i += 1
            elif not self.s.startswith(close, self.i):
                raise self.fail(f"expected ',' or {close!r}")

    def member(self, out: dict) -> None:
        self.skip()
        if self.i < len(self.s) and self.s[self.i] in "\"'":
            key = self.string()
        else:
            m = self._IDENT.match(self.s, self.i)
            if not m:
                raise self.fail("expected a key")
            key, self.i = m.group(0), m.end()
        self.skip()
        if not self.s.startswith(":", self.i):
            raise self.fail(f"expected ':' after {key!r}")
        self.i += 1
        out[key] = self.value()

    def string(self) -> str:
        quote, self.i = self.s[self.i], self.i + 1
        out = []
        while True:
            if self.i >= len(self.s):
                raise self.fail("unterminated string")
            c = self.s[self.i]
            self.i += 1
            if c == quote:
                return "".join(out)
            if c != "\\":
                out.append(c)
                continue
            e = self.s[self.i : self.i + 1]
            self.i += 1
            if e == "u":
                out.append(chr(int(self.s[self.i : self.i + 4], 16)))
                self.i += 4
            elif e == "x":
                out.append(chr(int(self.s[self.i : self.i + 2], 16)))
                self.i += 2
            elif e == "\r":
                self.i += self.s.startswith("\n", self.i)  # a line continuation
            elif e in "\n\u2028\u2029":
                pass
            else:
                out.append(self._ESCAPES.get(e, e))


def parse_json5(text: str) -> Any:
    """The value of a JSON5 text; ValueError with line and column when it is not one."""
    return _Json5Reader(text).document()


def read_config_file(path: str, option: str = "--zenoh-config") -> dict[str, Any]:
    """The object in Zenoh configuration file `path`; ValueError naming `option` otherwise."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"{option}: {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{option}: {path}: not a text file") from None
    try:
        conf = parse_json5(text)
    except (ValueError, IndexError) as e:
        raise ValueError(f"{option}: {path}: not JSON5 ({e})") from None
    if not isinstance(conf, dict):
        raise ValueError(f"{option}: {path}: a Zenoh configuration is a JSON5 object")
    return conf


def _lookup(conf: dict, key: str) -> tuple[bool, Any]:
    node: Any = conf
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _assign(conf: dict, key: str, value: Any) -> None:
    *parents, last = key.split("/")
    node = conf
    for part in parents:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[last] = value


# --- settings -------------------------------------------------------------------------------

def protocol_of(endpoint: str) -> str:
    return endpoint.split("/", 1)[0].lower()


@dataclasses.dataclass(frozen=True)
class ZenohSettings:
    """How to open one Zenoh session. A field left None is not given: the file's value, else
    the default (mode peer, the command's default endpoints). `tls_*` and `mtls` are the short
    form of Zenoh's transport/link/tls (one certificate and key for both the listening and the
    connecting side of this process)."""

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
        return bool(self.tls_ca or self.tls_cert or self.tls_key or self.mtls)

    def replace(self, **changes: Any) -> ZenohSettings:
        return dataclasses.replace(self, **changes)

    def to_dict(
        self, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()
    ) -> dict[str, Any]:
        """The whole configuration as a dict: defaults, the file over them, the command line
        over both. `mode`, `listen`, `connect`: this command's defaults. A bad combination
        (a TLS flag without a tls/ endpoint, a certificate without its key, a file that is
        not there) is a ValueError that names the flag."""
        conf = read_config_file(self.config_file) if self.config_file else {}

        def put(key: str, explicit: Any, default: Any) -> Any:
            if explicit is not None:
                _assign(conf, key, explicit)
            elif not _lookup(conf, key)[0]:
                _assign(conf, key, default)
            return _lookup(conf, key)[1]

        eff_mode = put("mode", self.mode, mode)
        listen_eps = put("listen/endpoints", _listify(self.listen),
                         list(check_endpoints(listen, "--listen")))
        connect_eps = put("connect/endpoints", _listify(self.connect),
                          list(check_endpoints(connect, "--connect")))
        put("scouting/multicast/enabled", self.multicast_scouting, False)
        put("connect/retry", None, {"period_init_ms": 100, "period_max_ms": self.retry_max_ms,
                                    "period_increase_factor": 2})
        if self.shared_memory is not None:
            put("transport/shared_memory/enabled", None, self.shared_memory)
        self._apply_tls(conf)
        listen_eps = _for_mode(listen_eps, eff_mode)
        connect_eps = _for_mode(connect_eps, eff_mode)
        self._check_tls(conf, listen_eps, connect_eps)
        return conf

    def _apply_tls(self, conf: dict) -> None:
        for flag, path in (("--tls-ca", self.tls_ca), ("--tls-cert", self.tls_cert),
                           ("--tls-key", self.tls_key)):
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{flag}: {path}: no such file")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("--tls-cert and --tls-key: give both (this side's certificate and "
                             "its private key)")
        if self.tls_ca is not None:
            _assign(conf, f"{_TLS}/root_ca_certificate", self.tls_ca)
        if self.tls_cert is not None:
            for side in ("listen", "connect"):
                _assign(conf, f"{_TLS}/{side}_certificate", self.tls_cert)
                _assign(conf, f"{_TLS}/{side}_private_key", self.tls_key)
        if self.mtls:
            _assign(conf, f"{_TLS}/enable_mtls", True)

    def _check_tls(self, conf: dict, listen: list, connect: list) -> None:
        tls_eps = [e for e in (*listen, *connect)
                   if isinstance(e, str) and protocol_of(e) in TLS_PROTOCOLS]
        if self.uses_tls and not tls_eps:
            raise ValueError(
                "--tls-ca/--tls-cert/--tls-key/--mtls: no tls/ endpoint to use them on (give "
                "--listen or --connect tls/HOST:PORT); refusing to run in the clear")
        tls = _lookup(conf, _TLS)[1] or {}
        if not isinstance(tls, dict):
            raise ValueError(f"--zenoh-config: {_TLS} must be an object")
        for e in listen:
            if isinstance(e, str) and protocol_of(e) in TLS_PROTOCOLS and not (
                tls.get("listen_certificate") and tls.get("listen_private_key")
            ):
                raise ValueError(f"--listen {e}: a TLS listener needs a certificate and key "
                                 "(--tls-cert and --tls-key, or listen_certificate and "
                                 f"listen_private_key under {_TLS} in --zenoh-config)")
        if tls.get("enable_mtls") and any(
            isinstance(e, str) and protocol_of(e) in TLS_PROTOCOLS for e in connect
        ) and not (tls.get("connect_certificate") and tls.get("connect_private_key")):
            raise ValueError("--mtls: connecting with mutual TLS needs this side's certificate "
                             "and key (--tls-cert and --tls-key)")

    def build(
        self, config_class: Any, mode: str = "peer", listen: Sequence[str] = (),
        connect: Sequence[str] = (),
    ) -> Any:
        """A zenoh.Config (pass `zenoh.Config` as config_class) of to_dict(mode, listen,
        connect); Zenoh's refusal of the result is a ValueError naming --zenoh-config."""
        conf = self.to_dict(mode, listen, connect)
        try:
            return config_class.from_json5(json.dumps(conf))
        except Exception as e:  # zenoh.ZError: the file holds what Zenoh does not accept
            where = f"--zenoh-config {self.config_file}" if self.config_file else "zenoh"
            text = " ".join(str(e).split())[:300]
            raise ValueError(f"{where}: Zenoh refuses this configuration: {text}") from None

    def endpoints(
        self, listen: Sequence[str] = (), connect: Sequence[str] = ()
    ) -> tuple[list, list]:
        """(listen, connect) endpoints the session will have, for messages and logs."""
        conf = self.to_dict("peer", listen, connect)
        mode = _lookup(conf, "mode")[1]
        return (_for_mode(_lookup(conf, "listen/endpoints")[1], mode),
                _for_mode(_lookup(conf, "connect/endpoints")[1], mode))


def _listify(value: tuple[str, ...] | None) -> list[str] | None:
    return None if value is None else list(value)


def _for_mode(endpoints: Any, mode: Any) -> list:
    """Zenoh lets endpoints be a list or a {mode: list} object."""
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(mode, [])
    return list(endpoints) if isinstance(endpoints, list) else []


def client_defaults(settings: ZenohSettings) -> dict[str, Any]:
    """The defaults of a client-side session (pass them to build()): peer mode, connect to the
    service's default endpoint, listen on an ephemeral loopback port of the first connect
    endpoint's protocol (tls/ under TLS, so that a peer reaching this one authenticates too)."""
    _, connect = ZenohSettings(config_file=settings.config_file,
                               connect=settings.connect).endpoints((), DEFAULT_CONNECT)
    first = connect[0] if connect and isinstance(connect[0], str) else DEFAULT_CONNECT[0]
    proto = protocol_of(first) if protocol_of(first) in ("tcp", *TLS_PROTOCOLS) else "tcp"
    return {"mode": "peer", "listen": (f"{proto}/127.0.0.1:0",), "connect": DEFAULT_CONNECT}
