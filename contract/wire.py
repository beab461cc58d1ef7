"""The service's wire format: safetensors messages for requests and responses, JSON for errors.

safetensors is cross-language and executes no code on load. A message is
`u64 little-endian header length | JSON header | raw little-endian tensor bytes`; string metadata
(protocol version, message kind, request id) lives in the header's `__metadata__`. docs/wire.md
is the normative description. Decoding never lets an exception other than ContractError escape.

Protocol 2 adds, to protocol 1, the optional request tensor `history` (F32 [B, L, 7], the scan
memory) and the optional response tensor `done` (F32 [B], the learned stop); protocol 3 adds,
to protocol 2, the optional request tensor `count_rate` (F32 [B, L], the probe's count rates at
the history's ticks), its responses are protocol 2's. All three versions are decoded; a
response is written in the version of its request, so protocol-1 clients keep working against a
model without scan memory and protocol-2 clients against a model that reads no counts. A
request goes out in the lowest version that carries it and its whole reply (`request_protocol`:
2, or 3 with count_rate), so a client that sends no count_rate works against a service that
speaks only versions 1 and 2.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import struct
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np

from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.pose import POSE_DIM
from gammapilot.contract.spec import (
    ACTION_KEYS,
    COUNT_KEY,
    DONE_KEY,
    HISTORY_KEY,
    OBS_DTYPES,
    OBS_KEYS,
    PolicySpec,
    plain_sizes,
    validate_observation,
)

PROTOCOL_VERSION = "3"  # the newest version this side writes (and its error replies' version)
SUPPORTED_PROTOCOLS = ("1", "2", "3")  # what this side reads
# The version a request goes out in when it carries nothing newer: the lowest whose reply holds
# all a model returns (protocol 1 has no done). A request with count_rate goes out in 3.
BASE_PROTOCOL = "2"
# The version that brought each optional request tensor (the lowest that carries it)
REQUEST_SINCE = {HISTORY_KEY: "2", COUNT_KEY: "3"}
_NO_COUNTS = tuple(v for v in SUPPORTED_PROTOCOLS if int(v) < int(REQUEST_SINCE[COUNT_KEY]))
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
MAX_HEADER_BYTES = 64 * 1024  # a valid header is a few hundred bytes
MAX_ID_CHARS = 128
REQUEST_LIMIT_BATCHES = 4  # the derived request limit: this many largest batches


def request_bytes(spec: PolicySpec, batch: int) -> int:
    """Return an upper bound on the size of a valid request [bytes].

    The bound is the tensors' bytes plus the length prefix and the largest header allowed, for
    `batch` observations of `spec`.
    """
    per_sample = sum(
        int(np.prod(shape)) * np.dtype(OBS_DTYPES[k]).itemsize
        for k, shape in spec.obs_shapes().items()
    )
    return 8 + MAX_HEADER_BYTES + int(batch) * per_sample


def default_request_limit(spec: PolicySpec, max_batch: int) -> int:
    """Return the service's request limit when none is given [bytes].

    REQUEST_LIMIT_BATCHES times a request of `max_batch` observations (a 128 x 128 model
    batching 8: 4.3 MB, not 64 MiB).
    """
    return REQUEST_LIMIT_BATCHES * request_bytes(spec, max_batch)
_ST_DTYPES = {"U8": np.uint8, "F32": np.float32}  # the only dtypes the protocol uses
_ST_NAME = {np.dtype(v): k for k, v in _ST_DTYPES.items()}
_WIRE_DTYPES = {k: np.dtype(v).newbyteorder("<") for k, v in _ST_DTYPES.items()}
_REQUEST_ST = {k: _ST_NAME[np.dtype(OBS_DTYPES[k])] for k in OBS_KEYS}
_TENSOR_ST = {k: _ST_NAME[np.dtype(v)] for k, v in OBS_DTYPES.items()}  # the optional ones too
_REQUEST_RANKS = {"rgb": (3, 4), "depth": (2, 3), "mask": (2, 3), "pose": (1, 2),
                  HISTORY_KEY: (2, 3), COUNT_KEY: (1, 2)}


def request_protocol(obs: Mapping[str, Any]) -> str:
    """Return the version a request of `obs` goes out in: the lowest that carries it, 2 at least.

    BASE_PROTOCOL ("2"), or "3" when it carries count_rate: a client that sends no count_rate
    writes what a service speaking only versions 1 and 2 reads, and gets `done` back from a
    model with a learned stop (protocol 1 would not carry it).
    """
    return REQUEST_SINCE[COUNT_KEY] if COUNT_KEY in obs else BASE_PROTOCOL


@dataclasses.dataclass(frozen=True)
class Request:
    """A decoded inference request; `obs` is batched (leading B axis on every key)."""

    obs: dict[str, np.ndarray]
    request_id: str
    protocol: str = PROTOCOL_VERSION  # the version it came in; the reply uses the same

    @property
    def batch_size(self) -> int:
        """Return the number of observations in the request (every key's leading axis)."""
        return int(self.obs["pose"].shape[0])


@dataclasses.dataclass(frozen=True)
class Response:
    """A decoded inference response: delta, std and, with a learned stop, done.

    delta and std are float32 [B, 7], metres and unitless quaternion; done is float32 [B] in
    [0, 1], the learned stop (None: protocol 1, or a model without one).
    """

    delta: np.ndarray
    std: np.ndarray
    request_id: str
    model_version: str
    done: np.ndarray | None = None
    protocol: str = PROTOCOL_VERSION


@dataclasses.dataclass(frozen=True)
class ErrorReply:
    """A decoded error reply."""

    code: str
    message: str
    field: str = ""
    request_id: str = ""


def new_request_id() -> str:
    """32 random hex digits (uuid4's randomness without building a UUID: a request's cost)."""
    return os.urandom(16).hex()


# --- encoding -------------------------------------------------------------------------------


_JSON = json.JSONEncoder(separators=(",", ":"))  # json.dumps(..., separators) builds one a call
_JSON_STR = json.encoder.encode_basestring_ascii  # what _JSON writes a string with
_NATIVE_IS_LITTLE = sys.byteorder == "little"
_F32_LE = np.dtype("<f4")
_LITTLE_ENDIAN = ("<", "|") + (("=",) if _NATIVE_IS_LITTLE else ())


def _wire_array(v: Any) -> np.ndarray:
    """Return `v` as a little-endian C-contiguous array.

    One that already is, as it usually is, passes through without np.ascontiguousarray's dtype
    round.
    """
    a = v if type(v) is np.ndarray else np.asarray(v)
    if a.flags.c_contiguous and a.dtype.byteorder in _LITTLE_ENDIAN:
        return a
    return np.ascontiguousarray(a, a.dtype.newbyteorder("<"))


@functools.lru_cache(maxsize=64)
def _tensor_entries(layout: tuple[tuple[str, str, tuple[int, ...], int], ...]) -> str:
    """Return the header's JSON after `__metadata__`, one `,"key":{...}` per tensor.

    The entries (key, wire dtype, shape, bytes) come back to back in key order: the same text
    json.dumps writes for the whole header, kept per layout because a client's requests repeat
    theirs call after call.
    """
    parts, offset = [], 0
    for key, st, shape, nbytes in layout:
        entry = {"dtype": st, "shape": list(shape), "data_offsets": [offset, offset + nbytes]}
        parts.append(f",{_JSON.encode(key)}:{_JSON.encode(entry)}")
        offset += nbytes
    return "".join(parts)


def _meta_json(metadata: Mapping[str, str]) -> str:
    """Return `_JSON.encode(dict(metadata))`, the same text, built faster.

    For strings alone it is each key and value through the encoder's own string escape, joined,
    without building an encoder a call.
    """
    if not all(type(k) is str and type(v) is str for k, v in metadata.items()):
        return _JSON.encode(dict(metadata))
    return "{" + ",".join([_JSON_STR(k) + ":" + _JSON_STR(v) for k, v in metadata.items()]) + "}"


def _assemble(meta_json: str, entries: str, arrays: list[np.ndarray]) -> bytes:
    """Assemble the message from the header's parts and the arrays.

    Length, header (`__metadata__`, then the tensor entries), padded with spaces to 8 bytes,
    then the arrays' bytes in the entries' order. bytes.join takes the (C-contiguous,
    little-endian) arrays' buffers as they are: one copy of each.
    """
    text = ('{"__metadata__":' + meta_json + entries + "}").encode("utf-8")
    text += b" " * (-len(text) % 8)
    return b"".join([struct.pack("<Q", len(text)), text, *arrays])


def _encode(tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str]) -> bytes:
    """Return a safetensors buffer, written here in one copy.

    safetensors.numpy.save copies each tensor twice; the header lists the tensors in key order,
    padded with spaces to 8 bytes.
    """
    names = sorted(tensors)
    arrays = [_wire_array(tensors[k]) for k in names]
    layout = []
    for key, a in zip(names, arrays, strict=True):
        st = _ST_NAME.get(a.dtype) or _ST_NAME.get(a.dtype.newbyteorder("="))
        if st is None:
            raise ContractError(ErrorCode.BAD_DTYPE, f"dtype {a.dtype.name} is not on the wire",
                                key)
        layout.append((key, st, a.shape, a.nbytes))
    return _assemble(_meta_json(metadata), _tensor_entries(tuple(layout)), arrays)


