"""The policy network: shapes, the hybrid loss, normalisation in buffers, preprocessing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gammapilot.training.configuration_gamma import GammaPolicyConfig, preset
from gammapilot.training.modeling_gamma import (
    GammaEnsemble,
    GammaPolicy,
    ObservationPolicy,
    build_policy,
    prepare_image,
)


def tiny_model() -> GammaPolicy:
    torch.manual_seed(0)
    return GammaPolicy(preset("tiny").policy)


def batch(b: int = 4, hw: int = 32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    q = torch.randn(b, 4, generator=g)
    q = q / q.norm(dim=1, keepdim=True)
    return {
        "image": torch.rand(b, 5, hw, hw, generator=g) * 100,
        "pose": torch.cat([torch.randn(b, 3, generator=g) * 0.02, q], 1),
        "action": torch.randn(b, 7, generator=g) * 0.01,
    }


def test_forward_returns_loss_and_logs_and_backpropagates():
    m = tiny_model()
    loss, logs = m(batch())
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert set(logs) == {"loss", "huber", "nll", "quat_norm"}
    loss.backward()
    assert m.encoder.conv1.weight.grad is not None
    assert m.translation_head[-1].weight.grad.abs().sum() > 0


def test_loss_is_the_configured_weighted_sum():
    m = tiny_model().eval()
    b = batch()
    with torch.no_grad():
        _, logs = m(b)
        mean, logvar = m.forward_normalized(b["image"], b["pose"])
    huber = F.huber_loss(mean, b["action"], delta=1.0)  # identity normalisation
    nll = F.gaussian_nll_loss(mean, b["action"], logvar.exp())
    qn = ((b["pose"][:, 3:] + mean[:, 3:]).norm(dim=1) - 1).pow(2).mean()
    c = m.config
    assert logs["huber"] == pytest.approx(float(huber), rel=1e-5)
    assert logs["nll"] == pytest.approx(float(nll), rel=1e-5)
    assert logs["quat_norm"] == pytest.approx(float(qn), rel=1e-5)
    want = c.huber_weight * huber + c.nll_weight * nll + c.quat_norm_weight * qn
    assert logs["loss"] == pytest.approx(float(want), rel=1e-5)


def test_predict_denormalises_with_the_stored_statistics():
    m = tiny_model().eval()
    stats = {
        "image_mean": np.full(5, 10.0),
        "image_std": np.full(5, 2.0),
        "pose_mean": np.zeros(7),
        "pose_std": np.ones(7),
        "action_mean": np.arange(7) * 0.01,
        "action_std": np.full(7, 0.5),
    }
    m.set_normalization(stats)
    for head in (m.translation_head[-1], m.rotation_head[-1]):
        torch.nn.init.zeros_(head.weight)
        torch.nn.init.zeros_(head.bias)
    delta, std = m.predict(batch()["image"], batch()["pose"])
    np.testing.assert_allclose(
        delta.detach().numpy(), np.tile(stats["action_mean"], (4, 1)), atol=1e-7
    )
    np.testing.assert_allclose(std.detach().numpy(), 0.5, atol=1e-7)  # exp(0) * action_std
    assert "action_mean" in m.state_dict()


def test_bad_normalisation_is_refused():
    m = tiny_model()
    good = {
        k: np.ones(5 if k.startswith("image") else 7)
        for k in ("image_mean", "image_std", "pose_mean", "pose_std", "action_mean", "action_std")
    }
    with pytest.raises(ValueError, match="must be > 0"):
        m.set_normalization({**good, "pose_std": np.zeros(7)})
    with pytest.raises(ValueError, match="expected shape"):
        m.set_normalization({**good, "image_mean": np.ones(3)})


def test_decoder_uses_grouped_1d_convolutions_and_two_heads():
    m = tiny_model()
    convs = [mod for mod in m.decoder.modules() if isinstance(mod, torch.nn.Conv1d)]
    assert any(c.groups == m.config.cardinality > 1 for c in convs)
    assert m.translation_head[-1].out_features == 6  # 3 means + 3 log-variances
    assert m.rotation_head[-1].out_features == 8  # 4 means + 4 log-variances


def test_scale_factor_widens_the_head():
    small = GammaPolicy(
        GammaPolicyConfig(input_height=32, input_width=32, encoder_width_mult=0.125)
    )
    big = GammaPolicy(
        GammaPolicyConfig(
            input_height=32, input_width=32, encoder_width_mult=0.125, decoder_scale=4.0
        )
    )
    assert big.channels == 4 * small.channels
    assert big.pose_encoder[0].out_features == 4 * small.pose_encoder[0].out_features


def test_prepare_image_average_pools_channels_in_rgb_depth_mask_order():
    rgb = torch.zeros(1, 4, 4, 3, dtype=torch.uint8)
    rgb[0, :2, :2, 0] = 200  # red in the top-left 2x2 block
    depth = torch.full((1, 4, 4), 0.1)
    depth[0, 0, 0] = 0.0
    mask = torch.zeros(1, 4, 4, dtype=torch.uint8)
    mask[0, 2:, 2:] = 1
    x = prepare_image(rgb, depth, mask, (2, 2))
    assert x.shape == (1, 5, 2, 2)
    assert x[0, 0, 0, 0] == 200 and x[0, 1].abs().sum() == 0
    assert x[0, 3, 0, 0] == pytest.approx(0.075)
    assert x[0, 4, 1, 1] == 1 and x[0, 4, 0, 0] == 0
    with pytest.raises(ValueError, match="integer multiple"):
        prepare_image(
            torch.zeros(1, 5, 5, 3, dtype=torch.uint8),
            torch.zeros(1, 5, 5),
            torch.zeros(1, 5, 5, dtype=torch.uint8),
            (2, 2),
        )


def test_observation_policy_takes_the_wire_observation():
    m = tiny_model().eval()
    w = ObservationPolicy(m)
    b = 3
    pose = torch.tensor([[0, 0, 0.1, 1, 0, 0, 0.0]] * b)
    d, s = w(
        torch.zeros(b, 64, 64, 3, dtype=torch.uint8),
        torch.full((b, 64, 64), 0.1),
        torch.zeros(b, 64, 64, dtype=torch.uint8),
        pose,
    )
    assert d.shape == (b, 7) and s.shape == (b, 7) and bool((s > 0).all())


def test_probe_channels_peak_where_the_camera_projects_the_tip_and_its_axis_point():
    """Two blobs at the pinhole projections of the tip and of the point 3 cm along the probe
    axis, at the network's resolution (the 128 px camera image pooled 2 x 2 to 64 px)."""
    from gammapilot.sim_harness.camera import Camera

    cfg = GammaPolicyConfig(input_height=64, input_width=64, probe_channels=True)
    m = GammaPolicy(cfg)
    cam = Camera.from_fov(np.eye(4), fov_deg=60.0, width=128, height=128)
    m.set_camera(cam.K, (128, 128))
    # tip in the camera frame, probe axis (tip z) tilted: a rotation of 0.4 rad about camera y
    a = 0.4
    pose = torch.tensor([[0.02, -0.01, 0.10, np.cos(a / 2), 0.0, np.sin(a / 2), 0.0]])
    axis = np.array([np.sin(a), 0.0, np.cos(a)])
    from gammapilot.contract.pose import quat_to_matrix
    from gammapilot.training.modeling_gamma import quat_z_axis

    q = F.normalize(torch.randn(16, 4, generator=torch.Generator().manual_seed(2)))
    np.testing.assert_allclose(quat_z_axis(q).numpy(), quat_to_matrix(q.numpy())[..., :, 2],
                               atol=1e-6)
    blobs = m.probe(pose)
    assert blobs.shape == (1, 2, 64, 64) and float(blobs.max()) <= 1.0
    for ch, point in enumerate([pose[0, :3].numpy(), pose[0, :3].numpy() + 0.03 * axis]):
        uv, _ = cam.project(point.astype(np.float64))  # identity extrinsics: world = camera
        want = (uv - 0.5) / 2  # pixel centres of the 2 x 2 pooled image
        v, u = np.unravel_index(int(blobs[0, ch].argmax()), (64, 64))
        assert abs(u - want[0]) <= 0.5 and abs(v - want[1]) <= 0.5, (ch, (u, v), want)


