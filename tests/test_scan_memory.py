"""Scan memory and the learned stop in the policy: the history channels, the stop head and its
loss, the dataset's history and done labels (and DAgger's stored labels), the exported graph,
and `--set` overrides."""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import onnx
import pytest
import torch

from gammapilot.contract.spec import DONE_WITHIN_M, PolicySpec, history_indices, remaining_path_m
from gammapilot.export.onnx_export import PARITY_TOL_DONE, export_checkpoint, ort_session
from gammapilot.training.cli import apply_overrides
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import DatasetFormatError, read_split
from gammapilot.training.modeling_gamma import GammaPolicy, ProbeChannels
from gammapilot.training.train import train

L, STRIDE = 4, 2


def memory_config():
    cfg = preset("tiny")
    cfg.policy = dataclasses.replace(cfg.policy, history_length=L, history_stride=STRIDE,
                                     stop_head=True)
    return cfg


def camera_probe(size: int = 32) -> ProbeChannels:
    p = ProbeChannels(size, size, 1.5, 0.03)
    p.set_camera(np.array([[size, 0, (size - 1) / 2], [0, size, (size - 1) / 2], [0, 0, 1.0]]),
                 (size, size))
    return p


def pose_at(x: float, y: float, z: float = 0.15) -> torch.Tensor:
    # probe axis along +z of the camera: the look point is 3 cm further along the optical axis
    return torch.tensor([x, y, z - 0.03, 1.0, 0.0, 0.0, 0.0])


def test_history_map_marks_visited_points_and_their_recency():
    probe = camera_probe()
    # oldest at the left of the image, newest at the right, all at 15 cm depth
    hist = torch.stack([pose_at(x, 0.0) for x in (-0.06, -0.02, 0.02, 0.06)])[None]
    m = probe.history_map(hist, sigma_m=0.004)
    assert m.shape == (1, 2, 32, 32)
    visited, recent = m[0, 0], m[0, 1]
    cols = [round(32 * x / 0.15 + 15.5) for x in (-0.06, -0.02, 0.02, 0.06)]
    row = 15  # v = cy + 0 (pixel rows 15 and 16 straddle the centre)
    for c in cols:
        assert float(visited[row, c]) > 0.6  # each past look point is marked (0.5 px off)
    assert float(visited[row, 15]) < 0.2 or float(visited[row, 16]) < 0.2  # between the points
    assert float(visited[0, 0]) < 1e-6  # far away: nothing
    # recency: the newest point is the brightest, each older one dimmer by 1/L
    vals = [float(recent[row, c]) for c in cols]
    assert vals == sorted(vals)
    assert vals[-1] / vals[0] == pytest.approx(4.0, rel=0.1)


def test_the_running_max_history_map_is_the_graphs_bit_for_bit():
    probe = camera_probe()
    g = torch.Generator().manual_seed(0)
    hist = torch.stack([pose_at(*(0.08 * torch.rand(2, generator=g) - 0.04).tolist())
                        for _ in range(6 * 9)]).view(6, 9, 7)
    assert torch.equal(probe.history_map(hist, 0.004, running_max=True),
                       probe.history_map(hist, 0.004))


def test_the_running_max_draws_a_repeated_start_once_and_is_still_the_graphs_bit_for_bit():
    from gammapilot.training.modeling_gamma import leading_run

    probe = camera_probe()
    g = torch.Generator().manual_seed(2)
    n = 12
    hist = torch.stack([pose_at(*(0.08 * torch.rand(2, generator=g) - 0.04).tolist())
                        for _ in range(7 * n)]).view(7, n, 7)
    for row, repeats in enumerate([n, n - 1, 5, 1, 0, 3, 8]):  # a scan's first ticks repeat
        hist[row, :repeats] = hist[row, repeats if repeats < n else n - 1]
    assert leading_run(hist).tolist() == [n, n, 6, 2, 1, 4, 9]
    fast = probe.history_map(hist, 0.004, running_max=True)
    assert torch.equal(fast, probe.history_map(hist, 0.004))
    assert float(fast[0, 0].max()) > 0.5  # a row of one pose still marks it


