"""Several separately trained runs exported as one ensemble (`gammapilot export RUN RUN`): the
graph predicts the mean of the members' deltas and done probabilities, the card names each
member, and runs that are not the same network, or were trained on other data, are refused by
name."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gammapilot.export.onnx_export import export_checkpoint, ort_session
from gammapilot.training.checkpoint import CheckpointError, load_policy
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import read_wire_samples
from gammapilot.training.ensemble import ensemble_of
from gammapilot.training.train import train


def _cfg(**policy):
    cfg = preset("tiny")
    cfg.train.epochs = 1
    cfg.policy.input_height = cfg.policy.input_width = 16
    cfg.policy.stop_head = True
    for k, v in policy.items():
        setattr(cfg.policy, k, v)
    return cfg


@pytest.fixture(scope="module")
def runs(learn_h5, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ensemble")
    a, b = tmp / "a", tmp / "b"
    train(learn_h5, a, _cfg(), device="cpu", progress=False)
    cfg = _cfg(stop_within_m=0.006, stop_label="soft")  # a loss-only difference
    cfg.train.seed = 7
    train(learn_h5, b, cfg, device="cpu", progress=False)
    return tmp, a, b


def test_the_exported_ensemble_is_the_mean_of_its_members(runs, learn_h5):
    tmp, a, b = runs
    summary = export_checkpoint([a, b], tmp / "ens.onnx", learn_h5)
    assert summary["delta_max_abs_diff"] <= 1e-4
    obs = read_wire_samples(learn_h5, "test", 6, seed=3)
    feed = {k: obs[k] for k in ("rgb", "depth", "mask", "pose")}
    delta, _, done = ort_session(tmp / "ens.onnx").run(None, feed)
    outs = []
    for run in (a, b):
        export_checkpoint(run, tmp / f"{run.name}.onnx", learn_h5)
        outs.append(ort_session(tmp / f"{run.name}.onnx").run(None, feed))
    np.testing.assert_allclose(delta, (outs[0][0] + outs[1][0]) / 2, atol=1e-6)
    np.testing.assert_allclose(done, (outs[0][2] + outs[1][2]) / 2, atol=1e-5)
    assert np.abs(outs[0][0] - outs[1][0]).max() > 1e-4  # the members do differ
    meta = ort_session(tmp / "ens.onnx").get_modelmeta().custom_metadata_map
    members = json.loads(meta["gammapilot.members"])
    assert [m["checkpoint"] for m in members] == ["a", "b"]  # run names, no machine paths
    assert [m["stop_within_m"] for m in members] == [0.003, 0.006]
    assert json.loads(meta["gammapilot.config"])["policy"]["ensemble_size"] == 2
    single = ort_session(tmp / "a.onnx").get_modelmeta().custom_metadata_map
    assert meta["gammapilot.model_version"] != single["gammapilot.model_version"]


def test_runs_that_are_not_the_same_network_are_refused_by_name(runs, learn_h5, tmp_path):
    _, a, _ = runs
    other = tmp_path / "wide"
    blocks = preset("tiny").policy.decoder_blocks + 1
    train(learn_h5, other, _cfg(decoder_blocks=blocks), device="cpu", progress=False)
    with pytest.raises(CheckpointError, match=r"policy\.decoder_blocks"):
        ensemble_of([a, other])
    with pytest.raises(CheckpointError, match="at least 2 runs"):
        ensemble_of([a])
    model, _ = load_policy(a)
    ens, state = ensemble_of([a, a])
    torch.testing.assert_close(ens.members[0].state_dict(), model.state_dict())
    assert state["config"]["policy"]["ensemble_size"] == 2
