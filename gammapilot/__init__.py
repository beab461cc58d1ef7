"""gammapilot: automated drop-in gamma probe scanning, as one import package.

The rooms are its subpackages: gammapilot.contract, gammapilot.sim_harness, gammapilot.training,
gammapilot.export, gammapilot.service, gammapilot.client and gammapilot.dagger (in the
repository each is a top-level folder; pyproject.toml maps them with package-dir). The command
is gammapilot.cli; its entry point `main` and the names the tests use are re-exported here, and
loaded on first use, so that importing a room does not import the command line.
"""

from __future__ import annotations

from typing import Any

_CLI_NAMES = ("main", "build_parser", "missing_modules", "install_hint", "ROOMS",
              "EXTRA_MODULES", "COMMAND_EXTRAS")
__all__ = list(_CLI_NAMES)


def __getattr__(name: str) -> Any:
    if name in _CLI_NAMES:
        from gammapilot import cli

        return getattr(cli, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