def test_the_chunked_coverage_distances_are_the_graphs_bit_for_bit():
    probe = camera_probe()
    g = torch.Generator().manual_seed(1)
    b = 2 * probe.COVERAGE_CHUNK + 3  # a last chunk shorter than the others
    poses = torch.stack([pose_at(*(0.08 * torch.rand(2, generator=g) - 0.04).tolist())
                         for _ in range(b * 10)]).view(b, 10, 7)
    h, w = len(probe.grid_v), len(probe.grid_u)
    depth = 0.15 + 0.02 * torch.rand(b, h, w, generator=g)
    depth[:, :3] = 0.0  # rows without a return
    mask = (torch.rand(b, h, w, generator=g) > 0.3).float()
    args = (depth, mask, poses[:, -1], poses[:, :-1], 0.005)
    whole, chunked = probe.unscanned(*args), probe.unscanned(*args, chunked=True)
    assert float(whole[1][:, 0].min()) < 1.0  # the look points scanned part of the target
    assert all(torch.equal(a, c) for a, c in zip(whole, chunked, strict=True))


def test_training_draws_each_samples_history_once_as_the_step_would(learn_h5):
    from gammapilot.training.train import build_model, cache_history_maps

    cfg = memory_config()
    data = read_split(learn_h5, "train", 10, (32, 32), history=(L, STRIDE))
    model, _ = build_model(cfg.policy, data, learn_h5, (32, 32))
    cache_history_maps(model, data, chunk=7)  # chunks that do not divide the split
    idx = torch.tensor([0, 5, len(data) - 1])
    batch = data.batch(idx)
    assert torch.equal(batch["history_map"], model.history_map(batch["history"]))
    with torch.no_grad():
        cached = model(batch)[0]
        drawn = model({k: v for k, v in batch.items() if k != "history_map"})[0]
    assert float(cached) == float(drawn)


