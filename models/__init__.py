"""The scan policy this distribution ships: an exported ensemble with its model card.

`gammapilot serve` without `--model` serves it; `configs/scan.toml` is the recipe that made it
(`gammapilot pipeline configs/scan.toml --ship models/scan-v1.onnx`, or `make paper`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

SHIPPED_NAME = "scan-v1"


def shipped_model() -> Path:
    """Return the shipped ONNX file (in the checkout's models/ folder, or the installed package)."""
    return Path(__file__).with_name(f"{SHIPPED_NAME}.onnx")


def shipped_card() -> dict[str, Any]:
    """Return the shipped model's card: recipe, dataset, commit and closed-loop figures."""
    return json.loads(shipped_model().with_suffix(".card.json").read_text())