# A plainly valid request's tensors in key order, the order the header lists them in: without
# history, with it, with it and count_rate (the index: (L > 0) + counts; counts come only
# beside a history)
_REQUEST_ORDER = (tuple(sorted(OBS_KEYS)), tuple(sorted((*OBS_KEYS, HISTORY_KEY))),
                  tuple(sorted((*OBS_KEYS, HISTORY_KEY, COUNT_KEY))))


@functools.lru_cache(maxsize=64)
def _request_entries(batch: int, height: int, width: int, length: int, counts: bool) -> str:
    """Return the tensor entries `_encode` writes for a plainly valid request of these sizes.

    length 0: no history; counts: count_rate [batch, length] too. The header is a function of
    the five (`plain_sizes`), so it is kept per five.
    """
    shapes = {"rgb": (batch, height, width, 3), "depth": (batch, height, width),
              "mask": (batch, height, width), "pose": (batch, POSE_DIM),
              HISTORY_KEY: (batch, length, POSE_DIM), COUNT_KEY: (batch, length)}
    return _tensor_entries(tuple(
        (k, _TENSOR_ST[k], shapes[k], math.prod(shapes[k]) * np.dtype(OBS_DTYPES[k]).itemsize)
        for k in _REQUEST_ORDER[(length > 0) + counts]))