def test_unscanned_marks_the_target_within_the_footprint_of_any_look_point_as_done():
    size, z = 64, 0.15
    probe = ProbeChannels(size, size, 1.5, 0.03)
    probe.set_camera(np.array([[size, 0, (size - 1) / 2], [0, size, (size - 1) / 2],
                               [0, 0, 1.0]]), (size, size))
    depth, mask = torch.full((1, size, size), z), torch.ones(1, size, size)
    far = pose_at(0.5, 0.5)  # looks far outside the image
    r = 0.011
    _, f = probe.unscanned(depth, mask, far[None], far[None, None].expand(1, 3, 7), r)
    # the plane seen is 15 cm x 15 cm: all of it is target, none of it scanned
    assert float(f[0, 4]) == pytest.approx(225.0, rel=1e-4)
    assert float(f[0, 0]) == pytest.approx(1.0, abs=1e-4)
    assert float(f[0, 1]) == pytest.approx(225.0, rel=1e-3)
    # a line of look points down the middle (x = 0) scans a band 2r wide: 2.2 of 15 cm
    line = torch.stack([pose_at(0.0, float(y)) for y in np.linspace(-0.08, 0.08, 41)])
    left, f = probe.unscanned(depth, mask, line[-1:], line[None, :-1], r)
    assert float(f[0, 0]) == pytest.approx(1 - 2 * r / 0.15, abs=0.01)
    assert float(f[0, 2]) == pytest.approx(1 - 3 * r / 0.15, abs=0.01)  # at 1.5 r
    assert float(left[0, 0, 32, 32]) < 0.01 and float(left[0, 0, 32, 2]) > 0.99
    # the rest is symmetric about the line: its centroid lies on it (x ~ 0, y ~ 0), 8 cm
    # up the image from the current look point (y = 8 cm)
    assert float(f[0, 5]) == pytest.approx(0.0, abs=0.05)
    assert float(f[0, 6]) == pytest.approx(-8.0, abs=0.1)
    # scanning the left edge (x = -7 cm) leaves x in (-5.9, 7.5) cm: centroid 0.8 cm,
    # 7.8 cm right of the look point
    edge = torch.stack([pose_at(-0.07, float(y)) for y in np.linspace(-0.08, 0.08, 41)])
    _, f = probe.unscanned(depth, mask, edge[-1:], edge[None, :-1], r)
    assert float(f[0, 5]) == pytest.approx(7.8, abs=0.1)
    # what the camera does not see (no depth return, or off the mask) is no target
    depth[:, :, : size // 2] = 0
    _, f = probe.unscanned(depth, mask, far[None], far[None, None].expand(1, 3, 7), r)
    assert float(f[0, 4]) == pytest.approx(112.5, rel=1e-4)
    mask[:, : size // 4] = 0
    _, f = probe.unscanned(depth, mask, far[None], far[None, None].expand(1, 3, 7), r)
    assert float(f[0, 4]) == pytest.approx(112.5 * 3 / 4, rel=1e-4)


def test_train_offers_every_preset():
    import argparse

    from gammapilot.training.cli import register
    from gammapilot.training.configuration_gamma import PRESETS

    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    train_parser = sub.choices["train"]
    config = next(a for a in train_parser._actions if a.dest == "config")
    assert all(f"{name} = {p.summary}" in config.help for name, p in PRESETS.items())


def test_coverage_input_needs_scan_memory():
    with pytest.raises(ValueError, match="coverage_input: needs scan memory"):
        apply_overrides(preset("cpu"), ["policy.coverage_input=true"])
    cfg = preset("coverage").policy
    assert cfg.coverage_input and cfg.history_length * cfg.history_stride >= 356  # 35.6 s


def test_a_memory_policy_answers_differently_for_another_history_and_needs_one():
    torch.manual_seed(0)
    m = GammaPolicy(memory_config().policy).eval()
    m.set_camera(np.array([[32, 0, 15.5], [0, 32, 15.5], [0, 0, 1.0]]), (32, 32))
    image, pose = torch.rand(2, 5, 32, 32) * 100, torch.stack([pose_at(0, 0)] * 2)
    left = torch.stack([pose_at(-0.01 * k, 0.0) for k in range(L, 0, -1)])
    right = torch.stack([pose_at(0.01 * k, 0.0) for k in range(L, 0, -1)])
    with torch.no_grad():
        d1, _, p1 = m.predict_all(image, pose, torch.stack([left, left]))
        d2, _, _ = m.predict_all(image, pose, torch.stack([right, right]))
    assert float((d1 - d2).abs().max()) > 1e-6
    assert p1.shape == (2,) and bool(((p1 > 0) & (p1 < 1)).all())
    with pytest.raises(ValueError, match=r"history \[B, 4, 7\]"):
        m.predict_all(image, pose)


def test_the_stop_loss_joins_the_hybrid_loss_with_its_weight():
    torch.manual_seed(0)
    m = GammaPolicy(memory_config().policy).eval()
    b = {"image": torch.rand(4, 5, 32, 32) * 100, "pose": torch.stack([pose_at(0, 0)] * 4),
         "action": torch.randn(4, 7) * 0.01, "history": torch.stack([pose_at(0, 0)] * 4)[:, None]
         .expand(4, L, 7), "done": torch.tensor([0.0, 0.0, 1.0, 1.0])}
    with torch.no_grad():
        _, logs = m(b)
        _, _, logit = m.heads(b["image"], b["pose"], history=b["history"])
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logit, b["done"])
    assert logs["stop_bce"] == pytest.approx(float(bce), rel=1e-5)
    rest = logs["huber"] + 0.1 * logs["nll"] + logs["quat_norm"]
    assert logs["loss"] == pytest.approx(rest + m.config.stop_weight * float(bce), rel=1e-5)


def test_dataset_gathers_each_samples_history_and_stop_label(learn_h5):
    data = read_split(learn_h5, "valid", 10, (32, 32), history=(L, STRIDE))
    idx = torch.arange(0, len(data), 3)
    b = data.batch(idx)
    assert b["history"].shape == (len(idx), L, 7)
    with h5py.File(learn_h5, "r") as f:
        for j, i in enumerate(idx.tolist()):
            name = data.demos[int(data.demo[i])]
            pose = f[f"data/{name}/obs/pose"][()]
            t = int(data.t[i])
            np.testing.assert_allclose(b["history"][j].numpy(),
                                       pose[history_indices(t, L, STRIDE)], atol=1e-7)
            want = remaining_path_m(pose[:, :3])[t] < DONE_WITHIN_M
            assert float(b["done"][j]) == float(want)
    assert 0 < float(data.done.mean()) < 0.5  # the last ticks of each demonstration


def _with_dagger_demo(src, dst, n_label: int):
    """A copy of src whose first train demonstration is marked as DAgger's, with its own
    labels for horizon n_label."""
    import shutil

    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        name = sorted(n.decode() for n in f["mask/train"][()])[0]
        g = f[f"data/{name}"]
        n_t = g["obs/pose"].shape[0]
        if "actions" in g:
            del g["actions"]
        act = g.create_dataset("actions", data=np.full((n_t, 7), 0.001, np.float32))
        act.attrs["action_horizon"] = n_label
        g.create_dataset("dones", data=(np.arange(n_t) >= n_t - 2).astype(np.uint8))
        g.attrs["source"] = "dagger"
    return dst, name, n_t


def test_dagger_demonstrations_train_on_their_stored_labels(learn_h5, tmp_path):
    path, name, n_t = _with_dagger_demo(learn_h5, tmp_path / "d.h5", 10)
    data = read_split(path, "train", 10, (32, 32))
    i = data.demos.index(name)
    sel = data.demo == i
    assert data.source[i] == "dagger" and data.source.count("dagger") == 1
    np.testing.assert_allclose(data.action[sel].numpy(), 0.001)
    assert data.done[sel].tolist() == [0.0] * (n_t - 2) + [1.0, 1.0]
    with pytest.raises(DatasetFormatError, match="DAgger labels are for N = 10"):
        read_split(path, "train", 5, (32, 32))


@pytest.fixture(scope="module")
def memory_export(learn_h5, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("memory")
    cfg = memory_config()
    cfg.policy.coverage_input = True  # the graph folds in the history and what is left to scan
    cfg.policy.tilt_input = True  # ... and how the probe stands on the tissue
    cfg.train.augment.pose_tilt_deg = 20.0
    cfg.train.epochs = 2
    train(learn_h5, tmp / "run", cfg, device="cpu", progress=False)
    summary = export_checkpoint(tmp / "run", tmp / "policy.onnx", learn_h5)
    return tmp / "policy.onnx", summary


def test_a_memory_policy_exports_history_in_and_done_out_with_parity(memory_export):
    path, summary = memory_export
    m = onnx.load(str(path))
    shapes = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]
              for i in m.graph.input}
    assert shapes["history"] == ["batch", L, 7]
    assert [o.name for o in m.graph.output] == ["delta", "std", "done"]
    assert summary["done_max_abs_diff"] <= PARITY_TOL_DONE
    meta = {p.key: p.value for p in m.metadata_props}
    spec = PolicySpec.from_dict(json.loads(meta["gammapilot.spec"]))
    assert (spec.history_length, spec.history_stride, spec.stop_output) == (L, STRIDE, True)
    assert spec.camera_K is not None and spec.camera_K[0][0] == pytest.approx(32.0)
    sess = ort_session(path)
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8),
           "depth": np.full((3, 32, 32), 0.15, np.float32),
           "mask": np.ones((3, 32, 32), np.uint8),
           "pose": np.tile(pose_at(0, 0).numpy(), (3, 1)),
           "history": np.tile(pose_at(0, 0).numpy(), (3, L, 1))}
    d, _, done = sess.run(None, obs)
    assert d.shape == (3, 7) and done.shape == (3,) and ((done > 0) & (done < 1)).all()


