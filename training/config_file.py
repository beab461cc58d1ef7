"""Recipe files: a training configuration written by hand (TOML or JSON) instead of `--set` flags.

A file names a built-in preset to start from (`base`, one of configuration_gamma.PRESETS) and
the fields it changes, in the sections of ExperimentConfig:

    base = "coverage"
    name = "scan-stop3"
    [policy]
    stop_label = "soft"
    [train.augment]
    pose_tilt_deg = 25

Every field goes through the same validation as `gammapilot train --set KEY=VALUE` (an unknown
or misspelt field is refused by name, a value of the wrong kind by its field), so a file and
the flags it replaces give the same config and the same config hash.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any

from gammapilot.common.settings import same_kind
from gammapilot.training.configuration_gamma import PRESETS, ExperimentConfig, preset

CONFIG_SUFFIXES = (".toml", ".json")


def is_config_file(name_or_path: str) -> bool:
    """Whether `--config` names a file (a path or a recipe suffix) rather than a preset."""
    return name_or_path not in PRESETS and (
        Path(name_or_path).suffix in CONFIG_SUFFIXES or "/" in name_or_path)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Return the table a TOML or JSON recipe file holds; else raise ValueError naming the file."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--config {path}: is a folder; give a .toml or .json recipe file")
    if not path.is_file():
        raise ValueError(f"--config {path}: no such file (and not a preset: "
                         f"{', '.join(PRESETS)})")
    if path.suffix not in CONFIG_SUFFIXES:
        raise ValueError(f"--config {path}: a recipe file ends in .toml or .json")
    try:
        text = path.read_text()
        table = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"--config {path}: not valid {path.suffix[1:].upper()} ({e})") from None
    if not isinstance(table, dict):
        raise ValueError(f"--config {path}: holds no table of fields")
    return table


def load_config(name_or_path: str) -> ExperimentConfig:
    """Load a built-in preset by name, or a recipe file (its `base` preset with its fields set)."""
    if not is_config_file(name_or_path):
        return preset(name_or_path)
    path = Path(name_or_path)
    table = dict(read_config_file(path))
    base = table.pop("base", None)
    if base is not None and base not in PRESETS:
        raise ValueError(f"--config {path}: base {base!r} is not a preset; choose one of "
                         f"{', '.join(PRESETS)}")
    cfg = preset(base) if base is not None else ExperimentConfig(name=path.stem)
    items = flatten(table)
    if "name" not in table:
        items.append(("name", path.stem))
    return set_fields(cfg, items, f"--config {path}")


def flatten(table: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Flatten nested sections into dotted keys.

    {"train": {"augment": {"x": 1}}} -> [("train.augment.x", 1)]. A section is a table; a list
    stays a value.
    """
    out: list[tuple[str, Any]] = []
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out += flatten(value, path + ".")
        else:
            out.append((path, value))
    return out


def set_fields(cfg: ExperimentConfig, items: list[tuple[str, Any]],
               source: str = "--set") -> ExperimentConfig:
    """Return `cfg` with each dotted field set.

    The config is rebuilt, so every field is validated again. An unknown key, a section given a
    value or a value of another kind is refused, naming `source` and the field.
    """
    d = dataclasses.asdict(cfg)  # every field (to_dict leaves out some at their default)
    for key, value in items:
        node, parts = d, key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"{source} {key}: {part!r} is not a config section")
            node = node[part]
        if parts[-1] not in node:
            raise ValueError(f"{source} {key}: no such config field")
        if isinstance(node[parts[-1]], dict):
            raise ValueError(f"{source} {key}: is a config section, not a field")
        node[parts[-1]] = same_kind(f"{source} {key}", node[parts[-1]], value)
    try:
        return ExperimentConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {e}") from None
