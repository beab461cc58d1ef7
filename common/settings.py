"""`KEY=VALUE` settings from the command line: parsed, and checked against the field's kind.

Shared by `gammapilot train --set` (training.config_file) and the harness's `--refine-set`
(sim_harness.refine.with_settings): one rule for what a value from a flag may be. Standard
library only.
"""

from __future__ import annotations

import json
from typing import Any


def parse_set(items: list[str], flag: str = "--set") -> list[tuple[str, Any]]:
    """`KEY=VALUE` strings (VALUE as JSON, else kept as a string) as key, value pairs.

    A string without `=` or key is a ValueError naming `flag`.
    """
    out = []
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag}: expected KEY=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out.append((key, value))
    return out


def same_kind(where: str, old: Any, new: Any) -> Any:
    """Return `new` for a field that held `old`, if it is of the same kind.

    A number for a number (an int stays an int), a flag for a flag, a list for a list; else a
    ValueError naming `where`.
    """
    def kind(v: Any) -> str:
        if isinstance(v, bool):
            return "true or false"
        if isinstance(v, int | float):
            return "a number"
        return {str: "a string", list: "a list", tuple: "a list",
                dict: "a section"}.get(type(v), "")

    if old is None or new is None or kind(old) == kind(new):
        if isinstance(old, float) and isinstance(new, int) and not isinstance(new, bool):
            return float(new)  # 25 and 25.0 are one config, with one hash
        if isinstance(old, int) and not isinstance(old, bool) and isinstance(new, float):
            if not new.is_integer():
                raise ValueError(f"{where}: expected a whole number, got {new!r}")
            return int(new)
        return new
    raise ValueError(f"{where}: expected {kind(old)}, got {json.dumps(new)}")
