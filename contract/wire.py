"""The service's wire format: safetensors messages for requests and responses, JSON for errors.

safetensors is cross-language and executes no code on load. A message is
`u64 little-endian header length | JSON header | raw little-endian tensor bytes`; string metadata
(protocol version, message kind, request id) lives in the header's `__metadata__`. docs/wire.md
is the normative description. Decoding never lets an exception other than ContractError escape.
"""

from __future__ import annotations

import dataclasses
import json
import struct
import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np
import safetensors.numpy

from contract.errors import ContractError, ErrorCode
from contract.pose import POSE_DIM
from contract.spec import ACTION_KEYS, OBS_DTYPES, OBS_KEYS, PolicySpec, validate_observation

PROTOCOL_VERSION = "1"
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
MAX_HEADER_BYTES = 64 * 1024  # a valid header is a few hundred bytes
MAX_ID_CHARS = 128
_ST_DTYPES = {"U8": np.uint8, "F32": np.float32}  # the only dtypes the protocol uses
_ST_NAME = {np.dtype(v): k for k, v in _ST_DTYPES.items()}
_REQUEST_ST = {k: _ST_NAME[np.dtype(OBS_DTYPES[k])] for k in OBS_KEYS}
_REQUEST_RANKS = {"rgb": (3, 4), "depth": (2, 3), "mask": (2, 3), "pose": (1, 2)}


@dataclasses.dataclass(frozen=True)
class Request:
    """A decoded inference request; `obs` is batched (leading B axis on every key)."""

    obs: dict[str, np.ndarray]
    request_id: str

    @property
    def batch_size(self) -> int:
        return int(self.obs["pose"].shape[0])


@dataclasses.dataclass(frozen=True)
class Response:
    """A decoded inference response: delta and std, float32 [B, 7], metres and unitless quat."""

    delta: np.ndarray
    std: np.ndarray
    request_id: str
    model_version: str


@dataclasses.dataclass(frozen=True)
class ErrorReply:
    """A decoded error reply."""

    code: str
    message: str
    field: str = ""
    request_id: str = ""


def new_request_id() -> str:
    return uuid.uuid4().hex


# --- encoding -------------------------------------------------------------------------------


def _encode(tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str]) -> bytes:
    arrays = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
    return safetensors.numpy.save(arrays, metadata=dict(metadata))


def _check_id(request_id: str) -> str:
    if not isinstance(request_id, str) or len(request_id) > MAX_ID_CHARS:
        raise ContractError(
            ErrorCode.BAD_VALUE,
            f"must be a string of at most {MAX_ID_CHARS} characters",
            "request_id",
        )
    return request_id


def encode_request(
    obs: Mapping[str, np.ndarray], request_id: str | None = None, spec: PolicySpec | None = None
) -> bytes:
    """Validate an observation (single or batched) and encode it as a request message."""
    batched = validate_observation(obs, spec)
    rid = _check_id(new_request_id() if request_id is None else request_id)
    meta = {"protocol": PROTOCOL_VERSION, "kind": "request", "request_id": rid}
    return _encode(batched, meta)


def encode_response(
    delta: np.ndarray, std: np.ndarray, request_id: str, model_version: str
) -> bytes:
    """Encode a response; delta and std are float32 [B, 7]."""
    arrays = {"delta": np.asarray(delta, np.float32), "std": np.asarray(std, np.float32)}
    for k, a in arrays.items():
        if a.ndim != 2 or a.shape[1] != POSE_DIM:
            raise ContractError(ErrorCode.BAD_SHAPE, f"expected [B, 7], got {list(a.shape)}", k)
    if arrays["delta"].shape != arrays["std"].shape:
        raise ContractError(ErrorCode.BAD_SHAPE, "delta and std differ in batch size", "std")
    meta = {
        "protocol": PROTOCOL_VERSION,
        "kind": "response",
        "request_id": _check_id(request_id),
        "model_version": str(model_version),
    }
    return _encode(arrays, meta)


