"""ONNX export: the wire interface, metadata, checker, parity with PyTorch, channel order."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from gammapilot.contract.spec import PolicySpec
from gammapilot.export.onnx_export import PARITY_TOL_M, export_checkpoint, ort_session, parity
from gammapilot.training.checkpoint import load_policy
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import camera_intrinsics, read_wire_samples
from gammapilot.training.evaluate import evaluate
from gammapilot.training.train import train


@pytest.fixture(scope="module")
def exported(learn_h5, tmp_path_factory):
    """A tiny model trained on learnable data, evaluated, then exported."""
    tmp = tmp_path_factory.mktemp("export")
    cfg = preset("tiny")
    cfg.train.epochs = 6
    cfg.policy.input_height = cfg.policy.input_width = 16  # exercises the in-graph 2x2 pooling
    train(learn_h5, tmp / "run", cfg, device="cpu", progress=False)
    evaluate(tmp / "run", learn_h5, tmp / "run" / "eval", progress=False)
    summary = export_checkpoint(tmp / "run", tmp / "policy.onnx", learn_h5)
    model, state = load_policy(tmp / "run")
    return {"path": tmp / "policy.onnx", "summary": summary, "model": model, "state": state}


def test_graph_takes_the_wire_observation_with_a_dynamic_batch(exported):
    m = onnx.load(str(exported["path"]))
    assert m.opset_import[0].version >= 18
    onnx.checker.check_model(m, full_check=True)
    elem = onnx.TensorProto
    want_in = {
        "rgb": (elem.UINT8, ["batch", 32, 32, 3]),
        "depth": (elem.FLOAT, ["batch", 32, 32]),
        "mask": (elem.UINT8, ["batch", 32, 32]),
        "pose": (elem.FLOAT, ["batch", 7]),
    }
    got = {
        i.name: (
            i.type.tensor_type.elem_type,
            [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim],
        )
        for i in m.graph.input
    }
    assert got == want_in
    assert [o.name for o in m.graph.output] == ["delta", "std"]
    sess = ort_session(exported["path"])
    for b in (1, 5):
        obs = read_wire_samples(exported["state"]["dataset"]["path"], "test", b, seed=b)
        d, s = sess.run(None, {k: obs[k] for k in ("rgb", "depth", "mask", "pose")})
        assert d.shape == (b, 7) and s.shape == (b, 7) and d.dtype == np.float32
        assert (s > 0).all()


def test_metadata_names_the_training_files_without_their_paths(exported, learn_h5):
    meta = ort_session(exported["path"]).get_modelmeta().custom_metadata_map
    assert json.loads(meta["gammapilot.dataset"])["path"] == learn_h5.name
    leaked = [k for k, v in meta.items() if str(learn_h5.parent) in v]
    assert leaked == []


def test_metadata_carries_spec_version_and_provenance(exported):
    meta = ort_session(exported["path"]).get_modelmeta().custom_metadata_map
    spec = PolicySpec.from_dict(json.loads(meta["gammapilot.spec"]))
    assert (spec.height, spec.width, spec.action_horizon) == (32, 32, 10)
    assert meta["gammapilot.model_version"] == exported["summary"]["model_version"]
    assert len(meta["gammapilot.model_version"]) == 12
    assert meta["gammapilot.package_version"]
    assert meta["gammapilot.dataset_sha256"] == exported["state"]["dataset"]["sha256"]
    assert json.loads(meta["gammapilot.pose_layout"]) == ["x", "y", "z", "qw", "qx", "qy", "qz"]
    ev = json.loads(meta["gammapilot.evaluation"])
    assert ev["model"]["dist_mean_cm"] < ev["zero"]["dist_mean_cm"]


def test_onnxruntime_matches_pytorch_on_dataset_samples(exported, learn_h5):
    obs = read_wire_samples(learn_h5, "test", 32, seed=3)
    res = parity(ort_session(exported["path"]), exported["model"], obs)
    assert res["delta_max_abs_diff"] <= PARITY_TOL_M
    assert res["std_max_abs_diff"] <= 1e-4
    assert exported["summary"]["delta_max_abs_diff"] <= PARITY_TOL_M


def test_feeding_bgr_gives_a_different_answer(exported, learn_h5):
    """The synthetic roll direction is coded in red vs blue: a swapped channel order must show."""
    obs = read_wire_samples(learn_h5, "test", 32, seed=4)
    sess = ort_session(exported["path"])
    bgr = {**obs, "rgb": np.ascontiguousarray(obs["rgb"][..., ::-1])}
    res_rgb = parity(sess, exported["model"], obs)
    d_bgr, _ = sess.run(None, {k: bgr[k] for k in ("rgb", "depth", "mask", "pose")})
    d_rgb, _ = sess.run(None, {k: obs[k] for k in ("rgb", "depth", "mask", "pose")})
    assert res_rgb["delta_max_abs_diff"] <= PARITY_TOL_M
    assert np.abs(d_bgr - d_rgb).max() > 100 * PARITY_TOL_M
    # and the RGB answer is the closer one to the labels on the rotation components
    err_rgb = np.abs(d_rgb[:, 3:] - obs["action"][:, 3:]).mean()
    err_bgr = np.abs(d_bgr[:, 3:] - obs["action"][:, 3:]).mean()
    assert err_rgb < err_bgr


def test_wrong_dtype_is_rejected_by_the_graph(exported, learn_h5):
    obs = read_wire_samples(learn_h5, "test", 2)
    sess = ort_session(exported["path"])
    with pytest.raises(Exception, match=r"(?i)type"):
        sess.run(
            None,
            {
                **{k: obs[k] for k in ("depth", "mask", "pose")},
                "rgb": obs["rgb"].astype(np.float32),
            },
        )


def test_an_ensemble_with_probe_channels_exports_with_its_camera(learn_h5, tmp_path):
    """The probe channels, xyz channels and crop project with the dataset's K inside the
    graph: the K travels in the checkpoint (every member's) and parity with PyTorch (whose
    blobs, points, crops and ensemble mean test_modeling_gamma checks) holds for a 2-member
    ensemble."""
    cfg = preset("tiny")
    cfg.train.epochs = 1
    cfg.policy.probe_channels = True
    cfg.policy.probe_crop_m = 0.5  # the synthetic camera looks at the probe from 0.6 m
    cfg.policy.ensemble_size = 2
    cfg.policy.xyz_channels = True
    cfg.policy.input_height = cfg.policy.input_width = 16
    train(learn_h5, tmp_path / "run", cfg, device="cpu", progress=False)
    model, _ = load_policy(tmp_path / "run")
    assert float(model.probe.K_net[0, 0]) == 16.0  # K of the 32 px images, pooled 2 x 2
    for member in model.members:
        torch.testing.assert_close(member.probe.K_net, model.probe.K_net)
    summary = export_checkpoint(tmp_path / "run", tmp_path / "policy.onnx", learn_h5)
    assert summary["delta_max_abs_diff"] <= PARITY_TOL_M
    meta = ort_session(tmp_path / "policy.onnx").get_modelmeta().custom_metadata_map
    np.testing.assert_allclose(json.loads(meta["gammapilot.camera_K"]),
                               camera_intrinsics(learn_h5), atol=1e-6)
    obs = read_wire_samples(learn_h5, "test", 8, seed=5)
    sess = ort_session(tmp_path / "policy.onnx")
    feed = {k: obs[k] for k in ("rgb", "depth", "mask", "pose")}
    d0, _ = sess.run(None, feed)
    moved = obs["pose"].copy()
    moved[:, 0] += 0.01
    d1, _ = sess.run(None, {**feed, "pose": moved})
    assert np.abs(d1 - d0).max() > 1e-6
