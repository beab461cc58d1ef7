"""The gammapilot inference service: an ONNX policy behind Zenoh queryables.

Imports contract, onnxruntime, zenoh, prometheus-client and numpy only (never torch), so the
service image stays small. `PolicyService` is the server; `gammapilot serve` runs it.
"""

from service.config import ServiceConfig
from service.model import ModelLoadError, PolicyModel

__all__ = ["ModelLoadError", "PolicyModel", "ServiceConfig"]
