"""The stop head refitted alone on DAgger's states (training/stop_refit.py, `dagger
--fine-tune stop`): only the stop head changes, the held-out BCE does not get worse, the run
loads, exports and serves like a training run; the soft label of stored DAgger states."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from gammapilot.dagger.loop import DaggerConfig, run_dagger
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.generate import generate
from gammapilot.training.checkpoint import CheckpointError, load_policy
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import read_split
from gammapilot.training.stop_refit import StopRefitConfig, fit_head, holdout_samples, refit_stop
from gammapilot.training.train import train

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A tiny policy with a stop head and one DAgger iteration whose whole-network fine-tune
    is replaced by the stop refit (4 collection episodes)."""
    tmp = tmp_path_factory.mktemp("stop_refit")
    data = tmp / "demos.h5"
    generate(GeneratorConfig(n_demos=5, scenes=(0,), image_height=32, image_width=32), data,
             workers=1, progress=False)
    cfg = preset("tiny")
    cfg.train.epochs = 1
    cfg.policy.history_length, cfg.policy.stop_head = 4, True
    cfg.policy.stop_label = "soft"
    train(data, tmp / "run", cfg, device="cpu", progress=False)
    dcfg = DaggerConfig(iterations=1, episodes=4, val_episodes=1, workers=1, fine_tune="stop")
    logs: list[str] = []
    state = run_dagger(data, tmp / "run", tmp / "out", dcfg, progress=False, log=logs.append)
    return {"tmp": tmp, "data": data, "state": state, "logs": logs}


def _weights(run):
    model, _ = load_policy(run)
    return model.state_dict()


def test_the_dagger_iteration_changes_only_the_stop_head(collected):
    it = collected["state"]["iterations"][1]
    before, after = _weights(collected["tmp"] / "run"), _weights(it["run"])
    assert before.keys() == after.keys()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("stop_head.") for k in changed)
    summary = json.loads((collected["tmp"] / "out" / "iter_1" / "train" / "stop_refit.json")
                         .read_text())
    # the kept head is the best held-out one, never worse than the trained head
    assert summary["hold_bce_after"][0] <= summary["hold_bce_before"][0] + 1e-9
    assert summary["holdout_samples"] > 0 and summary["train_samples"] > 0
    assert (collected["tmp"] / "out" / "iter_1" / "train" / "stop_refit.png").stat().st_size > 1000
    assert any("stop head 0: held-out BCE" in s for s in collected["logs"])
    assert it["score"]["episodes"] == 1


def test_the_refitted_run_exports_with_parity(collected, tmp_path):
    from gammapilot.export.onnx_export import export_checkpoint

    res = export_checkpoint(collected["state"]["iterations"][1]["run"], tmp_path / "p.onnx")
    assert res["delta_max_abs_diff"] < 1e-4 and res["done_max_abs_diff"] < 1e-4


def test_a_refit_into_a_run_directory_with_checkpoints_is_refused(collected):
    it = collected["state"]["iterations"][1]
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        refit_stop(collected["data"], collected["tmp"] / "run", it["run"], [it["data"]],
                   progress=False, log=lambda s: None)


def test_a_refit_without_added_states_names_the_problem(collected, tmp_path):
    with pytest.raises(ValueError, match="needs DAgger states"):
        refit_stop(collected["data"], collected["tmp"] / "run", tmp_path / "r", [],
                   progress=False, log=lambda s: None)


def test_stored_states_carry_the_plan_left_and_read_back_as_the_soft_label(collected):
    path = collected["state"]["iterations"][1]["data"]
    soft = read_split(path, "train", 10, (32, 32), done_label="soft", done_within_m=0.003)
    window = read_split(path, "train", 10, (32, 32))
    with h5py.File(path, "r") as f:
        left = np.concatenate([f[f"data/demo_{k}/left_m"][()] for k in range(4)])
        dones = np.concatenate([f[f"data/demo_{k}/dones"][()] for k in range(4)])
    np.testing.assert_allclose(soft.done.numpy(), 0.5 ** (left / 0.003), rtol=1e-6)
    assert np.isfinite(left).any() and (left >= 0).all()
    # above one half exactly where the 0/1 label says done
    np.testing.assert_array_equal(soft.done.numpy() > 0.5, dones.astype(bool))
    np.testing.assert_array_equal(window.done.numpy(), dones.astype(np.float32))


