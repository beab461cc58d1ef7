"""The training loop: learns, checkpoints each epoch, resumes exactly, runs under torchrun."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from gammapilot.training.checkpoint import CheckpointError, load_policy
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import read_split
from gammapilot.training.evaluate import evaluate_model
from gammapilot.training.train import lr_factor, train

ROOT = Path(__file__).resolve().parents[1]


def tiny(epochs: int):
    cfg = preset("tiny")
    cfg.train.epochs = epochs
    return cfg


def test_tiny_config_beats_the_trivial_baselines(learn_h5, tmp_path):
    summary = train(learn_h5, tmp_path / "run", tiny(8), device="cpu", progress=False)
    assert summary["epoch"] == 8
    model, _ = load_policy(tmp_path / "run")
    test = read_split(learn_h5, "test", 10, (32, 32))
    res = evaluate_model(model, test)
    zero, mean = res["zero"]["dist_mean_cm"], res["train_mean"]["dist_mean_cm"]
    got = res["model"]["dist_mean_cm"]
    assert got <= 0.6 * zero and got <= 0.6 * mean, res
    assert res["model"]["angle_mean_deg"] < 0.6 * res["zero"]["angle_mean_deg"], res


# One epoch on small_h5 from seed 0, as the code at commit ef3b535 (before the Trainer, the
# ensemble wrapper and the removal of unused options) logged it on this project's machine; the
# tolerance leaves room for another CPU's summation order only (an AMD EPYC of the same machine
# kind gives the tiny and ensemble rows within 3e-5 and 6e-5 of another CPU's; rounding alone,
# the separable history map, moved memory + stop by 1.1e-4).
BEFORE_REFACTOR = {
    "tiny": {"train_loss": 0.283028773466746, "val_loss": 0.40409860014915466,
             "val_dist_cm": 2.1933750808238983},
    "ensemble of 2": {"train_loss": 0.2821519399682681, "val_loss": 0.3959133177995682,
                      "val_dist_cm": 2.2122380137443542},
    # re-recorded when the history map became separable (the same Gaussians, float rounding
    # of exp(a) * exp(b) against exp(a + b): train_loss 0.569391 before), and again when the
    # training step took channels-last convolution weights (oneDNN's other summation order:
    # val_dist_cm 2.188513 before, the tiny and ensemble rows moved by less than 1e-5)
    "memory + stop": {"train_loss": 0.5693908770879109, "val_loss": 0.6617118120193481,
                      "val_dist_cm": 2.189061939716339, "val_stop_bce": 0.5497843027114868,
                      "val_done_acc": 0.95},
}


@pytest.mark.parametrize("variant", list(BEFORE_REFACTOR))
def test_one_epoch_logs_the_same_figures_as_before_the_refactor(small_h5, tmp_path, variant):
    cfg = tiny(1)
    if variant == "ensemble of 2":
        cfg.policy.ensemble_size = 2
    if variant == "memory + stop":
        cfg.policy.history_length, cfg.policy.history_stride = 4, 2
        cfg.policy.stop_head = True
    train(small_h5, tmp_path / "run", cfg, device="cpu", progress=False)
    (row,) = [json.loads(x) for x in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    for k, v in BEFORE_REFACTOR[variant].items():
        assert row[k] == pytest.approx(v, rel=2e-4), (k, row[k])


def test_each_epoch_is_logged_and_checkpointed_and_best_is_kept(small_h5, tmp_path):
    run = tmp_path / "run"
    train(small_h5, run, tiny(3), device="cpu", progress=False)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert all(r["val_loss"] > 0 and r["epoch_time_s"] > 0 for r in rows)
    best = json.loads((run / "checkpoints" / "best.json").read_text())
    assert best["epoch"] == min(rows, key=lambda r: r["val_loss"])["epoch"]
    assert json.loads((run / "checkpoints" / "last.json").read_text())["epoch"] == 3
    kept = sorted(p.name for p in (run / "checkpoints").glob("epoch_*"))
    assert kept == sorted({f"epoch_{best['epoch']:04d}", "epoch_0003"})
    assert (run / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(CheckpointError, match="--resume"):
        train(small_h5, run, tiny(3), device="cpu", progress=False)


def test_validate_every_skips_validation_but_not_the_weights_or_the_last_epoch(small_h5,
                                                                              tmp_path):
    every = tiny(3)
    every.train.validate_every = 2
    assert preset("tiny").sha256() == tiny(3).sha256() != every.sha256()
    assert "validate_every" not in json.dumps(tiny(3).to_dict())  # old configs keep their hash
    train(small_h5, tmp_path / "all", tiny(3), device="cpu", progress=False)
    train(small_h5, tmp_path / "every", every, device="cpu", progress=False)
    rows = [json.loads(x) for x in (tmp_path / "every/metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows if "val_loss" in r] == [2, 3]  # every 2nd, and the last
    assert "val_dist_cm" not in rows[0] and rows[0]["train_loss"] > 0
    best = json.loads((tmp_path / "every/checkpoints/best.json").read_text())
    assert best["epoch"] == min(rows[1:], key=lambda r: r["val_loss"])["epoch"]
    a = load_file(str(tmp_path / "all/checkpoints/epoch_0003/model.safetensors"))
    b = load_file(str(tmp_path / "every/checkpoints/epoch_0003/model.safetensors"))
    for k in a:  # validating does not touch the training: the same weights bit for bit
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    # a run stopped early validates its last epoch, so it keeps a best checkpoint
    train(small_h5, tmp_path / "stopped", every, device="cpu", progress=False, stop_after_epoch=1)
    assert json.loads((tmp_path / "stopped/checkpoints/best.json").read_text())["epoch"] == 1
    with pytest.raises(ValueError, match="validate_every"):
        type(every.train)(validate_every=0)


def test_resume_refuses_another_dataset_naming_both(small_h5, learn_h5, tmp_path):
    run = tmp_path / "run"
    train(small_h5, run, tiny(2), device="cpu", progress=False, stop_after_epoch=1)
    with pytest.raises(CheckpointError) as e:
        train(learn_h5, run, tiny(2), device="cpu", progress=False, resume=True)
    assert f"trained on {small_h5} (sha256" in str(e.value)
    assert f"not on {learn_h5} (sha256" in str(e.value)
    assert json.loads((run / "checkpoints/last.json").read_text())["epoch"] == 1


def test_resume_continues_exactly_as_an_uninterrupted_run(small_h5, tmp_path):
    train(small_h5, tmp_path / "straight", tiny(3), device="cpu", progress=False)
    train(small_h5, tmp_path / "split", tiny(3), device="cpu", progress=False, stop_after_epoch=1)
    assert json.loads((tmp_path / "split/checkpoints/last.json").read_text())["epoch"] == 1
    train(small_h5, tmp_path / "split", tiny(3), device="cpu", progress=False, resume=True)
    a = load_file(str(tmp_path / "straight/checkpoints/epoch_0003/model.safetensors"))
    b = load_file(str(tmp_path / "split/checkpoints/epoch_0003/model.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    ra = (tmp_path / "straight/metrics.jsonl").read_text().splitlines()
    rb = (tmp_path / "split/metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["train_loss"] for x in ra] == [json.loads(x)["train_loss"] for x in rb]
    with pytest.raises(CheckpointError, match="another config"):
        train(small_h5, tmp_path / "split", tiny(4), device="cpu", progress=False, resume=True)


def test_a_run_written_before_options_were_removed_still_resumes(small_h5, tmp_path):
    """An older run's state.json lists the removed options (off) and a config_sha256 that
    hashed them too: --resume compares this version's reading of the stored config."""
    run = tmp_path / "run"
    train(small_h5, run, tiny(2), device="cpu", progress=False, stop_after_epoch=1)

    def make_old(epoch: int, **on) -> None:
        path = run / f"checkpoints/epoch_{epoch:04d}/state.json"
        state = json.loads(path.read_text())
        state["config"]["policy"].update(
            {"context_crop_m": 0.0, "context_size": 32, "context_inputs": ["mask"],
             "context_channels": 32, "mirror_augment": False, "feature_dropout": 0.0, **on})
        old_json = json.dumps(state["config"], sort_keys=True)
        state["config_sha256"] = hashlib.sha256(old_json.encode()).hexdigest()
        path.write_text(json.dumps(state))

    make_old(1)
    assert train(small_h5, run, tiny(2), device="cpu", progress=False, resume=True)["epoch"] == 2
    make_old(2, mirror_augment=True)
    with pytest.raises(CheckpointError, match="mirror_augment = True was removed"):
        train(small_h5, run, tiny(2), device="cpu", progress=False, resume=True)


