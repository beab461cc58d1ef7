"""Pose math shared by every room: layout, quaternion conventions, frames, N-step deltas, errors.

A pose is the 7-vector p = (x, y, z, qw, qx, qy, qz): position in metres, unit quaternion
scalar-first. Every function is pure and vectorised over leading axes of numpy arrays. pybullet
and Pinocchio store quaternions scalar-last (x, y, z, w); convert with the two functions here and
nowhere else.

Quaternion and rotation-matrix conversions are written out rather than taken from scipy because
the contract may depend on numpy alone (the service image carries it), and they are a few lines.
"""

from __future__ import annotations

import numpy as np

POSE_DIM = 7
POSE_LAYOUT = ("x", "y", "z", "qw", "qx", "qy", "qz")


def _as_float(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    return a if np.issubdtype(a.dtype, np.floating) else a.astype(np.float64)


def _check_last(a: np.ndarray, n: int, name: str) -> None:
    if a.shape[-1:] != (n,):
        raise ValueError(f"{name}: expected last axis of size {n}, got shape {a.shape}")


# --- quaternion conventions -----------------------------------------------------------------


def quat_xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Convert scalar-last (pybullet, Pinocchio) quaternions to scalar-first (this project).

    Args:
        q_xyzw: Quaternions [..., 4] as (qx, qy, qz, qw).
    """
    q = _as_float(q_xyzw)
    _check_last(q, 4, "q_xyzw")
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Convert scalar-first (this project) quaternions to scalar-last (pybullet, Pinocchio).

    Args:
        q_wxyz: Quaternions [..., 4] as (qw, qx, qy, qz).
    """
    q = _as_float(q_wxyz)
    _check_last(q, 4, "q_wxyz")
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def pose_from_pos_quat_xyzw(pos_m: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Build p = (x, y, z, qw, qx, qy, qz) from a position and a scalar-last quaternion.

    Args:
        pos_m: Positions [..., 3] [m].
        q_xyzw: Quaternions [..., 4], scalar-last (pybullet's order).
    """
    pos = _as_float(pos_m)
    _check_last(pos, 3, "pos_m")
    return np.concatenate([pos, quat_xyzw_to_wxyz(q_xyzw)], axis=-1)


def pose_to_pos_quat_xyzw(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a pose into a position [m] and a scalar-last quaternion (pybullet's order).

    Args:
        pose: Poses [..., 7] (x, y, z [m], qw, qx, qy, qz).
    """
    p = _as_float(pose)
    _check_last(p, POSE_DIM, "pose")
    return p[..., :3].copy(), quat_wxyz_to_xyzw(p[..., 3:])


# --- quaternion algebra (scalar-first) ------------------------------------------------------


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Return unit quaternions along the last axis; raise ValueError on a zero-norm one."""
    q = _as_float(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("quaternion with zero norm cannot be normalised")
    return q / n


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Return the conjugate (the inverse of a unit quaternion), scalar-first."""
    q = _as_float(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Return the Hamilton product q1 * q2 (q2 first, then q1), scalar-first, broadcasting."""
    q1, q2 = _as_float(q1), _as_float(q2)
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    parts = [
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ]
    if q1.shape == q2.shape == (4,):  # one quaternion each (the closed loop, every tick):
        return np.array(parts)  # the same products of scalars, without stack's overhead
    return np.stack(parts, axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v [..., 3] by unit quaternions q [..., 4] (scalar-first)."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), _as_float(v))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Return rotation matrices [..., 3, 3] of quaternions [..., 4] (scalar-first, normalised)."""
    q = quat_normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    if q.shape == (4,):  # one quaternion (the closed loop, every tick): the same scalars
        return np.array(rows)
    return np.stack([np.stack(r, -1) for r in rows], axis=-2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Return unit quaternions [..., 4] (scalar-first, qw >= 0) from rotation matrices [..., 3, 3].

    Shepperd's method: of the four algebraically equal formulas, use the one whose divisor
    (4·max(qw², qx², qy², qz²)) is largest, so precision holds for every rotation.
    """
    R = _as_float(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected [..., 3, 3], got shape {R.shape}")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack(
        [
            np.stack(
                [
                    1 + tr,
                    R[..., 2, 1] - R[..., 1, 2],
                    R[..., 0, 2] - R[..., 2, 0],
                    R[..., 1, 0] - R[..., 0, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 2, 1] - R[..., 1, 2],
                    1 + m00 - m11 - m22,
                    R[..., 0, 1] + R[..., 1, 0],
                    R[..., 0, 2] + R[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 0, 2] - R[..., 2, 0],
                    R[..., 0, 1] + R[..., 1, 0],
                    1 - m00 + m11 - m22,
                    R[..., 1, 2] + R[..., 2, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 1, 0] - R[..., 0, 1],
                    R[..., 0, 2] + R[..., 2, 0],
                    R[..., 1, 2] + R[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        axis=-2,
    )  # [..., 4 candidates, 4 components]; candidate k has 4·q_k² in component k
    k = np.argmax(np.stack([tr, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Return the direct angle between orientations [rad]: 2·acos(|<q1, q2>|), in [0, pi]."""
    d = np.abs(np.sum(quat_normalize(q1) * quat_normalize(q2), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    """Interpolate spherically from q0 (s=0) to q1 (s=1) along the shorter arc.

    Args:
        q0: Start quaternions [..., 4], scalar-first.
        q1: End quaternions [..., 4], scalar-first.
        s: Interpolation fraction in [0, 1] (unitless), broadcast against the quaternions.
    """
    q0, q1 = quat_normalize(q0), quat_normalize(q1)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-6  # nearly equal: linear interpolation is exact to rounding
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def align_sign(pose_or_q: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Return the same orientation with the quaternion sign the datasets use.

    The sign makes <q, q_reference> >= 0 when a reference is given (continuity with the previous
    tick), else qw >= 0 (the first tick).

    Args:
        pose_or_q: Quaternions [..., 4] or poses [..., 7] (position [m] first).
        reference: Quaternions or poses of the same layout to be continuous with, or None.
    """
    a = _as_float(pose_or_q).copy()
    if a.shape[-1] not in (4, POSE_DIM):
        raise ValueError(f"expected quaternions [..., 4] or poses [..., 7], got {a.shape}")
    q = a[..., -4:]
    if reference is None:
        flip = q[..., 0] < 0
    else:
        flip = np.sum(q * _as_float(reference)[..., -4:], axis=-1) < 0
    a[..., -4:] = np.where(flip[..., None], -q, q)
    return a


def make_continuous(q_seq: np.ndarray, axis: int = -2) -> np.ndarray:
    """Flip signs along a sequence of quaternions [..., T, 4] so neighbours have <q_t, q_t+1> >= 0.

    q and -q are the same orientation; element-wise deltas are only meaningful without jumps.
    The first quaternion keeps its sign. Works equally on full poses [..., T, 7].

    Args:
        q_seq: Quaternions [..., T, 4] or poses [..., T, 7].
        axis: The sequence (time) axis of `q_seq`; the last axis is the quaternion or pose.
    """
    a = _as_float(q_seq).copy()
    if a.shape[-1] not in (4, POSE_DIM):
        raise ValueError(f"expected quaternions [..., 4] or poses [..., 7], got {a.shape}")
    q = a[..., -4:]
    q = np.moveaxis(q, axis, 0)
    if q.shape[0] > 1:
        dots = np.sum(q[1:] * q[:-1], axis=-1)
        flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
        q[1:] = q[1:] * flips[..., None]
    a[..., -4:] = np.moveaxis(q, 0, axis)
    return a


# --- SE(3) transforms -----------------------------------------------------------------------


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """Return 4x4 homogeneous transforms [..., 4, 4] of poses [..., 7] (translation [m])."""
    p = _as_float(pose)
    _check_last(p, POSE_DIM, "pose")
    T = np.zeros(p.shape[:-1] + (4, 4), dtype=p.dtype)
    T[..., :3, :3] = quat_to_matrix(p[..., 3:])
    T[..., :3, 3] = p[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """Return poses [..., 7] (qw >= 0) of 4x4 homogeneous transforms [..., 4, 4]."""
    T = _as_float(T)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T: expected [..., 4, 4], got shape {T.shape}")
    return np.concatenate([T[..., :3, 3], matrix_to_quat(T[..., :3, :3])], axis=-1)


def pose_compose(pose_a_b: np.ndarray, pose_b_c: np.ndarray) -> np.ndarray:
    """Compose poses: pose_a_c = pose_a_b ∘ pose_b_c (frame c expressed in frame a).

    Args:
        pose_a_b: Poses [..., 7] of frame b in frame a (position [m]).
        pose_b_c: Poses [..., 7] of frame c in frame b (position [m]).
    """
    ab, bc = _as_float(pose_a_b), _as_float(pose_b_c)
    _check_last(ab, POSE_DIM, "pose_a_b")
    _check_last(bc, POSE_DIM, "pose_b_c")
    pos = ab[..., :3] + quat_rotate(ab[..., 3:], bc[..., :3])
    q = quat_normalize(quat_multiply(ab[..., 3:], bc[..., 3:]))
    return np.concatenate([pos, q], axis=-1)


def pose_inverse(pose_a_b: np.ndarray) -> np.ndarray:
    """Invert poses: pose_b_a from pose_a_b [..., 7] (position [m])."""
    ab = _as_float(pose_a_b)
    _check_last(ab, POSE_DIM, "pose_a_b")
    q_inv = quat_conjugate(quat_normalize(ab[..., 3:]))
    return np.concatenate([-quat_rotate(q_inv, ab[..., :3]), q_inv], axis=-1)


def change_frame(pose_b: np.ndarray, T_a_b: np.ndarray) -> np.ndarray:
    """Express poses given in frame b in frame a, with T_a_b a 4x4 transform or a 7-vector pose.

    Example: pose_cam = change_frame(pose_world, T_cam_world). The quaternion sign follows the
    input's (no canonicalisation), so a sign-continuous trajectory stays sign-continuous.

    Args:
        pose_b: Poses [..., 7] in frame b (position [m]).
        T_a_b: Frame b in frame a: a 4x4 homogeneous transform (translation [m]) or a pose [7].
    """
    T = _as_float(T_a_b)
    pose_a_b = matrix_to_pose(T) if T.shape[-2:] == (4, 4) else T
    return pose_compose(pose_a_b, pose_b)


# --- actions --------------------------------------------------------------------------------


def n_step_delta(traj: np.ndarray, n: int) -> np.ndarray:
    """Return N-step deltas dp_t = p_{min(t+N, T-1)} - p_t along a trajectory [..., T, 7].

    The last pose is repeated past the end, so the end of a scan asks for no motion. The
    quaternions are made sign-continuous first, so a sign flip never shows as a large delta.

    Args:
        traj: Poses [..., T, 7] (position [m]), one per tick.
        n: The horizon N [ticks].
    """
    if n < 1:
        raise ValueError(f"n: the action horizon must be >= 1, got {n}")
    p = make_continuous(traj)
    _check_last(p, POSE_DIM, "traj")
    T = p.shape[-2]
    if T == 0:
        raise ValueError("traj: empty trajectory")
    idx = np.minimum(np.arange(T) + n, T - 1)
    return np.take(p, idx, axis=-2) - p


def apply_delta(pose: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Return p_hat = p_t + dp with the quaternion renormalised (the paper's action, applied).

    Args:
        pose: Poses p_t [..., 7] (position [m]).
        delta: Deltas dp [..., 7] (translation [m], quaternion difference unitless).
    """
    p, d = _as_float(pose), _as_float(delta)
    _check_last(p, POSE_DIM, "pose")
    _check_last(d, POSE_DIM, "delta")
    out = p + d
    return np.concatenate([out[..., :3], quat_normalize(out[..., 3:])], axis=-1)


def distance_error(delta_pred: np.ndarray, delta_true: np.ndarray) -> np.ndarray:
    """Return the Euclidean distance between predicted and true translation deltas [m].

    Args:
        delta_pred: Predicted deltas [..., 7] (translation [m] first).
        delta_true: True deltas [..., 7] (translation [m] first).
    """
    dp, dt = _as_float(delta_pred), _as_float(delta_true)
    return np.linalg.norm(dp[..., :3] - dt[..., :3], axis=-1)


def angle_error(pose_t: np.ndarray, delta_pred: np.ndarray, delta_true: np.ndarray) -> np.ndarray:
    """Return the paper's direct angle error [rad] between q_t + dq_pred and q_t + dq_true.

    q_pred = normalise(q_t + dq_pred), q_true = normalise(q_t + dq_true); error
    2·acos(|<q_pred, q_true>|), in [0, pi].

    Args:
        pose_t: Current poses [..., 7] (only the quaternion is used).
        delta_pred: Predicted deltas [..., 7] (only the quaternion part is used).
        delta_true: True deltas [..., 7] (only the quaternion part is used).
    """
    q_t = _as_float(pose_t)[..., 3:]
    q_pred = _as_float(delta_pred)[..., 3:] + q_t
    q_true = _as_float(delta_true)[..., 3:] + q_t
    return quat_angle(q_pred, q_true)