def test_fit_head_learns_a_separable_stop_and_keeps_the_best_pass():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2000, 6, generator=g)
    y = (x[:, 0] + 0.5 * x[:, 1] > 0.8).float()
    head = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    start = {k: v.clone() for k, v in head.state_dict().items()}
    fitted, rows = fit_head(head, x[:1500], y[:1500], x[1500:], y[1500:],
                            StopRefitConfig(epochs=200, patience=10, lr=1e-2))
    assert rows[0]["hold_bce"] > 0.5 > 0.2 > min(r["hold_bce"] for r in rows)
    with torch.no_grad():
        acc = ((fitted(x[1500:])[:, 0] > 0) == (y[1500:] > 0.5)).float().mean()
    assert acc > 0.95
    # the argument is untouched; the returned head is the best pass's
    assert all(torch.equal(start[k], v) for k, v in head.state_dict().items())
    best = min(rows[1:], key=lambda r: r["hold_bce"])
    with torch.no_grad():
        got = torch.nn.functional.binary_cross_entropy_with_logits(fitted(x[1500:])[:, 0],
                                                                   y[1500:])
    assert float(got) == pytest.approx(best["hold_bce"], rel=1e-5)


def test_fit_head_stops_once_the_held_out_bce_no_longer_falls():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(600, 6, generator=g)
    y = (torch.rand(600, generator=g) < 0.3).float()  # labels no input explains
    head = torch.nn.Sequential(torch.nn.Linear(6, 64), torch.nn.ReLU(), torch.nn.Linear(64, 1))
    fitted, rows = fit_head(head, x[:300], y[:300], x[300:], y[300:],
                            StopRefitConfig(epochs=500, patience=5, lr=3e-2, batch_size=32))
    assert len(rows) - 1 < 500  # it memorised the training half and stopped
    assert rows[-1]["train_bce"] < rows[0]["train_bce"]
    best = min(r["hold_bce"] for r in rows)
    assert all(r["hold_bce"] > best for r in rows[-5:])  # the last `patience` passes
    with torch.no_grad():
        got = torch.nn.functional.binary_cross_entropy_with_logits(fitted(x[300:])[:, 0],
                                                                   y[300:])
    assert float(got) == pytest.approx(best, rel=1e-5)


def test_holdout_takes_every_kth_added_demonstration():
    from types import SimpleNamespace

    data = SimpleNamespace(source=["expert", "dagger", "dagger", "expert", "dagger", "dagger"],
                           demos=list("abcdef"), demo=torch.tensor([0, 1, 1, 2, 3, 4, 5, 5]))
    held = holdout_samples(data, 2)
    # added demonstrations 1, 2, 4, 5 -> every 2nd: 2 and 5
    assert held.tolist() == [False, False, False, True, False, False, True, True]
    # fewer than k added: the last one
    assert holdout_samples(data, 5).tolist() == [False] * 6 + [True, True]
    one = SimpleNamespace(source=["expert", "dagger"], demos=["a", "b"],
                          demo=torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="1 added demonstrations"):
        holdout_samples(one, 5)


def test_bad_refit_settings_name_the_setting():
    with pytest.raises(ValueError, match="holdout_every"):
        StopRefitConfig(holdout_every=1)
    with pytest.raises(ValueError, match="patience"):
        StopRefitConfig(patience=0)
    with pytest.raises(ValueError, match="fine_tune"):
        DaggerConfig(fine_tune="decoder")