def test_probe_channels_need_a_sane_camera():
    m = GammaPolicy(GammaPolicyConfig(input_height=32, input_width=32, probe_channels=True))
    with pytest.raises(ValueError, match="fx, fy > 0"):
        m.set_camera(np.zeros((3, 3)), (64, 64))
    with pytest.raises(ValueError, match="integer multiple"):
        m.set_camera(np.eye(3), (48, 64))
    with pytest.raises(ValueError, match="no probe channels"):
        tiny_model().set_camera(np.eye(3), (32, 32))
    assert "probe.K_net" in m.state_dict() and "probe.grid_u" not in m.state_dict()


def test_the_probe_crop_is_centred_on_the_axis_point_at_a_metric_scale():
    cfg = GammaPolicyConfig(input_height=32, input_width=32, probe_crop_m=0.04)
    m = GammaPolicy(cfg)
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]])  # network-size image
    m.set_camera(K, (32, 32))
    # probe straight down the optical axis, tip 3 cm before the point (0.01, 0, 0.2)
    pose = torch.tensor([[0.01, 0.0, 0.17, 1.0, 0.0, 0.0, 0.0]])
    # the axis point's pixel: u = 40 * 0.01 / 0.2 + 15.5 = 17.5, v = 15.5
    image = torch.zeros(1, 1, 32, 32)
    image[0, 0, 15:17, 17:19] = 1.0  # a 2 x 2 px square around it
    crop = m.probe.crop(image, pose, cfg.probe_crop_m)
    # 4 cm at 0.2 m is 8 px of the image, drawn over 32 px: the square is 8 px wide, centred
    ys, xs = np.nonzero(crop[0, 0].numpy() > 0.5)
    assert abs(xs.mean() - 15.5) < 0.6 and abs(ys.mean() - 15.5) < 0.6
    assert 6 <= xs.max() - xs.min() + 1 <= 9
    # crop jitter (training only): half a half-window to the right, same size -> the square
    # sits 8 px left of the centre
    moved = m.probe.crop(image, pose, cfg.probe_crop_m, jitter=torch.tensor([[0.5, 0.0, 0.0]]))
    ys, xs = np.nonzero(moved[0, 0].numpy() > 0.5)
    assert abs(xs.mean() - 7.5) < 0.6 and abs(ys.mean() - 15.5) < 0.6
    # the policy runs on it end to end
    mean, logvar = m.forward_normalized(torch.rand(2, 5, 32, 32), pose.expand(2, 7))
    assert mean.shape == (2, 7) and torch.isfinite(logvar).all()


