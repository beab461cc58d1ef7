"""Open-loop evaluation: the paper's metrics, the baselines, the report files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gammapilot.training.configuration_gamma import preset
from gammapilot.training.evaluate import PAPER, evaluate, open_loop_metrics
from gammapilot.training.train import train


def test_metrics_on_known_errors():
    pose = np.tile([0, 0, 0.1, 1.0, 0, 0, 0], (4, 1))
    true = np.zeros((4, 7))
    pred = np.zeros((4, 7))
    pred[:, 0] = [0.01, -0.01, 0.03, -0.03]  # x errors of 1 and 3 cm
    m = open_loop_metrics(pose, pred, true)
    assert m["rmse_x_cm"] == pytest.approx(np.sqrt(5.0))
    assert m["rmse_y_cm"] == 0 and m["rmse_z_cm"] == 0
    assert m["dist_mean_cm"] == pytest.approx(2.0) and m["dist_sd_cm"] == pytest.approx(1.0)
    # a rotation delta that turns q_t = identity by 20 degrees about z
    half = np.radians(10.0)
    pred2 = np.zeros((4, 7))
    pred2[:, 3:] = np.array([np.cos(half), 0, 0, np.sin(half)]) - pose[0, 3:]
    m2 = open_loop_metrics(pose, pred2, true)
    assert m2["angle_mean_deg"] == pytest.approx(20.0) and m2["angle_sd_deg"] == pytest.approx(0)


def test_evaluate_writes_the_table_with_paper_and_baselines(small_h5, tmp_path):
    cfg = preset("tiny")
    cfg.train.epochs = 1
    train(small_h5, tmp_path / "run", cfg, device="cpu", progress=False)
    res = evaluate(tmp_path / "run", small_h5, tmp_path / "eval", progress=False)
    on_disk = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert on_disk["samples"] == 4 * 20 and on_disk["split"] == "test"
    assert on_disk["paper"] == PAPER
    # predicting zero misses by exactly |dp|: the baseline equals the labels' mean |dp|
    assert res["zero"]["dist_mean_cm"] == pytest.approx(res["label_mean_abs_dp_cm"], rel=1e-9)
    assert res["zero"]["angle_mean_deg"] > 0
    md = (tmp_path / "eval" / "eval.md").read_text()
    assert "| distance error [cm] |" in md and "1.69 ± 1.38" in md and "14.30 ± 9.80" in md
    # the ratio to zero action comes first, the paper's column last with why it differs
    first = md.splitlines()[2]
    assert first.startswith("**Mean distance error relative to the zero-action baseline: ")
    assert f"{100 * res['dist_ratio_to_zero']:.1f} %" in first
    assert "| metric | this model | zero action | training-mean delta | paper |" in md
    assert "The paper's column is on another scale" in md
    assert (tmp_path / "eval" / "trajectories.png").read_bytes()[:4] == b"\x89PNG"