def encode_error(error: ContractError, request_id: str = "") -> bytes:
    """An error reply: UTF-8 JSON {protocol, code, field, message, request_id}."""
    body = {"protocol": PROTOCOL_VERSION, **error.to_dict(), "request_id": str(request_id)[:128]}
    return json.dumps(body).encode("utf-8")


# --- decoding -------------------------------------------------------------------------------


def parse_header(data: Any, max_bytes: int) -> tuple[bytes, dict[str, Any], dict[str, str]]:
    """Size checks and header parse; returns (bytes, tensor entries, metadata)."""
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
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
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
    return data, header, meta


def _check_meta(meta: Mapping[str, str], kind: str) -> str:
    version = meta.get("protocol")
    if version is None:
        raise ContractError(ErrorCode.BAD_VERSION, "missing 'protocol' in metadata", "protocol")
    if version != PROTOCOL_VERSION:
        raise ContractError(
            ErrorCode.BAD_VERSION,
            f"protocol version {version[:32]!r} is not supported (this side speaks "
            f"{PROTOCOL_VERSION!r})",
            "protocol",
        )
    if meta.get("kind") != kind:
        raise ContractError(
            ErrorCode.MALFORMED, f"expected a {kind} message, got {meta.get('kind')!r}", "kind"
        )
    return _check_id(meta.get("request_id", ""))


def _check_entries(header: Mapping[str, Any], expected: Mapping[str, str]) -> None:
    for key in expected:
        if key not in header:
            raise ContractError(ErrorCode.MISSING_FIELD, "tensor is missing", key)
    for key in header:
        if key not in expected:
            raise ContractError(ErrorCode.UNKNOWN_FIELD, "unexpected tensor", key[:64])
    for key, st in expected.items():
        got = header[key].get("dtype")
        if got != st:
            raise ContractError(ErrorCode.BAD_DTYPE, f"expected dtype {st}, got {got!r}", key)


def _load(data: bytes) -> dict[str, np.ndarray]:
    try:
        return safetensors.numpy.load(data)
    except Exception as e:  # safetensors raises its own error type and sometimes others
        raise ContractError(ErrorCode.MALFORMED, f"tensor data is not valid: {e}") from None


def decode_request(
    data: Any, spec: PolicySpec | None = None, max_bytes: int = DEFAULT_MAX_BYTES
) -> Request:
    """Decode and validate a request; raises ContractError (never anything else)."""
    try:
        data, header, meta = parse_header(data, max_bytes)
        rid = _check_meta(meta, "request")
        _check_entries(header, _REQUEST_ST)
        for key, ranks in _REQUEST_RANKS.items():
            if len(header[key]["shape"]) not in ranks:
                raise ContractError(
                    ErrorCode.BAD_SHAPE,
                    f"expected rank {ranks[0]} or {ranks[1]}, got shape {header[key]['shape']}",
                    key,
                )
        obs = validate_observation(_load(data), spec)
        return Request(obs=obs, request_id=rid)
    except ContractError:
        raise
    except Exception as e:  # the boundary promise: nothing but ContractError leaves here
        raise ContractError(
            ErrorCode.MALFORMED, f"undecodable request: {type(e).__name__}"
        ) from None


def decode_response(data: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> Response:
    """Decode a response; raises ContractError (never anything else)."""
    try:
        data, header, meta = parse_header(data, max_bytes)
        rid = _check_meta(meta, "response")
        _check_entries(header, {k: "F32" for k in ACTION_KEYS})
        arrays = _load(data)
        for key in ACTION_KEYS:
            a = arrays[key]
            if a.ndim != 2 or a.shape[1] != POSE_DIM:
                raise ContractError(
                    ErrorCode.BAD_SHAPE, f"expected [B, 7], got {list(a.shape)}", key
                )
        if arrays["delta"].shape != arrays["std"].shape:
            raise ContractError(ErrorCode.BAD_SHAPE, "delta and std differ in batch size", "std")
        return Response(
            delta=arrays["delta"],
            std=arrays["std"],
            request_id=rid,
            model_version=meta.get("model_version", ""),
        )
    except ContractError:
        raise
    except Exception as e:
        raise ContractError(
            ErrorCode.MALFORMED, f"undecodable response: {type(e).__name__}"
        ) from None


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
