"""How the probe stands on the tissue: the in-graph tilt features (ProbeChannels.tilt) against
analytic planes, and the pose-noise augmentation (dataset.perturb_pose) that teaches the way
back to perpendicular."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gammapilot.contract.pose import quat_angle
from gammapilot.training.configuration_gamma import AugmentConfig, GammaPolicyConfig
from gammapilot.training.dataset import miscalibrate, perturb_pose
from gammapilot.training.modeling_gamma import ProbeChannels

SIZE = 64


def probe() -> ProbeChannels:
    p = ProbeChannels(SIZE, SIZE, 1.5, 0.03)
    p.set_camera(np.array([[SIZE, 0, (SIZE - 1) / 2], [0, SIZE, (SIZE - 1) / 2], [0, 0, 1.0]]),
                 (SIZE, SIZE))
    return p


def plane_depth(p: ProbeChannels, normal: np.ndarray, z0: float = 0.15) -> torch.Tensor:
    """Depth [1, h, w] of the plane through (0, 0, z0) with unit `normal` (camera frame)."""
    K = p.K_net.numpy()
    u, v = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)])
    # points t * ray on the plane: n . (t ray - p0) = 0
    t = normal[2] * z0 / np.tensordot(normal, ray, axes=1)
    return torch.tensor(t, dtype=torch.float32)[None]


def quat_from_axis(axis: np.ndarray) -> np.ndarray:
    """A (w, x, y, z) quaternion whose z axis is `axis` (shortest turn from +z)."""
    z = np.array([0.0, 0.0, 1.0])
    c = np.cross(z, axis)
    q = np.array([1.0 + float(z @ axis), *c])
    return q / np.linalg.norm(q)


def pose_looking_at(point: np.ndarray, axis: np.ndarray, reach: float = 0.03) -> torch.Tensor:
    tip = point - reach * axis
    return torch.tensor(np.concatenate([tip, quat_from_axis(axis)]), dtype=torch.float32)[None]


@pytest.mark.parametrize("slope_deg", [0.0, 25.0])
def test_tilt_is_zero_perpendicular_and_the_turned_angle_otherwise(slope_deg):
    p = probe()
    s = math.radians(slope_deg)
    n = np.array([0.0, math.sin(s), math.cos(s)])  # into the tissue (away from the camera)
    depth = plane_depth(p, n)
    hit = np.array([0.0, 0.0, 0.15])
    f = p.tilt(depth, pose_looking_at(hit, n), 0.005)[0]
    assert f.shape == (10,)
    np.testing.assert_allclose(f[:3].numpy(), n, atol=2e-3)
    assert float(f[9]) == pytest.approx(1.0, abs=1e-4)
    assert float(f[6:9].norm()) < 1e-2
    # the probe turned by 20 deg about the camera's x axis, still looking at the same point
    a = math.radians(20.0)
    axis = np.array([0.0, math.sin(s + a), math.cos(s + a)])
    f = p.tilt(depth, pose_looking_at(hit, axis), 0.005)[0]
    assert math.degrees(math.acos(float(f[9]))) == pytest.approx(20.0, abs=0.5)
    np.testing.assert_allclose(f[3:6].numpy(), axis, atol=1e-5)
    # the cross product axis x normal: sin(20 deg) along +x, the turn that brings the axis
    # back onto the normal (right-handed, by the 20 deg)
    np.testing.assert_allclose(f[6:9].numpy(), [math.sin(a), 0.0, 0.0], atol=1e-2)


def test_without_depth_near_the_look_point_the_tilt_reads_zero():
    p = probe()
    depth = torch.zeros(1, SIZE, SIZE)
    axis = np.array([0.0, math.sin(0.3), math.cos(0.3)])
    f = p.tilt(depth, pose_looking_at(np.array([0.0, 0.0, 0.15]), axis), 0.005)[0]
    np.testing.assert_allclose(f[:3].numpy(), f[3:6].numpy(), atol=1e-6)
    assert float(f[9]) == pytest.approx(1.0, abs=1e-6)


def _poses(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    pos = torch.rand(n, 3, generator=g) * 0.1
    q = torch.randn(n, 4, generator=g)
    q = q / q.norm(dim=1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    action = torch.randn(n, 7, generator=g) * 0.005
    return torch.cat([pos, q], dim=1), action


def test_pose_noise_turns_and_shifts_within_bounds_and_keeps_the_target():
    pose, action = _poses(4000)
    cfg = AugmentConfig(pose_tilt_deg=25.0, pose_shift_m=0.003, pose_noise_p=0.5)
    out = perturb_pose(pose, action, cfg, torch.Generator().manual_seed(0))
    # the same target pose: new pose + new label = old pose + old label
    torch.testing.assert_close(out["pose"] + out["action"], pose + action, atol=1e-6, rtol=0)
    turned = np.degrees(quat_angle(pose[:, 3:].double().numpy(),
                                   out["pose"][:, 3:].double().numpy()))
    shift = (out["pose"][:, :3] - pose[:, :3]).abs().amax(dim=1).numpy()
    moved = turned > 1e-3
    assert 0.45 < moved.mean() < 0.55  # pose_noise_p of the samples
    assert turned.max() <= 25.0 + 1e-3 and turned[moved].mean() == pytest.approx(12.5, abs=0.7)
    assert shift.max() <= 0.003 + 1e-7 and (shift[~moved] == 0).all()
    # unit quaternions on the pose's side of the sign
    norms = out["pose"][:, 3:].norm(dim=1)
    torch.testing.assert_close(norms, torch.ones_like(norms), atol=1e-5, rtol=0)
    assert ((out["pose"][:, 3:] * pose[:, 3:]).sum(1) > 0).all()
    # no noise asked: nothing moves
    same = perturb_pose(pose, action, AugmentConfig(pose_tilt_deg=25.0, pose_noise_p=0.0),
                        torch.Generator().manual_seed(0))
    torch.testing.assert_close(same["pose"], pose)


def test_calibration_error_moves_every_pose_rigidly_and_the_label_with_the_target():
    pose, action = _poses(3000)
    g = torch.Generator().manual_seed(1)
    history = pose[:, None] + torch.randn(3000, 4, 7, generator=g) * 0.01
    history[..., 3:] = history[..., 3:] / history[..., 3:].norm(dim=-1, keepdim=True)
    cfg = AugmentConfig(calib_mm=5.0, calib_deg=1.0, calib_p=0.5)
    out = miscalibrate(pose.double(), action.double(), history.double(), cfg,
                       torch.Generator().manual_seed(0))
    new, hist = out["pose"], out["history"]
    # one rigid motion per sample: distances between the pose and its past poses are kept
    hist0, pose0, act0 = history.double(), pose.double(), action.double()
    d_old = (hist0[..., :3] - pose0[:, None, :3]).norm(dim=-1)
    d_new = (hist[..., :3] - new[:, None, :3]).norm(dim=-1)
    torch.testing.assert_close(d_new, d_old, atol=1e-12, rtol=0)
    turned = np.degrees(quat_angle(pose0[:, 3:].numpy(), new[:, 3:].numpy()))
    moved = (new != pose0).any(dim=1).numpy()
    assert 0.45 < moved.mean() < 0.55 and turned.max() <= 1.0 + 1e-6
    # the label still reaches the same point of the tissue, told in the moved frame: the
    # target (pose + label) moved with the past poses (the same distances to each) and keeps
    # its turn from the pose
    target0, target = pose0 + act0, new + out["action"]
    torch.testing.assert_close((hist[..., :3] - target[:, None, :3]).norm(dim=-1),
                               (hist0[..., :3] - target0[:, None, :3]).norm(dim=-1),
                               atol=1e-12, rtol=0)
    np.testing.assert_allclose(quat_angle(new[:, 3:].numpy(), target[:, 3:].numpy()),
                               quat_angle(pose0[:, 3:].numpy(), target0[:, 3:].numpy()),
                               atol=1e-7)
    # a sample left alone keeps its pose, past poses and label exactly
    keep = torch.from_numpy(~moved)
    torch.testing.assert_close(new[keep], pose0[keep])
    torch.testing.assert_close(out["action"][keep], act0[keep])
    torch.testing.assert_close(hist[keep], hist0[keep])
    # the shift: up to calib_mm beyond what the turn about the camera's origin moves
    assert (new[:, :3] - pose0[:, :3]).norm(dim=1).max() <= 0.005 + np.radians(1.0) * (
        pose0[:, :3].norm(dim=1).max()) + 1e-9


def test_bad_pose_noise_and_tilt_settings_name_the_setting():
    with pytest.raises(ValueError, match="pose_tilt_deg"):
        AugmentConfig(pose_tilt_deg=120.0)
    with pytest.raises(ValueError, match="pose_noise_p"):
        AugmentConfig(pose_noise_p=1.5)
    with pytest.raises(ValueError, match="tilt_window_m"):
        GammaPolicyConfig(tilt_input=True, tilt_window_m=0.0)
    assert GammaPolicyConfig(tilt_input=True).needs_camera
