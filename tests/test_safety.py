"""The safety filter on a flat tissue at z = 0 (no pybullet, no rendering): step and rotation
limits, workspace bounds and height, the 1 cm standoff."""

import math

import numpy as np
import pytest

from gammapilot.contract.pose import quat_angle
from gammapilot.sim_harness.safety import Clamps, SafetyConfig, SafetyFilter, limit_step

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # tip z axis along world -z: the probe points down


class FlatTissue:
    """The plane z = 0 over x, y in [-0.05, 0.05]."""

    def project_down(self, xy, normals=True):
        xy = np.atleast_2d(xy)
        hit = np.all(np.abs(xy) <= 0.05, axis=1)
        pts = np.column_stack([xy, np.zeros(len(xy))])
        pts[~hit] = np.nan
        nrm = np.tile([0.0, 0.0, 1.0] if normals else [np.nan] * 3, (len(xy), 1))
        return pts, nrm, hit

    def standoff(self, pose):
        axis_z = -1.0 if np.allclose(np.abs(pose[3:]), DOWN) else 0.0  # only the two tested
        if axis_z == 0.0 or not np.all(np.abs(pose[:2]) <= 0.05):
            return float("nan")
        return float(pose[2])


BOUNDS = np.array([[-0.05, -0.05, -0.01], [0.05, 0.05, 0.01]])


def make(**kw):
    return SafetyFilter(SafetyConfig(**kw), FlatTissue(), BOUNDS)


def pose(x, y, z, q=DOWN):
    return np.array([x, y, z, *q], float)


def test_a_small_step_passes_unchanged():
    now = pose(0, 0, 0.03)
    out, clamps = make().filter(now, pose(0.002, 0, 0.03))
    assert np.allclose(out, pose(0.002, 0, 0.03)) and clamps == Clamps()


def test_a_long_step_is_cut_to_max_step_along_its_direction():
    out, clamps = make().filter(pose(0, 0, 0.03), pose(0.03, 0.04, 0.03))
    assert np.linalg.norm(out[:3] - [0, 0, 0.03]) == pytest.approx(0.005)
    assert np.allclose(out[:2] / np.linalg.norm(out[:2]), [0.6, 0.8]) and clamps.step


def test_a_large_turn_is_limited_to_max_step_rad():
    half = math.radians(10) / 2
    turned = np.array([0.0, math.cos(half), math.sin(half), 0.0])  # DOWN turned 10 degrees
    out, clamped = limit_step(pose(0, 0, 0.03), pose(0, 0, 0.03, turned), 1.0, math.radians(3))
    assert clamped and float(quat_angle(DOWN, out[3:])) == pytest.approx(math.radians(3))


def test_the_workspace_holds_x_y_within_margin_and_the_height():
    f = make()
    out, ws = f.limit_workspace(pose(0.2, -0.2, 0.03))
    assert ws and np.allclose(out[:2], [0.06, -0.06])
    out, ws = f.limit_workspace(pose(0.0, 0.0, 0.3))
    assert ws and out[2] == pytest.approx(0.08)
    _, ws = f.limit_workspace(pose(0.01, 0.01, 0.03))
    assert not ws


def test_the_probe_is_backed_off_to_1cm_along_its_axis():
    out, clamps = make().filter(pose(0, 0, 0.012), pose(0, 0, 0.004))
    assert clamps.standoff and out[2] == pytest.approx(0.01)
    out, backed = make().limit_standoff(pose(0, 0, -0.003))  # a tip inside reads negative
    assert backed and out[2] == pytest.approx(0.01)


def test_where_the_axis_misses_the_standoff_is_the_vertical_distance():
    level = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0])  # axis horizontal: misses
    out, backed = make().limit_standoff(pose(0.0, 0.0, 0.005, level))
    assert backed and out[2] == pytest.approx(0.005) and out[0] != 0.0  # moved along its axis
    _, backed = make().limit_standoff(pose(0.0, 0.0, 0.02, level))
    assert not backed


def test_config_refuses_a_standoff_under_1cm_and_nonpositive_limits():
    with pytest.raises(ValueError, match="1 cm"):
        SafetyConfig(min_standoff_m=0.009)
    with pytest.raises(ValueError, match="max_step_m"):
        SafetyConfig(max_step_m=0.0)