def test_a_run_with_an_ema_and_crop_jitter_also_resumes_exactly(small_h5, tmp_path):
    def cfg():
        c = tiny(3)
        c.train.ema_decay = 0.9
        c.train.select_by = "val_dist_cm"
        c.policy.probe_channels = True
        c.policy.probe_crop_m = 0.5
        c.train.augment.crop_shift, c.train.augment.crop_scale = 0.3, 0.1
        return c

    train(small_h5, tmp_path / "straight", cfg(), device="cpu", progress=False)
    train(small_h5, tmp_path / "split", cfg(), device="cpu", progress=False, stop_after_epoch=2)
    train(small_h5, tmp_path / "split", cfg(), device="cpu", progress=False, resume=True)
    for name in ("model.safetensors", "train_model.safetensors"):
        a = load_file(str(tmp_path / f"straight/checkpoints/epoch_0003/{name}"))
        b = load_file(str(tmp_path / f"split/checkpoints/epoch_0003/{name}"))
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=f"{name}: {k}")
    ema = load_file(str(tmp_path / "straight/checkpoints/epoch_0003/model.safetensors"))
    raw = load_file(str(tmp_path / "straight/checkpoints/epoch_0003/train_model.safetensors"))
    k = "encoder.conv1.weight"
    assert 0 < float((ema[k] - raw[k]).abs().max()) < float(raw[k].abs().max())
    best = json.loads((tmp_path / "straight/checkpoints/best.json").read_text())
    assert best["select_by"] == "val_dist_cm" and best["val_dist_cm"] > 0


