"""Expert steps 3-4 on an analytic wavy surface: standoff, perpendicularity, speed, no spin."""

import numpy as np
import pytest

from gammapilot.contract.pose import quat_angle, quat_rotate
from gammapilot.sim_harness.expert import (
    ExpertConfig,
    PathOffTissueError,
    ScanPlane,
    plan_path,
)
from gammapilot.sim_harness.planner import coverage_path, sample_target_area


class WavySurface:
    """z = a sin(kx x) cos(ky y) over |x|, |y| < half: relief of 2a with analytic normals."""

    def __init__(self, a=0.01, kx=40.0, ky=30.0, half=0.075):
        self.a, self.kx, self.ky, self.half = a, kx, ky, half

    def height(self, xy):
        x, y = xy[..., 0], xy[..., 1]
        return self.a * np.sin(self.kx * x) * np.cos(self.ky * y)

    def normal(self, xy):
        x, y = xy[..., 0], xy[..., 1]
        dzdx = self.a * self.kx * np.cos(self.kx * x) * np.cos(self.ky * y)
        dzdy = -self.a * self.ky * np.sin(self.kx * x) * np.sin(self.ky * y)
        n = np.stack([-dzdx, -dzdy, np.ones_like(x)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def project_down(self, xy):
        xy = np.asarray(xy, float)
        pts = np.concatenate([xy, self.height(xy)[..., None]], axis=-1)
        hit = np.all(np.abs(xy) < self.half, axis=-1)
        return pts, self.normal(xy), hit


def top_down_camera(yaw):
    # Camera looking straight down, image x axis turned by `yaw` about the vertical.
    c, s = np.cos(yaw), np.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = [0, 0, 0.15]
    return T


def planned(seed=0, yaw=0.3, **cfg):
    rng = np.random.default_rng(seed)
    plane = ScanPlane.from_camera(top_down_camera(yaw), np.zeros(2))
    poly = sample_target_area(rng, np.zeros(2))
    return plane, plan_path(coverage_path(poly), plane, WavySurface(), ExpertConfig(**cfg))


def test_scan_plane_follows_the_image_axes():
    plane = ScanPlane.from_camera(top_down_camera(0.0), np.array([0.1, 0.2]))
    assert np.allclose(plane.u_axis, [1, 0]) and np.allclose(plane.v_axis, [0, -1])
    # Image y (down) of a top-down camera with x = world x is world -y.
    T = top_down_camera(0.0)
    assert np.allclose(T[:2, 1], plane.v_axis)
    uv = np.array([[0.01, -0.02]])
    assert np.allclose(plane.to_uv(plane.to_world_xy(uv)), uv)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tip_is_3cm_along_the_normal_and_perpendicular(seed):
    _, path = planned(seed)
    surf = WavySurface()
    off = path.pose_world[:, :3] - path.surface_world
    assert np.all(np.abs(np.linalg.norm(off, axis=1) - 0.03) < 1e-3)
    axis = quat_rotate(path.pose_world[:, 3:], np.array([0.0, 0.0, 1.0]))
    true_normal = surf.normal(path.surface_world[:, :2])
    angle = np.degrees(np.arccos(np.clip(np.sum(-axis * true_normal, axis=1), -1, 1)))
    assert angle.max() < 1.0, angle.max()


def test_constant_speed_and_bounded_angular_rate():
    _, path = planned(0, speed_m_s=0.01, control_rate_hz=10.0)
    dt = np.diff(path.time_s)
    speed = np.linalg.norm(np.diff(path.pose_world[:, :3], axis=0), axis=1) / dt
    assert np.all(speed <= 0.01 * 1.02)
    assert np.median(speed) == pytest.approx(0.01, rel=0.05)
    rate = quat_angle(path.pose_world[1:, 3:], path.pose_world[:-1, 3:]) / dt
    assert rate.max() <= np.radians(20.0) * 1.05
    assert np.allclose(dt[:-1], 0.1)


def test_probe_does_not_spin_about_its_axis():
    plane, path = planned(1)
    x_axis = quat_rotate(path.pose_world[:, 3:], np.array([1.0, 0.0, 0.0]))
    heading = np.array([*plane.u_axis, 0.0])
    # The tip's x axis stays within the surface tilt of the fixed heading.
    assert np.degrees(np.arccos(np.clip(x_axis @ heading, -1, 1))).max() < 25.0
    assert np.all(np.sum(path.pose_world[1:, 3:] * path.pose_world[:-1, 3:], axis=1) > 0)


def test_path_off_the_tissue_is_refused():
    plane = ScanPlane.from_camera(top_down_camera(0.0), np.array([0.07, 0.0]))
    rng = np.random.default_rng(0)
    poly = sample_target_area(rng, np.zeros(2))
    with pytest.raises(PathOffTissueError, match="miss the tissue"):
        plan_path(coverage_path(poly), plane, WavySurface())