def test_set_overrides_any_field_and_refuses_unknown_ones():
    cfg = apply_overrides(preset("cpu"), ["policy.history_length=12", "train.ema_decay=0",
                                          "name=ablation"])
    assert cfg.policy.history_length == 12 and cfg.train.ema_decay == 0 and cfg.name == "ablation"
    with pytest.raises(ValueError, match="no such config field"):
        apply_overrides(preset("cpu"), ["policy.history_len=3"])
    with pytest.raises(ValueError, match="history_length"):
        apply_overrides(preset("cpu"), ["policy.history_length=-1"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        apply_overrides(preset("cpu"), ["policy.history_length"])


def test_a_wider_stop_window_labels_more_of_each_scan_done(learn_h5):
    narrow = read_split(learn_h5, "valid", 10, (32, 32))
    wide = read_split(learn_h5, "valid", 10, (32, 32), done_within_m=0.02)
    assert float(wide.done.sum()) > float(narrow.done.sum()) > 0
    assert bool((wide.done >= narrow.done).all())  # a superset: the window only grows
    cfg = apply_overrides(memory_config(), ["policy.stop_within_m=0.01"])
    assert cfg.policy.stop_within_m == 0.01
    with pytest.raises(ValueError, match="stop_within_m"):
        apply_overrides(memory_config(), ["policy.stop_within_m=0"])


def test_a_soft_stop_label_grades_the_end_and_agrees_with_the_window(learn_h5):
    window = read_split(learn_h5, "valid", 10, (32, 32))
    soft = read_split(learn_h5, "valid", 10, (32, 32), done_label="soft")
    w, s = window.done.numpy(), soft.done.numpy()
    assert ((s > 0) & (s <= 1)).all()
    # above one half exactly where the window says done, and 1 at each scan's last tick
    assert ((s > 0.5) == (w > 0.5)).all()
    last = np.concatenate([window.start.numpy()[1:], [len(window)]]) - 1
    np.testing.assert_allclose(s[last], 1.0)
    # graded: more distinct values than the window's two, rising toward each scan's end
    assert len(np.unique(np.round(s, 4))) > 10
    assert float(s[last - 5].mean()) < float(s[last - 2].mean()) < 1.0
    cfg = apply_overrides(memory_config(), ["policy.stop_label=soft"])
    assert cfg.policy.stop_label == "soft"
    with pytest.raises(ValueError, match="stop_label"):
        apply_overrides(memory_config(), ["policy.stop_label=graded"])