def _encode_plain(obs: Mapping[str, np.ndarray], sizes: tuple[int, int, int, int, bool],
                  meta_json: str) -> bytes | None:
    """Encode the request `_encode` writes for an observation `plain_sizes` passed, or None.

    `sizes` are the observation's sizes. The bytes come from the caller's arrays as they are (a
    single observation's bytes are its batch of one's), with the header's entries from
    `_request_entries`; None where an array is not C-contiguous or this machine is big-endian
    (then `_encode` turns them as it must).
    """
    if not _NATIVE_IS_LITTLE:
        return None
    try:
        return _assemble(meta_json, _request_entries(*sizes),
                         [obs[k] for k in _REQUEST_ORDER[(sizes[3] > 0) + sizes[4]]])
    except TypeError:
        # bytes.join takes an array's buffer only when it is C-contiguous (numpy exports no
        # other as a plain buffer), so this is the check, without a flags object per array
        return None


def _check_id(request_id: str) -> str:
    if not isinstance(request_id, str) or len(request_id) > MAX_ID_CHARS:
        raise ContractError(
            ErrorCode.BAD_VALUE,
            f"must be a string of at most {MAX_ID_CHARS} characters",
            "request_id",
        )
    return request_id


def _check_protocol(protocol: str) -> str:
    if protocol not in SUPPORTED_PROTOCOLS:
        raise ContractError(
            ErrorCode.BAD_VERSION,
            f"protocol version {str(protocol)[:32]!r} is not supported (this side speaks "
            f"{', '.join(map(repr, SUPPORTED_PROTOCOLS))})",
            "protocol",
        )
    return protocol


def encode_request(
    obs: Mapping[str, np.ndarray],
    request_id: str | None = None,
    spec: PolicySpec | None = None,
    protocol: str | None = None,
) -> bytes:
    """Validate an observation (single or batched) and encode it as a request message.

    The observation may carry `history` ([L, 7] / [B, L, 7]) from protocol 2 on, and beside it
    `count_rate` ([L] / [B, L], counts/s) in protocol 3; with `spec`, each must be there
    exactly when the spec has scan memory, or reads the counts. An older protocol cannot carry
    them (unknown_field). `protocol` None: `request_protocol(obs)`, the lowest that carries it
    (2, or 3 with count_rate).
    """
    if protocol is None:
        protocol = request_protocol(obs)
    else:
        _check_protocol(protocol)
        if protocol in _NO_COUNTS and COUNT_KEY in obs:  # named first: 3 carries all there is
            raise ContractError(
                ErrorCode.UNKNOWN_FIELD, f"protocol {protocol} has no count_rate tensor; it "
                f"goes in protocol {REQUEST_SINCE[COUNT_KEY]}", COUNT_KEY)
        if protocol == "1" and HISTORY_KEY in obs:
            raise ContractError(ErrorCode.UNKNOWN_FIELD, "protocol 1 has no history tensor",
                                HISTORY_KEY)
    sizes = plain_sizes(obs, spec)  # the usual request: valid, numpy arrays as they should be
    if sizes is None:
        batched = validate_observation(obs, spec)  # raises, naming the fault, or batches it
    rid = _check_id(new_request_id() if request_id is None else request_id)
    if sizes is not None:
        # the metadata as _meta_json writes it; the protocol is one of SUPPORTED_PROTOCOLS
        # (digits: nothing to escape)
        meta_json = f'{{"protocol":"{protocol}","kind":"request","request_id":{_JSON_STR(rid)}}}'
        data = _encode_plain(obs, sizes, meta_json)
        if data is not None:
            return data
        batched = validate_observation(obs, spec)
    return _encode(batched, {"protocol": protocol, "kind": "request", "request_id": rid})


