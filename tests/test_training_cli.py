"""`gammapilot train` / `gammapilot evaluate` from the command line."""

from __future__ import annotations

import json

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


def test_bad_input_ends_in_one_line_and_exit_1(tmp_path, capsys):
    assert gammapilot.main(["train", str(tmp_path / "none.h5"), "--config", "tiny"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset file not found" in err[0]
    assert gammapilot.main(["evaluate", str(tmp_path)]) == 1
    assert "not a checkpoint" in capsys.readouterr().err
