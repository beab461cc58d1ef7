"""Domain exceptions of the simulated world."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene cannot be built or loaded (missing file, empty or broken mesh, absurd size)."""


class WorldError(RuntimeError):
    """The simulated world was used wrongly (closed client, wrong joint count, no tissue hit)."""