def test_validation_runs_each_network_once_per_batch_and_scores_the_ensembles_mean(small_h5):
    from gammapilot.training.dataset import fit_normalization
    from gammapilot.training.modeling_gamma import build_policy
    from gammapilot.training.train import DistInfo, validate

    torch.manual_seed(0)
    cfg = preset("tiny").policy
    cfg.ensemble_size = 2
    model = build_policy(cfg)
    model.set_normalization(fit_normalization(read_split(small_h5, "train", 10, (32, 32))))
    data = read_split(small_h5, "valid", 10, (32, 32))  # 40 samples: 3 batches of <= 16
    calls = []
    for enc in model.encoders():
        enc.register_forward_hook(lambda *_: calls.append(1))
    val = validate(model, data, torch.device("cpu"), DistInfo(), batch_size=16)
    assert len(calls) == 3 * 2
    b = data.batch(torch.arange(len(data)))
    with torch.no_grad():
        delta, _ = model.predict(b["image"], b["pose"])  # the members' mean
    want_cm = 100 * float((delta[:, :3] - b["action"][:, :3]).norm(dim=1).mean())
    assert val["val_dist_cm"] == pytest.approx(want_cm, rel=1e-5)


def test_learning_rate_warms_up_then_follows_a_cosine():
    assert lr_factor(0, 100, 10) == pytest.approx(0.1)
    assert lr_factor(10, 100, 10) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10) == pytest.approx(0.505)
    assert lr_factor(100, 100, 10) == pytest.approx(0.01)


@pytest.mark.slow
def test_runs_under_torchrun_with_two_cpu_processes(small_h5, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        torchrun = Path(shutil.which("torchrun") or "torchrun")
    run = tmp_path / "ddp"
    with socket.socket() as s:  # a free port for the rendezvous
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [
            str(torchrun),
            "--nproc-per-node",
            "2",
            "--master-addr",
            "127.0.0.1",
            "--master-port",
            str(port),
            "-m",
            "gammapilot",
            "train",
            str(small_h5),
            "--config",
            "tiny",
            "--epochs",
            "2",
            "--out",
            str(run),
            "--device",
            "cpu",
            "--quiet",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summaries = [x for x in proc.stdout.splitlines() if x.startswith('{"run_dir"')]
    assert len(summaries) == 1  # rank 0's, not one per rank
    state = json.loads(next((run / "checkpoints").glob("epoch_0002/state.json")).read_text())
    assert state["world_size"] == 2
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2] and rows[-1]["val_loss"] > 0


def test_device_auto_picks_cuda_only_when_present():
    from gammapilot.training.train import pick_device

    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert pick_device("auto").type == want
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA GPU"):
            pick_device("cuda")


def test_train_flags_override_the_preset_and_bad_values_are_refused():
    import gammapilot
    from gammapilot.training.cli import build_config

    parser = gammapilot.build_parser()
    args = parser.parse_args(["train", "d.h5", "--config", "cpu", "--ensemble", "3",
                              "--probe-crop-cm", "10", "--epochs", "2"])
    cfg = build_config(args)
    assert cfg.policy.probe_crop_m == pytest.approx(0.10)
    assert cfg.policy.ensemble_size == 3 and cfg.train.epochs == 2
    for bad, match in ((["--ensemble", "0"], "--ensemble"),
                       (["--probe-crop-cm", "-1"], "--probe-crop-cm")):
        with pytest.raises(ValueError, match=match):
            build_config(parser.parse_args(["train", "d.h5", *bad]))


def test_the_multi_tensor_adamw_training_uses_is_the_for_loops_bit_for_bit():
    # train.py asks for foreach=True (PyTorch's CPU default is the for-loop) for its speed,
    # on the promise that the weights stay the same
    from gammapilot.training.modeling_gamma import build_policy

    torch.manual_seed(0)
    start = build_policy(tiny(1).policy)
    nets = [build_policy(tiny(1).policy) for _ in range(2)]
    opts = []
    for net, fe in zip(nets, (False, True), strict=True):
        net.load_state_dict(start.state_dict())
        opts.append(torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-2,
                                      foreach=fe))
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        grads = [torch.randn(p.shape, generator=g) for p in start.parameters()]
        for net, opt in zip(nets, opts, strict=True):
            for p, gr in zip(net.parameters(), grads, strict=True):
                p.grad = gr.clone()
            opt.step()
    moved = [not torch.equal(a, b) for a, b in zip(start.parameters(), nets[1].parameters(),
                                                   strict=True)]
    assert all(moved)
    assert all(torch.equal(a, b) for a, b in zip(nets[0].parameters(), nets[1].parameters(),
                                                 strict=True))
