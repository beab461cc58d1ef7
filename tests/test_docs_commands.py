"""Every `gammapilot` command in README.md and docs/ parses as written (the flags exist and take
the values shown), and the files the documented pipeline reads are ones a documented command
(or a default) writes. Running them all takes hours at the documented sizes; parsing them does
not.

docs/results/ holds records of measurements, not how-to: their commands are the recipe at the
commit each record names and are neither parsed nor run here. What is checked of them is their
form (question, commit, config, commands, results, conclusion), that the index lists each one,
and that every link from the manual to a record resolves."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

import gammapilot

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]  # docs/results/ apart
RESULTS = ROOT / "docs" / "results"
RECORDS = sorted(p for p in RESULTS.glob("*.md") if p.name != "README.md")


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
        if words[0] == "pipeline":  # its folder holds the dataset and the model
            written |= {f"{args.out}/demos.h5", f"{args.out}/model.onnx"}
        if words[0] == "serve":
            assert args.model in written, f"{doc}: serves {args.model}, which nothing writes"
        if words[0] == "train" and doc in ("training.md", "README.md"):
            assert args.data in written, f"{doc}: trains on {args.data}, which nothing writes"


def test_every_record_is_named_by_date_complete_and_indexed():
    index = (RESULTS / "README.md").read_text()
    assert len(RECORDS) > 10
    for record in RECORDS:
        assert re.fullmatch(r"\d{4}-\d{2}-[a-z0-9-]+\.md", record.name), record.name
        text = record.read_text()
        for part in ("**Question:**", "**Commit:**", "**Config:**", "## Commands", "## Results",
                     "## Conclusion"):
            assert part in text, f"{record.name}: no {part}"
        assert re.search(r"`[0-9a-f]{7,40}`", text.split("## Commands")[0]), (
            f"{record.name}: its commit is not named")
        assert f"]({record.name})" in index, f"docs/results/README.md does not list {record.name}"


def test_every_link_to_a_doc_or_record_resolves():
    for doc in [*DOCS, *RECORDS, RESULTS / "README.md"]:
        for target in re.findall(r"\]\(([^)#\s]+\.md)(?:#[^)]*)?\)", doc.read_text()):
            if "://" in target:
                continue
            assert (doc.parent / target).resolve().is_file(), f"{doc.name}: {target}"