def _check_actions(arrays: Mapping[str, np.ndarray]) -> None:
    """Check that delta and std are [B, 7] with one B, and done (if there) [B]."""
    for k in ACTION_KEYS:
        a = arrays[k]
        if a.ndim != 2 or a.shape[1] != POSE_DIM:
            raise ContractError(ErrorCode.BAD_SHAPE, f"expected [B, 7], got {list(a.shape)}", k)
    b = arrays["delta"].shape[0]
    if arrays["std"].shape[0] != b:
        raise ContractError(ErrorCode.BAD_SHAPE, "delta and std differ in batch size", "std")
    if DONE_KEY in arrays and arrays[DONE_KEY].shape != (b,):
        raise ContractError(
            ErrorCode.BAD_SHAPE,
            f"expected [{b}] (one per sample of delta), got {list(arrays[DONE_KEY].shape)}",
            DONE_KEY,
        )


def encode_response(
    delta: np.ndarray,
    std: np.ndarray,
    request_id: str,
    model_version: str,
    done: np.ndarray | None = None,
    protocol: str = BASE_PROTOCOL,
) -> bytes:
    """Encode a response; delta and std are float32 [B, 7], done (protocol 2 on) [B].

    `protocol` is its request's (versions 2 and 3 write the same tensors); the default is the
    version a request without count_rate goes out in.
    """
    _check_protocol(protocol)
    arrays = {"delta": np.asarray(delta, np.float32), "std": np.asarray(std, np.float32)}
    if done is not None:
        if protocol == "1":
            raise ContractError(ErrorCode.UNKNOWN_FIELD, "protocol 1 has no done tensor",
                                DONE_KEY)
        arrays[DONE_KEY] = np.asarray(done, np.float32)
    _check_actions(arrays)
    meta = {
        "protocol": protocol,
        "kind": "response",
        "request_id": _check_id(request_id),
        "model_version": str(model_version),
    }
    return _encode(arrays, meta)


def encode_error(error: ContractError, request_id: str = "") -> bytes:
    """Encode an error reply: UTF-8 JSON {protocol, code, field, message, request_id}."""
    body = {"protocol": PROTOCOL_VERSION, **error.to_dict(), "request_id": str(request_id)[:128]}
    return json.dumps(body).encode("utf-8")


# --- decoding -------------------------------------------------------------------------------


def parse_header(data: Any, max_bytes: int) -> tuple[bytes, dict[str, Any], dict[str, str]]:
    """Size checks and header parse; returns (bytes, tensor entries, metadata).

    The tensor entries may be shared with earlier calls (see `_HeaderCache`): read them, do
    not change them.
    """
    data, header, meta, _ = _parse(data, max_bytes)
    return data, header, meta


class _Known:
    """A header seen before, less its request id, and what was learnt from it.

    Its tensor entries, its metadata (request id aside) and, once decoded as such, the response
    layout it holds or the request checks it passed (both functions of the header alone, given
    the request's spec).
    """

    __slots__ = ("header", "meta", "request_checks", "response_plan")

    def __init__(self, header: dict[str, Any], meta: dict[str, str]) -> None:
        self.header, self.meta = header, meta
        self.response_plan: tuple | None = None  # see _as_written; None: not looked at yet
        # (spec, spans) once decode_request's checks passed for that spec (_request_checks)
        self.request_checks: tuple | None = None


