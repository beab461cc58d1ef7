"""Property tests of contract.pose: conventions, frames, deltas and the paper's errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gammapilot.contract import pose as P

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def unit_quats(draw, n=None):
    shape = (4,) if n is None else (n, 4)
    q = draw(arrays(np.float64, shape, elements=finite))
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(norm < 1e-3, np.array([1.0, 0, 0, 0]), q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@st.composite
def poses(draw, n=None):
    shape = (3,) if n is None else (n, 3)
    pos = draw(arrays(np.float64, shape, elements=st.floats(-2, 2, allow_nan=False)))
    return np.concatenate([pos, draw(unit_quats(n))], axis=-1)


def test_scalar_last_round_trip_and_order():
    q_wxyz = np.array([0.5, 0.1, 0.2, 0.3])
    assert np.allclose(P.quat_wxyz_to_xyzw(q_wxyz), [0.1, 0.2, 0.3, 0.5])
    assert np.allclose(P.quat_xyzw_to_wxyz(P.quat_wxyz_to_xyzw(q_wxyz)), q_wxyz)
    pos, q_xyzw = P.pose_to_pos_quat_xyzw(P.pose_from_pos_quat_xyzw([1, 2, 3], [0, 0, 0, 1]))
    assert np.allclose(pos, [1, 2, 3]) and np.allclose(q_xyzw, [0, 0, 0, 1])


def test_quat_to_matrix_matches_a_known_rotation():
    # 90 degrees about z maps x to y.
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(P.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(P.quat_rotate(q, [1, 0, 0]), [0, 1, 0])


@given(unit_quats(n=8))
def test_matrix_quat_round_trip(q):
    R = P.quat_to_matrix(q)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-9)
    q2 = P.matrix_to_quat(R)
    assert np.all(P.quat_angle(q, q2) < 1e-6)


@given(poses(), poses())
def test_change_frame_round_trips(pose_b, pose_a_b):
    T_a_b = P.pose_to_matrix(pose_a_b)
    pose_a = P.change_frame(pose_b, T_a_b)
    back = P.change_frame(pose_a, np.linalg.inv(T_a_b))
    assert np.allclose(back[:3], pose_b[:3], atol=1e-9)
    assert P.quat_angle(back[3:], pose_b[3:]) < 1e-6
    # The 7-vector form of the transform gives the same orientation as the matrix form.
    via_pose = P.change_frame(pose_b, pose_a_b)
    assert np.allclose(via_pose[:3], pose_a[:3], atol=1e-9)
    assert P.quat_angle(via_pose[3:], pose_a[3:]) < 1e-6
    # And it agrees with multiplying homogeneous matrices.
    assert np.allclose(P.pose_to_matrix(pose_a), T_a_b @ P.pose_to_matrix(pose_b), atol=1e-9)


@given(poses())
def test_inverse_composes_to_identity(p):
    ident = P.pose_compose(p, P.pose_inverse(p))
    assert np.allclose(ident[:3], 0, atol=1e-9)
    assert P.quat_angle(ident[3:], [1, 0, 0, 0]) < 1e-6


@given(poses(n=12), st.integers(1, 15))
@settings(max_examples=60)
def test_delta_then_apply_returns_pose_n_steps_ahead(traj, n):
    traj = P.make_continuous(traj)
    d = P.n_step_delta(traj, n)
    ahead = P.apply_delta(traj, d)
    idx = np.minimum(np.arange(len(traj)) + n, len(traj) - 1)
    assert np.allclose(ahead[:, :3], traj[idx, :3], atol=1e-9)
    assert np.all(P.quat_angle(ahead[:, 3:], traj[idx, 3:]) < 1e-6)
    # Past the end the last pose is repeated: the final deltas ask for no motion.
    assert np.allclose(d[-1], 0.0)


def test_n_step_delta_ignores_quaternion_sign_flips():
    q = np.array([1.0, 0, 0, 0])
    traj = np.array([[0, 0, 0, *q], [0.01, 0, 0, *(-q)], [0.02, 0, 0, *q]])
    d = P.n_step_delta(traj, 1)
    assert np.allclose(d[:, 3:], 0.0)
    assert np.allclose(d[:, 0], [0.01, 0.01, 0.0])


def test_n_step_delta_rejects_bad_horizon():
    with pytest.raises(ValueError, match="horizon"):
        P.n_step_delta(np.zeros((3, 7)) + [0, 0, 0, 1, 0, 0, 0], 0)


@given(unit_quats(n=6))
def test_make_continuous_keeps_orientation_and_has_no_negative_neighbours(q):
    signs = np.where(np.arange(6) % 2 == 0, 1.0, -1.0)[:, None]
    c = P.make_continuous(q * signs)
    assert np.all(np.sum(c[1:] * c[:-1], axis=-1) >= 0)
    assert np.all(P.quat_angle(c, q) < 1e-6)


@given(poses(), unit_quats())
def test_angle_error_zero_for_equal_and_sign_flipped(p, q):
    dq = q - p[3:]
    d = np.concatenate([[0.01, 0, 0], dq])
    assert P.angle_error(p, d, d) < 1e-6
    d_flip = np.concatenate([[0.01, 0, 0], -q - p[3:]])  # same orientation, other sign
    assert P.angle_error(p, d, d_flip) < 1e-6


@given(poses(), unit_quats(), unit_quats())
def test_angle_error_symmetric_and_in_range(p, q1, q2):
    d1 = np.concatenate([[0, 0, 0], q1 - p[3:]])
    d2 = np.concatenate([[0, 0, 0], q2 - p[3:]])
    e12, e21 = P.angle_error(p, d1, d2), P.angle_error(p, d2, d1)
    assert abs(e12 - e21) < 1e-9
    assert 0.0 <= np.degrees(e12) <= 180.0 + 1e-9


def test_angle_error_known_value():
    p = np.array([0, 0, 0, 1.0, 0, 0, 0])
    half = np.radians(30) / 2
    q30 = np.array([np.cos(half), 0, 0, np.sin(half)])
    d_true = np.zeros(7)
    d_pred = np.concatenate([[0, 0, 0], q30 - p[3:]])
    assert np.isclose(np.degrees(P.angle_error(p, d_pred, d_true)), 30.0)
    assert np.isclose(P.distance_error(np.array([0.03, 0.04, 0, 0, 0, 0, 0]), d_true), 0.05)


@given(unit_quats(), unit_quats(), st.floats(0, 1))
def test_slerp_endpoints_and_constant_rate(q0, q1, s):
    assert P.quat_angle(P.quat_slerp(q0, q1, 0.0), q0) < 1e-6
    assert P.quat_angle(P.quat_slerp(q0, q1, 1.0), q1) < 1e-6
    total = P.quat_angle(q0, q1)
    assert abs(P.quat_angle(q0, P.quat_slerp(q0, q1, s)) - s * total) < 1e-5


def test_wrong_shapes_are_named():
    with pytest.raises(ValueError, match="pose"):
        P.pose_to_matrix(np.zeros(6))
    with pytest.raises(ValueError, match="zero norm"):
        P.quat_normalize(np.zeros(4))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_one_quaternion_takes_the_short_path_to_the_same_bits(dtype):
    """quat_to_matrix and quat_multiply build one quaternion's result without stacking (the
    closed loop's every tick); the values are the batch path's, bit for bit."""
    rng = np.random.default_rng(0)
    q1 = rng.normal(size=(500, 4)).astype(dtype)
    q2 = rng.normal(size=(500, 4)).astype(dtype)
    batch_R, batch_q = P.quat_to_matrix(q1), P.quat_multiply(q1, q2)
    for i in range(len(q1)):
        R = P.quat_to_matrix(q1[i])
        q = P.quat_multiply(q1[i], q2[i])
        assert R.dtype == batch_R.dtype and R.shape == (3, 3)
        assert q.dtype == batch_q.dtype and q.shape == (4,)
        assert R.tobytes() == batch_R[i].tobytes()
        assert q.tobytes() == batch_q[i].tobytes()
