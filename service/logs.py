"""JSON-lines logging for the service: one object per line, easy to ship and to grep."""

from __future__ import annotations

import json
import logging
import sys
import time

_STD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """Formats a record as {"ts", "level", "logger", "msg", ...extra fields}.

    Written here rather than pulled in (python-json-logger) because it is a dozen lines and the
    service image should carry as few packages as possible.
    """

    def format(self, record: logging.LogRecord) -> str:
        """Format a record as one JSON line (its extra fields included)."""
        out = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _STD_ATTRS and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def setup_logging(level: str = "info") -> logging.Logger:
    """JSON lines on stderr for the `gammapilot.service` logger; returns it."""
    logger = logging.getLogger("gammapilot.service")
    logger.setLevel(level.upper())
    if not any(getattr(h, "_gammapilot", False) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JsonFormatter())
        handler._gammapilot = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
        logger.propagate = False
    return logger