class _HeaderCache:
    """Parsed headers by their text with the request id cut out.

    A client's requests, and a service's responses to it, repeat one header but for the
    request id, message after message; json.loads and the checks of the parse cost more than
    the rest of decoding a response. The text is split where the id's value starts (after
    the first `"request_id":"`) and ends (the next quote): A + id + B. A header whose A + B
    was parsed before, and whose id is letters and digits only, parses to what that one did
    with this id in place: when A + B holds no backslash (no escapes, so that quote ends the
    string and nothing else changes meaning) and no other "request_id" key (so this string is
    the one the metadata's request_id took, which the first parse confirms). Only headers
    that passed every check of parse_header are kept; anything else is parsed in full.
    """

    MARK = b'"request_id":"'
    MAX = 64  # distinct headers kept (a few per client and model); then it starts again

    def __init__(self) -> None:
        self._known: dict[bytes, _Known] = {}

    @classmethod
    def split(cls, text: bytes) -> tuple[bytes, str] | None:
        """Return (A + B, the id) for a header whose id may be cut out, else None."""
        i = text.find(cls.MARK)
        if i < 0:
            return None
        i += len(cls.MARK)
        j = text.find(b'"', i)
        rid = text[i:j]
        if j < 0 or not rid.isalnum():  # isalnum: ASCII letters and digits, not empty
            return None
        return text[:i] + text[j:], rid.decode("ascii")

    def get(self, key: bytes) -> _Known | None:
        return self._known.get(key)

    def put(self, key: bytes, rid: str, header: dict[str, Any], meta: dict[str, str]
            ) -> _Known | None:
        """Keep a fully parsed header when what it parsed to follows from its text."""
        if b"\\" in key or key.count(b'"request_id"') != 1 or meta.get("request_id") != rid:
            return None
        if len(self._known) >= self.MAX:
            self._known.clear()
        known = self._known[key] = _Known(header, meta)
        return known


_HEADERS = _HeaderCache()


def _parse(data: Any, max_bytes: int
           ) -> tuple[bytes, dict[str, Any], dict[str, str], _Known | None]:
    """parse_header, and the header's _Known entry where it has one."""
    if isinstance(data, memoryview | bytearray):
        data = bytes(data)
    if not isinstance(data, bytes):
        raise ContractError(
            ErrorCode.MALFORMED, f"payload must be bytes, got {type(data).__name__}"
        )
    if len(data) > max_bytes:
        raise ContractError(
            ErrorCode.TOO_LARGE, f"payload of {len(data)} bytes exceeds the limit of {max_bytes}"
        )
    if len(data) < 8:
        raise ContractError(ErrorCode.MALFORMED, f"payload of {len(data)} bytes is too short")
    (n,) = struct.unpack("<Q", data[:8])
    if n > MAX_HEADER_BYTES or n > len(data) - 8:
        raise ContractError(
            ErrorCode.MALFORMED, f"header length {n} is impossible for {len(data)} bytes"
        )
    text = data[8 : 8 + n]
    cut = _HEADERS.split(text)
    if cut is not None:
        known = _HEADERS.get(cut[0])
        if known is not None:  # the header as parsed before, with this message's id
            meta = dict(known.meta)
            meta["request_id"] = cut[1]
            return data, known.header, meta, known
    try:
        header = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ContractError(ErrorCode.MALFORMED, f"header is not JSON: {e}") from None
    if not isinstance(header, dict):
        raise ContractError(ErrorCode.MALFORMED, "header must be a JSON object")
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in meta.items()
    ):
        raise ContractError(ErrorCode.MALFORMED, "__metadata__ must map strings to strings")
    for name, entry in header.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("shape"), list):
            raise ContractError(ErrorCode.MALFORMED, "tensor entry is not valid", name)
    known = None if cut is None else _HEADERS.put(cut[0], cut[1], header, dict(meta))
    return data, header, meta, known


def _check_meta(meta: Mapping[str, str], kind: str) -> tuple[str, str]:
    """(request_id, protocol) of a message of `kind` in a supported version."""
    version = meta.get("protocol")
    if version is None:
        raise ContractError(ErrorCode.BAD_VERSION, "missing 'protocol' in metadata", "protocol")
    _check_protocol(version)
    if meta.get("kind") != kind:
        raise ContractError(
            ErrorCode.MALFORMED, f"expected a {kind} message, got {meta.get('kind')!r}", "kind"
        )
    return _check_id(meta.get("request_id", "")), version


