"""`gammapilot train` / `gammapilot evaluate` from the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import gammapilot


def test_train_then_evaluate_from_the_command_line(small_h5, tmp_path, capsys):
    run = tmp_path / "run"
    rc = gammapilot.main(
        [
            "train",
            str(small_h5),
            "--config",
            "tiny",
            "--epochs",
            "1",
            "--out",
            str(run),
            "--quiet",
            "--no-augment",
            "--horizon",
            "5",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["epoch"] == 1 and out["run_dir"] == str(run)
    state = json.loads((run / "checkpoints/epoch_0001/state.json").read_text())
    assert state["config"]["policy"]["action_horizon"] == 5
    assert state["config"]["train"]["augment"]["enabled"] is False
    assert gammapilot.main(["evaluate", str(run), "--quiet", "--device", "cpu"]) == 0
    assert "| distance error [cm] |" in capsys.readouterr().out
    assert json.loads((run / "eval/eval.json").read_text())["action_horizon"] == 5


def test_train_on_some_scenes_records_them_and_resume_keeps_them(small_h5, tmp_path, capsys):
    run = tmp_path / "run"
    common = ["train", str(small_h5), "--config", "tiny", "--epochs", "1", "--out", str(run),
              "--quiet"]
    assert gammapilot.main([*common, "--exclude-scenes", "synthetic_0,synthetic_6"]) == 0
    state = json.loads((run / "checkpoints/epoch_0001/state.json").read_text())
    kept = [f"synthetic_{i}" for i in range(1, 12) if i != 6]
    assert state["dataset"]["scenes"] == kept and state["dataset"]["train_demos"] == 5
    capsys.readouterr()
    assert gammapilot.main([*common, "--resume"]) == 1  # without the filter
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "was trained on scenes" in err[0]
    assert gammapilot.main([*common, "--scenes", "tissue_4", "--out", str(tmp_path / "b")]) == 1
    assert "'tissue_4' is not in" in capsys.readouterr().err


def test_bad_input_ends_in_one_line_and_exit_1(tmp_path, capsys):
    assert gammapilot.main(["train", str(tmp_path / "none.h5"), "--config", "tiny"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset file not found" in err[0]
    assert gammapilot.main(["evaluate", str(tmp_path)]) == 1
    assert "not a checkpoint" in capsys.readouterr().err


@pytest.mark.slow
def test_under_torchrun_only_rank_0_prints_the_summary(small_h5, tmp_path):
    """Two gloo ranks on the CPU: one summary line and one epoch line on stdout, from a run
    that used both ranks."""
    run = tmp_path / "run"
    proc = subprocess.run(
        [str(Path(sys.executable).parent / "torchrun"), "--standalone", "--nproc-per-node", "2",
         "-m", "gammapilot", "train", str(small_h5), "--config", "tiny", "--epochs", "1",
         "--threads", "1", "--device", "cpu", "--out", str(run)],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
        env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    (summary,) = [json.loads(s) for s in lines if s.startswith("{")]
    assert summary["run_dir"] == str(run) and summary["epoch"] == 1
    assert len([s for s in lines if s.startswith("epoch 1:")]) == 1, proc.stdout  # rank 0's
    state = json.loads((run / "checkpoints/epoch_0001/state.json").read_text())
    assert state["world_size"] == 2