def test_coordinate_channels_and_flatten_pooling_change_the_encoder_input_and_output():
    cfg = GammaPolicyConfig(input_height=32, input_width=32, probe_channels=True,
                            coord_channels=True, encoder_pool="flatten",
                            encoder_width_mult=0.125, encoder_depth_mult=0.34)
    m = GammaPolicy(cfg)
    m.set_camera(np.array([[32.0, 0, 15.5], [0, 32.0, 15.5], [0, 0, 1]]), (32, 32))
    assert m.encoder.conv1.in_channels == 5 + 2 + 2
    assert m.encoder.out_features == m.encoder.widths[-1]  # 32 px -> a 1 x 1 final map
    torch.testing.assert_close(m.coords[0, 0, 0], torch.linspace(-1, 1, 32))  # u along a row
    loss, _ = m(batch(hw=32))
    loss.backward()
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="encoder_pool"):
        GammaPolicyConfig(encoder_pool="max")


def test_image_inputs_choose_what_the_encoder_sees():
    torch.manual_seed(0)
    cfg = GammaPolicyConfig(input_height=32, input_width=32, image_inputs=("mask",),
                            encoder_width_mult=0.125, encoder_depth_mult=0.34)
    m = GammaPolicy(cfg).eval()
    assert m.encoder.conv1.in_channels == 1
    b = batch(hw=32)
    other = b["image"].clone()
    other[:, :4] = torch.rand_like(other[:, :4]) * 255  # new RGB and depth, same mask
    with torch.no_grad():
        a, _ = m.forward_normalized(b["image"], b["pose"])
        c, _ = m.forward_normalized(other, b["pose"])
        other[:, 4] = 1 - other[:, 4]
        d, _ = m.forward_normalized(other, b["pose"])
    torch.testing.assert_close(a, c)
    assert (a - d).abs().max() > 1e-4
    with pytest.raises(ValueError, match="image_inputs"):
        GammaPolicyConfig(image_inputs=("rgb", "ir"))


