"""Every `gammapilot` command in README.md and docs/ parses as written (the flags exist and take
the values shown), and the files the documented pipeline reads are ones a documented command
(or a default) writes. Running them all takes hours at the documented sizes; parsing them does
not."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

import gammapilot

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def documented_commands() -> list[tuple[str, str]]:
    """(file name, command) for each `gammapilot ...` line of the fenced sh blocks, with
    continuation lines joined and comments and a trailing & dropped."""
    out = []
    for doc in DOCS:
        for block in re.findall(r"```(?:sh|bash)\n(.*?)```", doc.read_text(), flags=re.S):
            for line in block.replace("\\\n", " ").splitlines():
                words = shlex.split(line, comments=True)
                if words[-1:] == ["&"]:
                    words = words[:-1]
                if words[:1] == ["gammapilot"]:
                    out.append((doc.name, shlex.join(words[1:])))
    return out


COMMANDS = documented_commands()


def test_the_docs_hold_commands():
    assert len(COMMANDS) > 20


@pytest.mark.parametrize(("doc", "command"), COMMANDS, ids=[f"{d}: {c}" for d, c in COMMANDS])
def test_a_documented_command_parses(doc, command, capsys):
    try:
        args = gammapilot.build_parser().parse_args(shlex.split(command))
    except SystemExit:
        pytest.fail(f"{doc}: `gammapilot {command}` does not parse: {capsys.readouterr().err}")
    assert getattr(args, "func", None) is not None


def test_what_the_docs_serve_and_train_on_is_what_the_docs_write():
    """The chain: a model the docs serve and a dataset they train on is written by a command
    before it (or by a command's default, or by `make demo`)."""
    parser = gammapilot.build_parser()
    written = {parser.parse_args(["generate"]).out, parser.parse_args(["export", "run"]).out,
               "runs/demo/policy.onnx"}  # `make demo`'s (README)
    for doc, command in COMMANDS:
        words = shlex.split(command)
        args = parser.parse_args(words)
        written.add(getattr(args, "out", None))
        if words[0] == "serve":
            assert args.model in written, f"{doc}: serves {args.model}, which nothing writes"
        if words[0] == "train" and doc in ("training.md", "README.md"):
            assert args.data in written, f"{doc}: trains on {args.data}, which nothing writes"
