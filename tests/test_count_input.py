"""A policy that reads the probe's counts (count_input): the rates at the history's ticks
(contract.spec.count_rates), as the dataset gives them to training, the client to the model and
the harness to the client; the counts channel in the graph; trained, exported and run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from gammapilot.contract.spec import COUNT_KEY, PolicySpec, count_rates
from gammapilot.training.configuration_gamma import GammaPolicyConfig, preset
from gammapilot.training.dataset import DatasetFormatError, read_split, read_wire_samples
from gammapilot.training.modeling_gamma import build_policy
from tests.synthetic_h5 import write_synthetic

L, STRIDE = 4, 2
K = np.array([[32.0, 0, 15.5], [0, 32.0, 15.5], [0, 0, 1]])


def test_count_rates_are_the_windows_from_each_history_tick_before_the_current_one():
    c = np.arange(20)  # tick k counted k
    # L = 4, S = 5: at tick 7 the entries are ticks 0, 0, 0, 2; their windows 0-4 and 2-6
    assert count_rates(c, 7, 4, 5, 0.1).tolist() == [20.0, 20.0, 20.0, 40.0]
    # at tick 3 only ticks 0-2 are in: every window is theirs
    assert count_rates(c, 3, 4, 5, 0.1).tolist() == [10.0] * 4
    assert count_rates(c, 0, 4, 5, 0.1).tolist() == [0.0] * 4  # nothing counted yet
    assert count_rates(c, 20, 4, 5, 0.1).tolist() == [20.0, 70.0, 120.0, 170.0]
    # a tick whose counts are unknown is left out of its window, not taken as 0
    gap = c.astype(float)
    gap[16] = np.nan
    assert count_rates(gap, 20, 4, 5, 0.1)[-1] == pytest.approx(10 * (15 + 17 + 18 + 19) / 4)
    both = count_rates(c, np.array([3, 7]), 4, 5, 0.1)
    assert both.shape == (2, 4) and both[1].tolist() == [20.0, 20.0, 20.0, 40.0]


def test_the_spec_needs_count_rate_beside_history_and_only_with_memory():
    spec = PolicySpec(history_length=L, history_stride=STRIDE, count_input=True)
    assert spec.obs_keys[-2:] == ("history", COUNT_KEY)
    assert spec.obs_shapes()[COUNT_KEY] == (L,)
    assert PolicySpec.from_dict(json.loads(spec.to_json())).count_input
    with pytest.raises(ValueError, match="count_input: needs scan memory"):
        PolicySpec(count_input=True)
    with pytest.raises(ValueError, match="count_input: needs scan memory"):
        GammaPolicyConfig(count_input=True)


@pytest.fixture(scope="module")
def counts_h5(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("counts") / "c.h5", n_demos=12, steps=20,
                           size=32, seed=3)


def test_the_dataset_gives_each_sample_the_rates_of_its_demonstrations_counts(counts_h5):
    import h5py

    data = read_split(counts_h5, "train", 10, (32, 32), history=(L, STRIDE), counts=True)
    assert data.count_rate.shape == (len(data), L)
    with h5py.File(counts_h5) as f:
        ticks = f[f"data/{data.demos[0]}/obs/counts"][()]
    first = data.count_rate[: len(ticks)].numpy()
    want = np.stack([count_rates(ticks, t, L, STRIDE, 0.1) for t in range(len(ticks))])
    np.testing.assert_array_equal(first, want)
    assert data.batch(torch.arange(3))["count_rate"].shape == (3, L)
    # the node under the middle of demonstration 0's path: the rates rise toward it
    assert first[len(ticks) // 2 + 2, -1] > 5 * first[2, -1]
    wire = read_wire_samples(counts_h5, "test", 3, history=(L, STRIDE), counts=True)
    assert wire["count_rate"].shape == (3, L) and wire["count_rate"].dtype == np.float32
    with pytest.raises(ValueError, match="need history"):
        read_split(counts_h5, "train", 10, (32, 32), counts=True)


def test_a_file_without_counts_is_refused_by_name(counts_h5, tmp_path):
    import shutil

    import h5py

    bad = shutil.copy(counts_h5, tmp_path / "nocounts.h5")
    with h5py.File(bad, "a") as f:
        for name in f["data"]:
            del f[f"data/{name}/obs/counts"]
    with pytest.raises(DatasetFormatError, match=r"no obs/counts.*reads the probe's counts"):
        read_split(bad, "train", 10, (32, 32), history=(L, STRIDE), counts=True)


def _policy(**kw):
    pc = dataclasses.replace(preset("tiny").policy, history_length=L, history_stride=STRIDE,
                             count_input=True, **kw)
    torch.manual_seed(0)
    model = build_policy(pc).eval()
    model.set_camera(K, (32, 32))
    return model


def _inputs(b=3):
    g = torch.Generator().manual_seed(1)
    image = torch.rand((b, 5, 32, 32), generator=g) * torch.tensor([255, 255, 255, 0, 1.0])[
        None, :, None, None]
    image[:, 3] = 0.15
    pose = torch.tensor([[0.0, 0.0, 0.12, 0.0, 1.0, 0.0, 0.0]]).repeat(b, 1)
    hist = pose[:, None].repeat(1, L, 1)
    hist[:, :, 0] += torch.linspace(-0.02, 0.0, L)
    return image, pose, hist


@pytest.mark.parametrize("ensemble", [1, 2])
def test_the_counts_channel_is_drawn_where_the_probe_heard_them_and_changes_the_answer(ensemble):
    model = _policy(ensemble_size=ensemble)
    image, pose, hist = _inputs()
    quiet = torch.full((3, L), 300.0)
    loud = quiet.clone()
    loud[:, 1] = 20000.0  # a node heard at entry 1
    maps = model.history_map(hist, count_rate=loud)
    assert maps.shape == (3, 3, 32, 32)
    counts = maps[:, 2]
    # the brightest pixel of the counts channel is where entry 1's look point projects
    probe = model.probe
    u, v, _ = probe._project(probe.points(hist[:, 1])[1])
    at = counts[0].flatten().argmax()
    assert abs(int(at % 32) - float(u[0])) <= 1 and abs(int(at // 32) - float(v[0])) <= 1
    assert float(counts.max()) > 3 * float(model.history_map(hist, count_rate=quiet)[:, 2].max())
    # the running max (training's cache) draws it bit for bit as the graph does
    assert torch.equal(maps, model.history_map(hist, running_max=True, count_rate=loud))
    with torch.no_grad():
        a = model.predict_all(image, pose, hist, quiet)[0]
        b = model.predict_all(image, pose, hist, loud)[0]
    assert float((a - b).abs().max()) > 1e-6
    with pytest.raises(ValueError, match=r"reads the counts: it needs count_rate \[B, 4\]"):
        model.predict_all(image, pose, hist)


def test_a_count_aware_policy_trains_exports_and_runs_behind_the_scan_policy(counts_h5, tmp_path):
    import onnx

    from gammapilot.cli import main
    from gammapilot.dagger.local_policy import TorchPolicy
    from gammapilot.export.onnx_export import ort_session

    run = tmp_path / "run"
    main(["train", str(counts_h5), "--config", "tiny", "--epochs", "1", "--out", str(run),
          "--quiet", "--set", f"policy.history_length={L}", "--set",
          f"policy.history_stride={STRIDE}", "--set", "policy.count_input=true"])
    onnx_path = tmp_path / "p.onnx"
    main(["export", str(run), "--out", str(onnx_path)])
    graph = onnx.load(str(onnx_path))
    assert [i.name for i in graph.graph.input] == ["rgb", "depth", "mask", "pose", "history",
                                                    COUNT_KEY]
    meta = {p.key: p.value for p in graph.metadata_props}
    assert json.loads(meta["gammapilot.spec"])["count_input"] is True

    # the scan policy sends the rates of the counts it was told; the graph answers as PyTorch
    policy = TorchPolicy.from_checkpoint(run)
    assert policy.spec.count_input
    seen = []
    ask = policy.predict
    policy.predict = lambda obs: (seen.append(obs[COUNT_KEY].copy()), ask(obs))[1]
    wire = read_wire_samples(counts_h5, "test", 1, history=(L, STRIDE))
    obs = {k: wire[k][0] for k in ("rgb", "depth", "mask", "pose")}
    told = [30, 35, 900, 40, 20]
    policy.reset()
    for n in told:
        policy.select_action(obs)
        policy.add_counts(n)
    action = policy.select_action(obs)
    assert np.all(np.isfinite(action.delta))
    np.testing.assert_array_equal(seen[-1], count_rates(told, len(told), L, STRIDE, 0.1))
    assert seen[0].tolist() == [0.0] * L  # nothing counted before the first tick
    session = ort_session(onnx_path, threads=1)
    full = {**obs, "history": policy.history(), COUNT_KEY: seen[-1]}
    got = session.run(["delta"], {k: v[None] for k, v in full.items()})[0]
    want = policy.predict(full).delta
    np.testing.assert_allclose(got[0], want, atol=1e-5)
    with pytest.raises(ValueError, match="finite and >= 0"):
        policy.add_counts(-1)


@pytest.mark.usefixtures("in_sim_cache_dir")
def test_the_harness_tells_the_policy_each_ticks_counts():
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import Harness, RolloutConfig, ZeroPolicy

    class Listening(ZeroPolicy):  # holds still, and keeps what it would send
        def predict(self, obs):
            self.sent.append(obs[COUNT_KEY].copy())
            return super().predict(obs)

    spec = PolicySpec(height=16, width=16, history_length=L, history_stride=STRIDE,
                      count_input=True)
    from gammapilot.client.scan_policy import ScanPolicyConfig

    policy = Listening(spec, ScanPolicyConfig(stop_ticks=3 * STRIDE * L))
    policy.sent = []
    h = Harness(GeneratorConfig(image_height=16, image_width=16),
                RolloutConfig(telemetry_images=False))
    try:
        recs = []
        h.run_episode(policy, 0, run="test", recorder=recs.append)
    finally:
        h.close()
    counts = [r.counts for r in recs]
    assert len(policy.sent) == len(recs) > STRIDE * L and sum(counts) > 0
    for t in (0, 1, len(recs) - 1):
        np.testing.assert_array_equal(policy.sent[t], count_rates(counts, t, L, STRIDE, 0.1))


def test_the_count_fields_stay_out_of_a_configs_text_at_their_defaults():
    # the configs written before the count input existed keep their sha256 (the shipped card)
    plain = preset("coverage")
    assert not {"count_input", "count_scale_cps", "count_full_cps"} & set(
        plain.to_dict()["policy"])
    counted = dataclasses.replace(plain, policy=dataclasses.replace(
        plain.policy, history_length=L, count_input=True))
    assert counted.to_dict()["policy"]["count_input"] is True
    assert counted.sha256() != dataclasses.replace(
        plain, policy=dataclasses.replace(plain.policy, history_length=L)).sha256()


def test_the_stop_refit_reads_the_counts_of_a_count_aware_policy(counts_h5):
    # `dagger --fine-tune stop` on a count-aware run: the stop head's inputs come from the
    # trunk with each sample's count rates (not refused for want of count_rate)
    from gammapilot.training.stop_refit import stop_inputs

    model = _policy(stop_head=True)
    data = read_split(counts_h5, "train", 10, (32, 32), history=(L, STRIDE), counts=True)
    (x,) = stop_inputs([model], data)
    assert x.shape[0] == len(data) and torch.isfinite(x).all()
    silent = dataclasses.replace(data, count_rate=torch.zeros_like(data.count_rate))
    (x0,) = stop_inputs([model], silent)
    assert not torch.allclose(x, x0)  # the counts reach the stop head's input