def _check_entries(
    header: Mapping[str, Any],
    expected: Mapping[str, str],
    optional: Mapping[str, str] | None = None,
    unknown_why: Mapping[str, str] | None = None,
) -> None:
    """Every `expected` tensor there, nothing beyond `optional`, dtypes as named."""
    optional = optional or {}
    for key in expected:
        if key not in header:
            raise ContractError(ErrorCode.MISSING_FIELD, "tensor is missing", key)
    for key in header:
        if key not in expected and key not in optional:
            why = (unknown_why or {}).get(key, "unexpected tensor")
            raise ContractError(ErrorCode.UNKNOWN_FIELD, why, key[:64])
    for key, st in {**expected, **optional}.items():
        if key not in header:
            continue
        got = header[key].get("dtype")
        if got != st:
            raise ContractError(ErrorCode.BAD_DTYPE, f"expected dtype {st}, got {got!r}", key)


def _spans(header: Mapping[str, Any]
           ) -> tuple[tuple[tuple[int, int, str, np.dtype, list[int]], ...], int]:
    """Make the checks safetensors makes of a header's tensor entries and return their spans.

    The checks: known dtypes, whole non-negative dimensions, each tensor's bytes equal to its
    shape's, tensors back to back. Returns (begin, end, key, dtype, shape) of each in data
    order, and where the last ends.
    """
    spans = []
    for key, entry in header.items():
        dtype, shape, offsets = entry.get("dtype"), entry["shape"], entry.get("data_offsets")
        if dtype not in _ST_DTYPES:
            raise ContractError(ErrorCode.MALFORMED, f"unknown dtype {str(dtype)[:16]!r}",
                                key[:64])
        if not all(type(d) is int and d >= 0 for d in shape):
            raise ContractError(ErrorCode.MALFORMED, "shape must be whole numbers >= 0",
                                key[:64])
        if (not isinstance(offsets, list) or len(offsets) != 2
                or not all(type(o) is int for o in offsets)):
            raise ContractError(ErrorCode.MALFORMED, "data_offsets must be [begin, end]",
                                key[:64])
        itemsize = np.dtype(_ST_DTYPES[dtype]).itemsize
        if offsets[1] - offsets[0] != math.prod(shape) * itemsize:
            raise ContractError(ErrorCode.MALFORMED,
                                "data_offsets do not match the shape and dtype", key[:64])
        spans.append((offsets[0], offsets[1], key, _WIRE_DTYPES[dtype], shape))
    spans.sort(key=lambda span: span[:3])
    end = 0
    for begin, stop, key, _, _ in spans:
        if begin != end:
            raise ContractError(ErrorCode.MALFORMED, "tensors overlap or leave a gap", key[:64])
        end = stop
    return tuple(spans), end


def _views(data: bytes, spans: tuple[tuple[int, int, str, np.dtype, list[int]], ...],
           end: int) -> dict[str, np.ndarray]:
    """Return the tensors at `spans` (`_spans`) as read-only views into `data` (no copy).

    Only once the tensors are seen to cover the data section exactly.
    """
    (n,) = struct.unpack("<Q", data[:8])
    start, size = 8 + n, len(data) - 8 - n
    if end != size:
        raise ContractError(
            ErrorCode.MALFORMED, f"tensors cover {end} of the {size} data bytes")
    # an array made on the bytes at its offset with its shape: one numpy call per tensor
    return {key: np.ndarray(shape, dtype, data, start + begin)
            for begin, _, key, dtype, shape in spans}


