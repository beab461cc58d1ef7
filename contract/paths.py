"""The files and folders a command reads and writes, checked before it starts any work.

Every command that writes declares its output flags with `declare_outputs` when it builds its
parser; `gammapilot` checks them (`check_outputs`) before it calls the command, so a path that
cannot be written (an existing folder where a file goes, a file where a folder goes, a parent
that is a file or not writable) is refused in one line naming the flag and the path, and
nothing is written. `input_file` is the same for a file a command reads.

Standard library only: the cli modules use it while they build their parsers.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

_OUTPUTS = "_output_paths"  # the parser default that holds a command's declared outputs


def declare_outputs(parser: argparse.ArgumentParser, files: tuple[str, ...] = (),
                    folders: tuple[str, ...] = ()) -> None:
    """Name the options whose values this command writes, by dest (e.g. "out", "cache_dir").

    `files` are written as one file each, `folders` are folders the command writes into.
    """
    parser.set_defaults(**{_OUTPUTS: {**dict.fromkeys(files, "file"),
                                      **dict.fromkeys(folders, "folder")}})


def check_outputs(args: argparse.Namespace) -> None:
    """Refuse any declared output of `args` that cannot be written.

    Raises ValueError naming the flag and the path; an option left at None is not checked.
    """
    for dest, kind in getattr(args, _OUTPUTS, {}).items():
        value = getattr(args, dest, None)
        if value is None:
            continue
        flag = "--" + dest.replace("_", "-")
        if kind == "file":
            check_output_file(value, flag)
        else:
            check_output_folder(value, flag)


def check_output_file(path: str | os.PathLike[str], flag: str) -> None:
    """Check that `path` can be written as a file, else raise ValueError naming `flag`.

    It must not be a folder, and its nearest existing parent must be a writable folder (missing
    folders between are made when the file is written).
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {path}: is a folder; give the file to write")
    _check_parent(p.parent, flag, path)


def check_output_folder(path: str | os.PathLike[str], flag: str) -> None:
    """`path` can be written into as a folder: it is one (writable) or can be made."""
    p = Path(path)
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise ValueError(f"{flag} {path}: the folder is not writable")
        return
    if p.exists() or p.is_symlink():
        raise ValueError(f"{flag} {path}: is a file, not a folder")
    _check_parent(p.parent, flag, path)


def _check_parent(parent: Path, flag: str, path: str | os.PathLike[str]) -> None:
    existing = parent
    while not existing.exists():  # '.' and '/' exist, so this ends
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{flag} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: {existing} is not writable")


def input_file(path: str | os.PathLike[str], what: str, flag: str | None = None) -> Path:
    """Return `path` as a Path when it is a file to read.

    Else raise ValueError naming the flag (when given) and the path: "<flag> <path>: <what> not
    found", or that it is a folder.
    """
    p = Path(path).expanduser()
    where = f"{flag} {path}" if flag else f"{path}"
    if p.is_dir():
        raise ValueError(f"{where}: is a folder, not a {what}")
    if not p.is_file():
        raise ValueError(f"{where}: {what} not found")
    return p
