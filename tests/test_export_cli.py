"""`gammapilot export` from the command line."""

from __future__ import annotations

import json

import gammapilot
from training.configuration_gamma import preset
from training.train import train


def test_export_writes_a_parity_checked_onnx_file(small_h5, tmp_path, capsys):
    cfg = preset("tiny")
    cfg.train.epochs = 1
    train(small_h5, tmp_path / "run", cfg, device="cpu", progress=False)
    out = tmp_path / "p.onnx"
    assert (
        gammapilot.main(["export", str(tmp_path / "run"), "--out", str(out), "--samples", "4"]) == 0
    )
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out.is_file() and res["opset"] >= 18
    assert res["delta_max_abs_diff"] <= 1e-4
    assert "test split" in res["parity_samples"]


def test_export_of_a_missing_checkpoint_fails_cleanly(tmp_path, capsys):
    assert (
        gammapilot.main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "p.onnx")])
        == 1
    )
    assert "not a checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "p.onnx").exists()
