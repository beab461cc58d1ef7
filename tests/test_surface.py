"""The probe kept perpendicular by the client (`ScanPolicyConfig.orientation="surface"`, or
within a tilt limit: "limit"): the
surface normal fitted to a depth image (contract.surface) against analytic planes, the turn
that puts the probe axis on it, and the step rule that uses them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gammapilot.client.scan_policy import Guess, ScanPolicy, ScanPolicyConfig
from gammapilot.contract.pose import apply_delta, quat_multiply, quat_to_matrix
from gammapilot.contract.spec import PolicySpec
from gammapilot.contract.surface import surface_normal, turn_onto
from gammapilot.sim_harness.rollout import ExpertPolicy

SIZE = 128
K = np.array([[110.0, 0.0, 63.5], [0.0, 110.0, 63.5], [0.0, 0.0, 1.0]])


def plane_depth(normal: np.ndarray, z0: float = 0.15) -> np.ndarray:
    """Depth [h, w] of the plane through (0, 0, z0) with unit `normal` (camera frame)."""
    u, v = np.meshgrid(np.arange(SIZE, dtype=float), np.arange(SIZE, dtype=float))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)])
    return (normal[2] * z0 / np.tensordot(normal, ray, axes=1)).astype(np.float32)


def axis_quat(axis: np.ndarray) -> np.ndarray:
    z = np.array([0.0, 0.0, 1.0])
    q = np.array([1.0 + float(z @ axis), *np.cross(z, axis)])
    return q / np.linalg.norm(q)


def normal_of(deg: float) -> np.ndarray:
    s = math.radians(deg)
    return np.array([0.0, math.sin(s), math.cos(s)])


@pytest.mark.parametrize("slope_deg", [0.0, 30.0])
def test_the_fitted_normal_is_the_planes(slope_deg):
    n = normal_of(slope_deg)
    got = surface_normal(plane_depth(n), K, np.array([0.0, 0.0, 0.15]))
    np.testing.assert_allclose(got, n, atol=1e-4)
    # no depth return near the point: no normal
    assert surface_normal(np.zeros((SIZE, SIZE)), K, np.array([0.0, 0.0, 0.15])) is None


def test_turn_onto_puts_the_axis_on_the_normal_and_keeps_the_roll():
    n = normal_of(25.0)
    roll = np.array([math.cos(0.4), 0.0, 0.0, math.sin(0.4)])  # 46 deg about the probe axis
    tilted = quat_multiply(axis_quat(normal_of(-10.0)), roll)
    q = turn_onto(tilted, n)
    R, R0 = quat_to_matrix(q), quat_to_matrix(tilted)
    np.testing.assert_allclose(R[:, 2], n, atol=1e-9)
    # the smallest turn: about the camera's x axis only (both axes lie in the y-z plane), by
    # the 35 deg between them; the roll about the probe axis rides along
    turn = R @ R0.T
    np.testing.assert_allclose(turn[:, 0], [1.0, 0.0, 0.0], atol=1e-9)
    assert math.degrees(math.acos((np.trace(turn) - 1) / 2)) == pytest.approx(35.0)
    assert q @ tilted > 0  # on the input's side of the sign
    # within a limit: turned only as far as the limit, about the same axis; unchanged inside it
    q10 = turn_onto(tilted, n, math.radians(10.0))
    assert math.degrees(math.acos(quat_to_matrix(q10)[:, 2] @ n)) == pytest.approx(10.0)
    turn10 = quat_to_matrix(q10) @ R0.T
    np.testing.assert_allclose(turn10[:, 0], [1.0, 0.0, 0.0], atol=1e-9)
    assert math.degrees(math.acos((np.trace(turn10) - 1) / 2)) == pytest.approx(25.0)
    np.testing.assert_allclose(turn_onto(tilted, n, math.radians(40.0)), tilted)


class Still(ScanPolicy):
    """Moves 1 cm along x over N ticks and wants no rotation."""

    def predict(self, obs):
        return Guess(np.array([0.01, 0, 0, 0, 0, 0, 0.0]))


def _obs(pose, depth):
    return {"rgb": np.zeros((SIZE, SIZE, 3), np.uint8), "depth": depth,
            "mask": np.zeros((SIZE, SIZE), np.uint8), "pose": pose.astype(np.float32)}


def test_the_surface_rule_turns_the_target_orientation_onto_the_normal():
    n = normal_of(20.0)
    depth = plane_depth(n)
    spec = PolicySpec(camera_K=K.tolist(), standoff_m=0.03)
    axis = normal_of(0.0)  # looking straight ahead: 20 deg off the surface normal
    pose = np.concatenate([np.array([0.0, 0.0, 0.15]) - 0.03 * axis, axis_quat(axis)])
    policy = Still(spec, ScanPolicyConfig(orientation="surface"))
    policy.reset()
    a = policy.select_action(_obs(pose, depth))
    np.testing.assert_allclose(a.delta[:3], [0.01, 0, 0])  # translation as predicted
    target = apply_delta(pose, a.delta)
    np.testing.assert_allclose(quat_to_matrix(target[3:])[:, 2], n, atol=1e-3)
    # the step is 1/N of it; the model's own rule leaves the tilt alone
    np.testing.assert_allclose(a.step, a.delta / spec.action_horizon)
    plain = Still(spec)
    plain.reset()
    np.testing.assert_allclose(plain.select_action(_obs(pose, depth)).delta[3:], 0.0)
    # no depth where the probe looks: the model's rotation stands
    policy.reset()
    a = policy.select_action(_obs(pose, np.zeros_like(depth)))
    np.testing.assert_allclose(a.delta[3:], 0.0)


@pytest.mark.parametrize("lean_deg, want_deg", [(20.0, 12.0), (8.0, 8.0)])
def test_the_limit_rule_turns_back_only_what_leans_past_the_limit(lean_deg, want_deg):
    n = normal_of(lean_deg)
    depth = plane_depth(n)
    spec = PolicySpec(camera_K=K.tolist(), standoff_m=0.03)
    axis = normal_of(0.0)
    pose = np.concatenate([np.array([0.0, 0.0, 0.15]) - 0.03 * axis, axis_quat(axis)])
    policy = Still(spec, ScanPolicyConfig(orientation="limit", tilt_limit_deg=12.0))
    policy.reset()
    a = policy.select_action(_obs(pose, depth))
    target = apply_delta(pose, a.delta)
    lean = math.degrees(math.acos(np.clip(quat_to_matrix(target[3:])[:, 2] @ n, -1, 1)))
    assert lean == pytest.approx(want_deg, abs=0.05)
    np.testing.assert_allclose(a.delta[:3], [0.01, 0, 0])
    with pytest.raises(ValueError, match="tilt_limit_deg"):
        ScanPolicyConfig(orientation="limit", tilt_limit_deg=0.0)


def test_the_surface_rule_needs_the_camera_and_the_expert_keeps_its_plan():
    for orientation in ("surface", "limit"):
        with pytest.raises(ValueError, match="needs the camera K"):
            Still(PolicySpec(), ScanPolicyConfig(orientation=orientation))
    with pytest.raises(ValueError, match="orientation"):
        ScanPolicyConfig(orientation="normal")
    expert = ExpertPolicy(10, ScanPolicyConfig(orientation="surface", stop_rule="done"))
    assert expert.config.orientation == "policy" and expert.config.stop_rule == "done"