def _load(data: bytes, header: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Return the tensors of a parsed message as read-only views into `data` (no copy).

    After the checks safetensors makes: known dtypes, whole non-negative dimensions, each
    tensor's bytes equal to its shape's, tensors back to back covering the data section
    exactly.
    """
    return _views(data, *_spans(header))


def _request_checks(header: Mapping[str, Any], spec: PolicySpec | None, version: str
                    ) -> tuple[tuple[tuple[int, int, str, np.dtype, list[int]], ...], int]:
    """Run decode_request's checks of a request's header for `spec`, then return its spans.

    The checks raise as they fail, in turn; the spans are `_spans`'. All are a function of the
    header, the spec and the version, so a header seen before (`_Known`) keeps what they gave
    for its spec.
    """
    memory = spec is not None and spec.history_length > 0
    counts = spec is not None and spec.count_input
    # the version to name where this one cannot carry what the model needs: 3 for a model that
    # reads the counts (history alone would not do), else 2
    needed = REQUEST_SINCE[COUNT_KEY] if counts else REQUEST_SINCE[HISTORY_KEY]
    optional, why = {}, {}
    if version == "1":
        why[HISTORY_KEY] = "protocol 1 has no history tensor" + (
            ", and this model has no scan memory" if spec is not None and not memory
            else f"; send it in protocol {needed}")
    elif spec is None or memory:
        optional[HISTORY_KEY] = _TENSOR_ST[HISTORY_KEY]
    else:
        why[HISTORY_KEY] = "this model has no scan memory (history_length 0)"
    if version in _NO_COUNTS:
        why[COUNT_KEY] = f"protocol {version} has no count_rate tensor" + (
            ", and this model does not read the probe's counts"
            if spec is not None and not counts
            else f"; send it in protocol {REQUEST_SINCE[COUNT_KEY]}")
    elif spec is None or counts:
        optional[COUNT_KEY] = _TENSOR_ST[COUNT_KEY]
    else:
        why[COUNT_KEY] = "this model does not read the probe's counts (count_input false)"
    _check_entries(header, _REQUEST_ST, optional, why)
    for key, ranks in _REQUEST_RANKS.items():
        if key in header and len(header[key]["shape"]) not in ranks:
            raise ContractError(
                ErrorCode.BAD_SHAPE,
                f"expected rank {ranks[0]} or {ranks[1]}, got shape {header[key]['shape']}",
                key,
            )
    if memory and HISTORY_KEY not in header:
        raise ContractError(
            ErrorCode.MISSING_FIELD,
            f"this model has scan memory: it needs history [B, {spec.history_length}, 7] "
            f"(stride {spec.history_stride} ticks)"
            + (f", which protocol 1 cannot carry; send protocol {needed}"
               if version == "1" else ""),
            HISTORY_KEY,
        )
    if counts and COUNT_KEY not in header:
        raise ContractError(
            ErrorCode.MISSING_FIELD,
            f"this model reads the probe's counts: it needs count_rate [B, "
            f"{spec.history_length}] (counts/s over each history entry's "
            f"{spec.history_stride} ticks)"
            + (f", which protocol {version} cannot carry; send protocol {needed}"
               if version in _NO_COUNTS else ""),
            COUNT_KEY,
        )
    return _spans(header)


def decode_request(
    data: Any, spec: PolicySpec | None = None, max_bytes: int = DEFAULT_MAX_BYTES
) -> Request:
    """Decode and validate a request; raises ContractError (never anything else).

    The request's arrays are read-only views into `data` (a request is decoded without
    copying its tensors).

    With `spec`, history is required exactly when the spec has scan memory: a request without
    it (protocol 1 cannot carry it) is missing_field "history", a request with it for a
    memory-less spec unknown_field "history"; count_rate likewise when the spec reads the counts
    (count_input; protocols 1 and 2 cannot carry it). Without `spec`, protocols 2 and 3 may carry
    history or not, and protocol 3 count_rate beside it or not.
    """
    try:
        data, header, meta, known = _parse(data, max_bytes)
        rid, version = _check_meta(meta, "request")
        kept = None if known is None else known.request_checks
        if kept is not None and kept[0] is spec:  # this header passed them for this spec
            spans = kept[1]
        else:
            spans = _request_checks(header, spec, version)
            if known is not None:
                known.request_checks = (spec, spans)
        obs = validate_observation(_views(data, *spans), spec)
        return Request(obs=obs, request_id=rid, protocol=version)
    except ContractError:
        raise
    except Exception as e:  # the boundary promise: nothing but ContractError leaves here
        raise ContractError(
            ErrorCode.MALFORMED, f"undecodable request: {type(e).__name__}"
        ) from None


@functools.lru_cache(maxsize=64)
def _response_layout(batch: int, done: bool
                     ) -> tuple[dict[str, Any], tuple[tuple[str, slice, tuple[int, ...]], ...]]:
    """Return the tensor entries encode_response writes for `batch` predictions, and their slices.

    With done or not: delta [B, 7], done [B], std [B, 7], all F32, back to back in key order;
    and where each lies among the data section's floats.
    """
    entries, places, offset = {}, [], 0
    for key in sorted(ACTION_KEYS + ((DONE_KEY,) if done else ())):
        shape = (batch,) if key == DONE_KEY else (batch, POSE_DIM)
        nbytes = 4 * math.prod(shape)
        entries[key] = {"dtype": "F32", "shape": list(shape),
                        "data_offsets": [offset, offset + nbytes]}
        places.append((key, slice(offset // 4, (offset + nbytes) // 4), shape))
        offset += nbytes
    return entries, tuple(places)


def _written_plan(header: Mapping[str, Any], version: str
                  ) -> tuple[tuple[tuple[str, slice, tuple[int, ...]], ...], int] | None:
    """Return where each array lies among the data section's floats, and how many there are.

    Only when a response's tensor entries are exactly those encode_response writes, which every
    check of decode_response's passes; else None. One dict comparison in place of the walk
    through each entry (the client decodes a response per request).
    """
    delta = header.get("delta")
    batch = delta["shape"][0] if isinstance(delta, dict) and delta["shape"] else None
    if type(batch) is not int or batch < 0:
        return None
    entries, places = _response_layout(batch, version != "1" and DONE_KEY in header)
    # == takes 7.0 and True for 7 and 1; the full checks refuse them, so the types count too
    if header != entries or not all(type(d) is int for e in header.values()
                                    for d in (*e["shape"], *e["data_offsets"])):
        return None
    return places, places[-1][1].stop


def _as_written(data: bytes, header: Mapping[str, Any], version: str, known: _Known | None
                ) -> dict[str, np.ndarray] | None:
    """Return a response's arrays (copied, writable) when written as encode_response writes them.

    That is, when its entries are those encode_response writes (`_written_plan`) and fill the
    data section; else None. A header seen before (`known`) keeps its plan, so a client's
    responses are compared once, not each time.
    """
    if known is None:
        plan = _written_plan(header, version)
    else:
        if known.response_plan is None:
            known.response_plan = _written_plan(header, version) or ()
        plan = known.response_plan
    if not plan:
        return None
    places, floats = plan
    (n,) = struct.unpack("<Q", data[:8])
    if len(data) - 8 - n != 4 * floats:
        return None
    # the data section copied (writable, as the full path's copies are), each array made on
    # it with its shape at its offset: one numpy call per array (bytes and bytearray copies
    # are plain Python's, which stays in the caches; numpy's code does not)
    values = bytearray(data[8 + n:])
    return {key: np.ndarray(shape, _F32_LE, values, 4 * where.start)
            for key, where, shape in places}


def decode_response_parts(data: Any, max_bytes: int = DEFAULT_MAX_BYTES
                          ) -> tuple[dict[str, np.ndarray], str, str, str]:
    """Decode a response's contents without building the Response.

    Returns (arrays: delta, std and done if there, request_id, model_version, protocol). For the
    client, which builds a Prediction from them; raises ContractError (never anything else).
    """
    try:
        data, header, meta, known = _parse(data, max_bytes)
        rid, version = _check_meta(meta, "response")
        arrays = _as_written(data, header, version, known)
        if arrays is None:  # not the layout encode_response writes: the full checks say why
            optional = {} if version == "1" else {DONE_KEY: "F32"}
            why = {DONE_KEY: "protocol 1 has no done tensor"}
            _check_entries(header, {k: "F32" for k in ACTION_KEYS}, optional, why)
            arrays = {k: a.copy() for k, a in _load(data, header).items()}  # small; writable
            _check_actions(arrays)
        return arrays, rid, meta.get("model_version", ""), version
    except ContractError:
        raise
    except Exception as e:
        raise ContractError(
            ErrorCode.MALFORMED, f"undecodable response: {type(e).__name__}"
        ) from None


def decode_response(data: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> Response:
    """Decode a response of either protocol; raises ContractError (never anything else)."""
    arrays, rid, model_version, version = decode_response_parts(data, max_bytes)
    return Response(delta=arrays["delta"], std=arrays["std"], request_id=rid,
                    model_version=model_version, done=arrays.get(DONE_KEY), protocol=version)


def peek_kind(data: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> str:
    """'request' or 'response' from a safetensors message's metadata, 'error' for JSON."""
    if bytes(data[:1]) == b"{":
        return "error"
    try:
        _, _, meta = parse_header(data, max_bytes)
    except Exception:
        return "unknown"
    return meta.get("kind", "unknown")


def decode_error(data: Any) -> ErrorReply:
    """Decode an error reply; a payload that is not the JSON form becomes an `internal` error."""
    try:
        raw = bytes(data)
        body = json.loads(raw.decode("utf-8"))
        if not isinstance(body, dict):
            raise ValueError("not an object")
        return ErrorReply(
            code=str(body.get("code", ErrorCode.INTERNAL.value)),
            message=str(body.get("message", "")),
            field=str(body.get("field", "")),
            request_id=str(body.get("request_id", "")),
        )
    except Exception:
        text = bytes(data)[:500].decode("utf-8", "replace") if data is not None else ""
        return ErrorReply(code=ErrorCode.INTERNAL.value, message=f"unstructured error: {text}")
