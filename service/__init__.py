"""The gammapilot inference service: an ONNX policy behind Zenoh queryables.

Imports contract, onnxruntime, zenoh, prometheus-client and numpy only (never torch), so the
service image stays small. `PolicyService` is the server; `gammapilot serve` runs it. The names
below load on first use: `gammapilot health` and `router` need zenoh only, not onnxruntime.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {"ServiceConfig": "gammapilot.service.config", "ModelLoadError": "gammapilot.service.model",
          "PolicyModel": "gammapilot.service.model"}
__all__ = ["ModelLoadError", "PolicyModel", "ServiceConfig"]


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'gammapilot.service' has no attribute {name!r}")
