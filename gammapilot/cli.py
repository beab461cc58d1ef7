"""The `gammapilot` command: one entry point whose subcommands come from the installed rooms.

Each room (the subpackage gammapilot.<room>) that offers commands has a `cli.py` with
`register(subparsers)`; it must import only the standard library at module level, so
`gammapilot --help` is fast and works in an image that carries a single room (the service
container has only `gammapilot.contract`, `gammapilot.common`, `gammapilot.service`
and `gammapilot.models`).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import os
import sys

ROOMS = ("contract", "sim_harness", "training", "export", "service", "client", "dagger",
         "pipeline")

# The optional groups of pyproject.toml (`pip install "gammapilot[GROUP]"`), each as the import
# names of its distributions (tests/test_install.py keeps this in step with pyproject.toml),
# and the groups each command needs. A command of no group needs only numpy and safetensors.
EXTRA_MODULES = {
    "service": ("onnxruntime", "zenoh", "prometheus_client"),
    "client": ("zenoh",),
    "metrics": ("zenoh", "matplotlib", "shapely", "imageio", "imageio_ffmpeg", "tqdm", "scipy",
                "numba"),
    "sim": ("pybullet", "pinocchio", "pink", "daqp", "qpsolvers", "trimesh", "rtree",
            "fast_simplification", "scipy", "shapely", "cv2", "h5py", "PIL", "matplotlib",
            "tqdm", "zenoh", "gymnasium", "numba"),
    "train": ("torch", "h5py", "matplotlib", "tqdm"),
    "export": ("torch", "onnx", "onnxscript", "onnxruntime", "h5py", "tqdm"),
    "viz": ("rerun", "h5py", "shapely"),  # Rerun recordings: in no image, not in `all`
    "lerobot": ("pyarrow", "h5py", "imageio_ffmpeg", "PIL", "tqdm"),
}
COMMAND_EXTRAS = {
    "serve": ("service",), "health": ("service",), "router": ("service",),
    "metrics": ("metrics",),
    "scene": ("sim",), "generate": ("sim",), "rollout": ("sim",),
    "train": ("train",), "evaluate": ("train",),
    "export": ("export",),
    "dagger": ("sim", "train"),
    "view": ("viz",),
    "dataset": ("lerobot",),
    "closed-loop": ("service", "metrics", "sim"),
    "pipeline": ("sim", "train", "export", "service", "metrics"),
}


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def missing_modules(command: str) -> list[str]:
    """Return the modules `command` needs that cannot be imported here (none: it can run)."""
    needed = dict.fromkeys(m for g in COMMAND_EXTRAS.get(command, ()) for m in EXTRA_MODULES[g])
    return [m for m in needed if not _importable(m)]


def install_hint(command: str) -> str:
    """Return the pip command that installs the extras `command` needs."""
    groups = ",".join(COMMAND_EXTRAS.get(command, ()))
    return f"pip install 'gammapilot[{groups}]'"


class _Commands:
    """What a room's register() sees as `sub`.

    Commands whose groups are installed go to the real subparsers; the others are built on a
    parser that is thrown away, and remembered.
    """

    def __init__(self, sub: argparse._SubParsersAction) -> None:
        self._sub = sub
        self.missing: dict[str, list[str]] = {}

    def add_parser(self, name: str, **kwargs):
        absent = missing_modules(name)
        if absent:
            self.missing[name] = absent
            return _Parser(prog=f"gammapilot {name}", add_help=False)
        return self._sub.add_parser(name, **kwargs)


def _epilog(missing: dict[str, list[str]]) -> str:
    """Which optional groups are installed, and what each missing command needs."""
    groups = [g for g, mods in EXTRA_MODULES.items() if all(_importable(m) for m in mods)]
    lines = [f"installed groups: {', '.join(groups) or 'none (spec and wire only)'}"]
    by_hint: dict[str, list[str]] = {}
    for name in missing:
        by_hint.setdefault(install_hint(name), []).append(name)
    if by_hint:
        lines.append("not installed here (each needs an optional group of dependencies):")
        lines += [f"  {', '.join(names):<26} {hint}" for hint, names in by_hint.items()]
    return "\n".join(lines)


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
    """Build the `gammapilot` parser from every installed room's register()."""
    parser = _Parser(
        prog="gammapilot",
        description="Automated drop-in gamma probe scanning: simulate, learn, export, serve, "
        "roll out.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"gammapilot {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands = _Commands(sub)
    for room in ROOMS:
        try:
            if importlib.util.find_spec(f"gammapilot.{room}.cli") is None:
                continue
        except ModuleNotFoundError:  # the room itself is not installed here
            continue
        importlib.import_module(f"gammapilot.{room}.cli").register(commands)
    parser.epilog = _epilog(commands.missing)
    parser.missing_commands = commands.missing
    return parser


def _close_progress_bars() -> None:
    """Clear the progress bars an exception left open (the traceback keeps their loops alive).

    So the error line starts a line of its own instead of ending a bar's.
    """
    tqdm = sys.modules.get("tqdm")  # never imported here: the service image has no tqdm
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        bar.leave = False
        bar.close()


def _command_of(argv: list[str]) -> str | None:
    """Return the subcommand argv names (top-level options are flags without values)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    """Run the `gammapilot` command line; return the exit status."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command_of(argv)
    if command in parser.missing_commands:
        absent = ", ".join(parser.missing_commands[command])
        print(f"gammapilot {command}: not installed here: it needs the "
              f"'{','.join(COMMAND_EXTRAS[command])}' extra (missing: {absent}); "
              f"{install_hint(command)}", file=sys.stderr)
        return 1
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        from gammapilot.contract.paths import check_outputs

        check_outputs(args)  # before any work: a path that cannot be written writes nothing
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed stdout shows here, not at exit
        return code
    except BrokenPipeError as e:
        if not _stdout_closed():  # another pipe or a socket broke: an error like any other
            if os.environ.get("GAMMAPILOT_DEBUG"):
                raise
            return _fail(args.command, e)
        # The reader of stdout went away (`gammapilot spec | head -c 10`): end quietly, as a
        # command killed by SIGPIPE does. Exit 141 (128 + SIGPIPE), not 0: the output was cut
        # short, and a pipeline under `set -o pipefail` sees it as it sees `yes | head` or
        # `cat big | head`. stdout goes to devnull so that Python's own flush at exit does
        # not fail again on the closed pipe.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 141
    except KeyboardInterrupt:
        _close_progress_bars()
        print("gammapilot: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if os.environ.get("GAMMAPILOT_DEBUG"):
            raise
        return _fail(args.command, e)


def _stdout_closed() -> bool:
    """Tell whether nothing reads stdout any more.

    A pipe whose reader has gone reports an error condition to poll.
    """
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (AttributeError, OSError, ValueError):  # no poll here, or stdout has no fd
        return False


def _fail(command: str, e: Exception) -> int:
    """Say `e` in one line on stderr; return exit status 1.

    User-facing failures (bad input, missing file, unreachable service) are said as they are;
    anything else is a fault of ours, said so, also in one line (GAMMAPILOT_DEBUG=1 shows the
    traceback).
    """
    _close_progress_bars()
    text = " ".join(str(e).splitlines()) or type(e).__name__
    if isinstance(e, ModuleNotFoundError) and e.name:
        top = e.name.split(".")[0]
        groups = [g for g, mods in EXTRA_MODULES.items() if top in mods]
        hint = f"; pip install 'gammapilot[{groups[0]}]'" if groups else ""
        text = f"needs the module {top!r}, which is not installed here{hint}"
    elif not isinstance(e, ValueError | OSError | RuntimeError):
        text = (f"internal error: {type(e).__name__}: {text} (GAMMAPILOT_DEBUG=1 shows "
                "the traceback)")
    print(f"gammapilot {command}: error: {text}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
