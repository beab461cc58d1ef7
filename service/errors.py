"""Errors of the service room that the router shares (without onnxruntime)."""

from __future__ import annotations


class ServiceStartError(RuntimeError):
    """The service could not start (endpoint in use, bad Zenoh configuration, metrics port)."""


def first_line(e: BaseException) -> str:
    """Return the first line of an exception's text, without zenoh's Rust source location."""
    text = str(e).strip()
    line = text.splitlines()[0] if text else type(e).__name__
    cut = line.find(" at /")  # zenoh appends the Rust source location
    return (line[:cut] if cut > 0 else line)[:300]
