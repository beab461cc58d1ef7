"""Structured errors shared by the wire format, the validator, the service and the client.

An error carries a stable machine-readable code, the field it concerns (empty when none) and a
human message that names the field and the problem.
"""

from __future__ import annotations

import enum


class ErrorCode(enum.StrEnum):
    """Stable error codes; their string values travel on the wire (docs/wire.md)."""

    MALFORMED = "malformed"  # bytes that are not a valid message
    TOO_LARGE = "too_large"  # payload over the size limit
    BAD_VERSION = "bad_version"  # unknown or missing protocol version
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    BAD_DTYPE = "bad_dtype"
    BAD_SHAPE = "bad_shape"
    NON_FINITE = "non_finite"  # NaN or Inf
    BAD_VALUE = "bad_value"  # finite but outside the allowed range
    BUSY = "busy"  # service queue full: retry later
    UNAVAILABLE = "unavailable"  # service shutting down
    INTERNAL = "internal"  # a fault in the service, not in the request


class ContractError(ValueError):
    """A message or observation that breaks the contract; names the field and the problem."""

    def __init__(self, code: ErrorCode, message: str, field: str = "") -> None:
        self.code = ErrorCode(code)
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)

    def to_dict(self) -> dict[str, str]:
        """JSON-ready form used in error replies."""
        return {"code": self.code.value, "field": self.field, "message": self.message}
