"""The gammapilot command: subcommands that exist, and the contract's own tools."""

import json
import subprocess
import sys

import pytest

import gammapilot
from gammapilot.contract.wire import decode_request


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "gammapilot", *args], capture_output=True, text=True, timeout=60
    )


def test_help_lists_the_contract_commands():
    out = run("--help")
    assert out.returncode == 0
    assert "spec" in out.stdout and "wire" in out.stdout


def test_no_command_prints_help_and_fails():
    assert gammapilot.main([]) == 2


def test_spec_prints_json_with_the_requested_size(capsys):
    assert gammapilot.main(["spec", "--height", "64", "--width", "80", "--horizon", "5"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert (d["height"], d["width"], d["action_horizon"]) == (64, 80, 5)


def test_wire_example_then_check(tmp_path, capsys):
    assert gammapilot.main(["wire", "example", "--out-dir", str(tmp_path), "--batch", "2"]) == 0
    req = decode_request((tmp_path / "request.safetensors").read_bytes())
    assert req.batch_size == 2
    capsys.readouterr()
    assert gammapilot.main(["wire", "check", str(tmp_path / "response.safetensors")]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "response"
    assert gammapilot.main(["wire", "check", str(tmp_path / "error.json")]) == 0
    assert json.loads(capsys.readouterr().out)["code"] == "bad_shape"


def test_wire_example_with_history_is_protocol_2_with_done(tmp_path, capsys):
    args = ["wire", "example", "--out-dir", str(tmp_path), "--batch", "2", "--history", "4"]
    assert gammapilot.main(args) == 0
    req = decode_request((tmp_path / "request.safetensors").read_bytes())
    assert req.protocol == "2" and req.obs["history"].shape == (2, 4, 7)
    capsys.readouterr()
    assert gammapilot.main(["wire", "check", str(tmp_path / "request.safetensors")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == "2" and out["tensors"]["history"] == "float32[2, 4, 7]"
    assert gammapilot.main(["wire", "check", str(tmp_path / "response.safetensors")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == "2" and out["done"] == [0.25, 0.25]


def test_wire_example_in_protocol_1(tmp_path, capsys):
    assert gammapilot.main(["wire", "example", "--out-dir", str(tmp_path), "--protocol", "1"]) == 0
    assert decode_request((tmp_path / "request.safetensors").read_bytes()).protocol == "1"
    capsys.readouterr()
    assert gammapilot.main(["wire", "check", str(tmp_path / "response.safetensors")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == "1" and out["done"] is None


def test_spec_with_memory_and_stop(capsys):
    assert gammapilot.main(["spec", "--history", "4", "--stride", "5", "--stop"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert (d["history_length"], d["history_stride"], d["stop_output"]) == (4, 5, True)
    assert d["observation"]["history"]["shape"] == ["B", 4, 7]


def test_wire_check_reports_a_broken_file_and_exits_non_zero(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}......")
    out = run("wire", "check", str(bad))
    assert out.returncode == 1
    assert "malformed" in out.stderr


def test_missing_file_is_one_clear_line():
    out = run("wire", "check", "/nonexistent/x.safetensors")
    assert out.returncode == 1
    assert out.stderr.strip().count("\n") == 0
    assert "x.safetensors: message file not found" in out.stderr


@pytest.mark.parametrize("bad", [
    ["spec", "--height", "0"],
    ["wire", "example", "--batch", "0"],
    ["wire", "example", "--history", "4", "--protocol", "1"],
])
def test_bad_arguments_fail_with_one_line(bad):
    out = run(*bad)
    assert out.returncode == 1 and out.stderr.startswith("gammapilot ")


def test_atomic_writes_get_the_mode_of_a_plain_open(tmp_path):
    import os

    from gammapilot.common.atomic import atomic_write_text

    atomic_write_text(tmp_path / "a.json", "{}")
    plain = tmp_path / "b.json"
    plain.write_text("{}")
    assert os.stat(tmp_path / "a.json").st_mode == os.stat(plain).st_mode


def _parsers(parser):
    """`parser` and every (sub)command parser below it."""
    import argparse

    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def test_every_output_a_command_writes_shows_its_default_in_help():
    from gammapilot.contract.paths import _OUTPUTS

    checked = []
    for parser in _parsers(gammapilot.build_parser()):
        outputs = parser.get_default(_OUTPUTS) or {}
        for action in parser._actions:
            if action.dest in outputs and action.default is not None:
                assert action.default in parser.format_help(), (parser.prog, action.dest)
                checked.append(f"{parser.prog} --{action.dest}")
    assert "gammapilot export --out" in checked and len(checked) >= 8, checked