def test_a_crop_can_read_a_finer_image_than_the_network_input():
    cfg = GammaPolicyConfig(input_height=16, input_width=16, probe_channels=True,
                            probe_crop_m=0.04, crop_source_height=32, crop_source_width=32,
                            encoder_width_mult=0.125, encoder_depth_mult=0.34)
    assert cfg.image_hw == (32, 32)
    m = GammaPolicy(cfg)
    K = np.array([[64.0, 0, 31.5], [0, 64.0, 31.5], [0, 0, 1]])  # a 64 px wire image
    m.set_camera(K, (64, 64))
    torch.testing.assert_close(m.probe.K_net[0], torch.tensor([32.0, 0.0, 15.5]))
    obs = ObservationPolicy(m).eval()
    assert obs.out_hw == (32, 32)
    pose = torch.tensor([[0.0, 0.0, 0.17, 1.0, 0.0, 0.0, 0.0]] * 2)
    rgb = torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
    delta, std = obs(rgb, torch.full((2, 64, 64), 0.2), torch.zeros(2, 64, 64, dtype=torch.uint8),
                     pose)
    assert delta.shape == (2, 7) and torch.isfinite(std).all()
    crop = m.probe.crop(torch.rand(2, 1, 32, 32), pose, 0.04, (16, 16))
    assert crop.shape == (2, 1, 16, 16)
    with pytest.raises(ValueError, match="crop_source"):
        GammaPolicyConfig(probe_crop_m=0.04, crop_source_height=32)


def test_an_ensemble_predicts_its_members_mean_and_trains_each_on_its_own_loss():
    torch.manual_seed(0)
    cfg = preset("tiny").policy
    cfg.ensemble_size = 3
    m = build_policy(cfg)
    assert isinstance(m, GammaEnsemble) and len(m.members) == 3 and len(m.encoders()) == 3
    assert all(type(mem) is GammaPolicy and mem.config.ensemble_size == 1 for mem in m.members)
    w = [mem.encoder.conv1.weight for mem in m.members]
    assert (w[0] - w[1]).abs().max() > 1e-3  # independently initialised
    stats = {"image_mean": np.full(5, 3.0), "image_std": np.full(5, 2.0),
             "pose_mean": np.zeros(7), "pose_std": np.ones(7),
             "action_mean": np.full(7, 0.001), "action_std": np.full(7, 0.01)}
    m.set_normalization(stats)
    for mem in m.members:  # the statistics reach every member
        torch.testing.assert_close(mem.action_std, torch.full((7,), 0.01))
    b = batch()
    loss, logs = m(b)
    parts = [mem(b) for mem in m.members]  # train mode: same batch statistics
    want = sum(float(p[0].detach()) for p in parts) / 3
    assert float(loss.detach()) == pytest.approx(want, rel=1e-5)
    assert logs["huber"] == pytest.approx(sum(p[1]["huber"] for p in parts) / 3, rel=1e-5)
    loss.backward()
    assert all(mem.encoder.conv1.weight.grad.abs().sum() > 0 for mem in m.members)
    m.eval()
    with torch.no_grad():
        delta, std = m.predict(b["image"], b["pose"])
        single = [mem.predict(b["image"], b["pose"]) for mem in m.members]
    ds = torch.stack([s[0] for s in single])
    torch.testing.assert_close(delta, ds.mean(0))
    var = torch.stack([s[1] ** 2 for s in single]).mean(0) + ds.var(0, correction=0)
    torch.testing.assert_close(std, var.sqrt())
    assert (std >= torch.stack([s[1] for s in single]).min(0).values - 1e-9).all()


