"""The `gammapilot` command: one entry point whose subcommands come from the installed rooms.

Each room that offers commands has a `cli.py` with `register(subparsers)`; it must import only
the standard library at module level, so `gammapilot --help` is fast and works in an image that
carries a single room (the service container has only `contract` and `service`).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import os
import sys

ROOMS = ("contract", "sim_harness", "training", "export", "service", "client", "dagger")


def _version() -> str:
    try:
        return importlib.metadata.version("gammapilot")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors in one line (the usage itself is one `--help` away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="gammapilot",
        description="Automated drop-in gamma probe scanning: simulate, learn, export, serve, "
        "roll out.",
    )
    parser.add_argument("--version", action="version", version=f"gammapilot {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for room in ROOMS:
        try:
            if importlib.util.find_spec(f"{room}.cli") is None:
                continue
        except ModuleNotFoundError:  # the room itself is not installed here
            continue
        importlib.import_module(f"{room}.cli").register(sub)
    return parser


def _close_progress_bars() -> None:
    """Clear the progress bars an exception left open (the traceback keeps their loops
    alive), so the error line starts a line of its own instead of ending a bar's."""
    tqdm = sys.modules.get("tqdm")  # never imported here: the service image has no tqdm
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        bar.leave = False
        bar.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        _close_progress_bars()
        print("gammapilot: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        # User-facing failures (bad input, missing file, unreachable service) end in one line;
        # anything else is a fault of ours, said so, also in one line. GAMMAPILOT_DEBUG=1
        # shows the traceback.
        if os.environ.get("GAMMAPILOT_DEBUG"):
            raise
        _close_progress_bars()
        text = " ".join(str(e).splitlines()) or type(e).__name__
        if not isinstance(e, ValueError | OSError | RuntimeError):
            text = (f"internal error: {type(e).__name__}: {text} (GAMMAPILOT_DEBUG=1 shows "
                    "the traceback)")
        print(f"gammapilot {args.command}: error: {text}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
