"""Checkpoints: safetensors + JSON only, optimiser state round-trips, pointers resolve."""

from __future__ import annotations

import json

import pytest
import torch

from training.checkpoint import (
    CheckpointError,
    load_policy,
    optimizer_from_flat,
    optimizer_to_flat,
    resolve,
)
from training.configuration_gamma import preset
from training.train import train


def test_optimizer_state_round_trips_through_flat_tensors():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2)
    for _ in range(3):
        opt.zero_grad()
        net(torch.randn(4, 3)).sum().backward()
        opt.step()
    tensors, groups = optimizer_to_flat(opt)
    assert set(tensors) == {
        f"state.{i}.{k}" for i in (0, 1) for k in ("step", "exp_avg", "exp_avg_sq")
    }
    json.dumps(groups)  # JSON-able
    opt2 = torch.optim.AdamW(net.parameters(), lr=5.0)
    optimizer_from_flat(opt2, tensors, groups)
    assert opt2.param_groups[0]["lr"] == 1e-2
    torch.testing.assert_close(
        opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"]
    )


def test_checkpoint_holds_no_pickle_and_reloads_the_same_model(small_h5, tmp_path):
    cfg = preset("tiny")
    cfg.train.epochs = 1
    train(small_h5, tmp_path / "run", cfg, device="cpu", progress=False)
    ck = resolve(tmp_path / "run")
    assert sorted(p.name for p in ck.iterdir()) == [
        "model.safetensors",
        "optimizer.safetensors",
        "state.json",
    ]
    model, state = load_policy(ck)
    assert state["epoch"] == 1 and state["config"]["name"] == "tiny"
    assert state["normalization"]["action_std"] == pytest.approx(model.action_std.tolist())
    assert resolve(tmp_path / "run", "last") == ck
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        resolve(tmp_path)
