"""Checkpoints: safetensors + JSON only, optimiser state round-trips, pointers resolve."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from gammapilot.training.checkpoint import (
    CheckpointError,
    load_policy,
    optimizer_from_flat,
    optimizer_to_flat,
    resolve,
)
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.train import train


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


# A run directory's checkpoint written by the code at commit ef3b535 (before GammaEnsemble and
# the removal of the context window, mirroring and feature dropout): an ensemble of two tiny
# networks with probe and xyz channels, scan memory and a stop head, trained one epoch on the
# small synthetic file; its config still lists the removed options (off). expected.json holds
# what that code predicted on `fixture_inputs()` and its eval-mode loss on them.
OLD_ENSEMBLE = Path(__file__).parent / "data" / "ensemble_checkpoint_ef3b535"


def fixture_inputs() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    scale = torch.tensor([255, 255, 255, 0.3, 1.0])[None, :, None, None]
    image = torch.rand(3, 5, 16, 16, generator=g) * scale
    q = torch.tensor([[1.0, 0.05, -0.02, 0.01]]).repeat(3, 1)
    q = torch.nn.functional.normalize(q + 0.02 * torch.randn(3, 4, generator=g))
    xyz = torch.tensor([[0.0, 0.0, 0.57]]).repeat(3, 1) + 0.02 * torch.randn(3, 3, generator=g)
    pose = torch.cat([xyz, q], 1)
    history = pose[:, None].repeat(1, 2, 1).clone()
    history[:, :, :3] += 0.01 * torch.randn(3, 2, 3, generator=g)
    return {"image": image, "pose": pose, "history": history,
            "action": torch.zeros(3, 7) + 0.001, "done": torch.tensor([0.0, 1.0, 0.0])}


def test_a_checkpoint_written_before_the_ensemble_wrapper_loads_strictly_and_predicts_the_same():
    model, state = load_policy(OLD_ENSEMBLE)  # load_state_dict(strict=True) inside
    stored = load_file(str(OLD_ENSEMBLE / "model.safetensors"))
    assert set(model.state_dict()) == set(stored)
    top = sorted(k for k in stored if not k.startswith("members."))
    assert top == sorted(["image_mean", "image_std", "pose_mean", "pose_std", "action_mean",
                          "action_std", "probe.K_net"])
    assert {k.split(".")[1] for k in stored if k.startswith("members.")} == {"0", "1"}
    assert state["config"]["policy"]["context_crop_m"] == 0.0  # an old config, removed keys
    want = json.loads((OLD_ENSEMBLE / "expected.json").read_text())
    b = fixture_inputs()
    with torch.no_grad():
        delta, std, done = model.predict_all(b["image"], b["pose"], b["history"])
        loss, logs = model(b)
    for name, got in (("delta", delta), ("std", std), ("done", done)):
        torch.testing.assert_close(got, torch.tensor(want[name]), rtol=1e-5, atol=1e-8,
                                   msg=name)
    assert float(loss) == pytest.approx(want["loss"], rel=1e-5)
    for k, v in want["logs"].items():
        assert logs[k] == pytest.approx(v, rel=1e-5), k