def test_xyz_channels_are_each_pixels_point_relative_to_where_the_probe_looks_in_cm():
    cfg = GammaPolicyConfig(input_height=32, input_width=32, xyz_channels=True,
                            encoder_width_mult=0.125, encoder_depth_mult=0.34)
    m = GammaPolicy(cfg).eval()
    assert m.encoder.conv1.in_channels == 5 + 3
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]])
    m.set_camera(K, (32, 32))
    # probe down the optical axis, looking at (0.01, 0, 0.2); the tissue a plane at z = 0.2 m
    pose = torch.tensor([[0.01, 0.0, 0.17, 1.0, 0.0, 0.0, 0.0]])
    depth = torch.full((1, 32, 32), 0.2)
    depth[0, 0, 0] = 0.0  # no return
    pts = m.probe.points_map(depth, pose)[0]
    # pixel u = 25, v = 5: x = (25 - 15.5) / 40 * 0.2 = 0.0475 m, y = (5 - 15.5) / 40 * 0.2
    # = -0.0525 m; minus the look point (0.01, 0, 0.2) -> (3.75, -5.25, 0) cm
    torch.testing.assert_close(pts[:, 5, 25], torch.tensor([3.75, -5.25, 0.0]), atol=1e-4,
                               rtol=0)
    assert pts[:, 0, 0].abs().max() == 0  # no return: 0
    assert pts[2].abs().max() < 1e-4  # the plane is at the look point's depth
    mean, _ = m.forward_normalized(torch.rand(1, 5, 32, 32) * 0.3, pose)
    assert torch.isfinite(mean).all()


def test_build_policy_gives_one_network_or_an_ensemble_and_each_refuses_the_others_size():
    cfg = preset("tiny").policy
    assert type(build_policy(cfg)) is GammaPolicy
    cfg.ensemble_size = 2
    with pytest.raises(ValueError, match="GammaEnsemble"):
        GammaPolicy(cfg)
    cfg.ensemble_size = 1
    with pytest.raises(ValueError, match="ensemble_size >= 2"):
        GammaEnsemble(cfg)


@pytest.mark.parametrize("members", [1, 3])
def test_loss_and_prediction_are_forward_and_predict_all_from_one_forward(members):
    """Validation's call: the same (loss, logs) as `forward` and the same (delta, std, done) as
    `predict_all` (an ensemble's mixture), each member's network run once."""
    torch.manual_seed(0)
    cfg = preset("tiny").policy
    cfg.ensemble_size, cfg.stop_head = members, True
    m = build_policy(cfg).eval()
    stats = {"image_mean": np.full(5, 3.0), "image_std": np.full(5, 2.0),
             "pose_mean": np.zeros(7), "pose_std": np.ones(7),
             "action_mean": np.full(7, 0.001), "action_std": np.full(7, 0.01)}
    m.set_normalization(stats)
    b = {**batch(), "done": torch.tensor([0.0, 1.0, 0.0, 1.0])}
    calls = []
    for enc in m.encoders():
        enc.register_forward_hook(lambda *_: calls.append(1))
    with torch.no_grad():
        loss, logs, (delta, std, done) = m.loss_and_prediction(b)
        assert len(calls) == members
        want_loss, want_logs = m(b)
        want = m.predict_all(b["image"], b["pose"])
    assert float(loss) == float(want_loss) and logs == want_logs
    for got, ref in zip((delta, std, done), want, strict=True):
        torch.testing.assert_close(got, ref, rtol=0, atol=0)
