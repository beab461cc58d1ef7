"""The tissue's surface normal where the probe looks, from a depth image, and the turn onto it.

The turn makes the probe perpendicular to it (or brings it within a tilt limit): what the
client's `orientation="surface"` and `"limit"` step rules use (client.scan_policy). Pure
numpy. The policy graph has the torch twin (training.modeling_gamma `ProbeChannels.tilt`):
the same weighted plane fit, inside ONNX.

Camera frame (x right, y down, z forward); depth in m (0: no return); K [3, 3] of the image.
"""

from __future__ import annotations

import numpy as np

from gammapilot.contract.pose import quat_multiply, quat_normalize, quat_to_matrix


def surface_normal(depth: np.ndarray, K: np.ndarray, point: np.ndarray,
                   window_m: float = 0.003) -> np.ndarray | None:
    """Return the unit normal into the tissue (away from the camera) around `point`, or None.

    The normal of the plane z = a x + b y + c fitted by weighted least squares to the depth's 3-D
    points, weighted by a Gaussian `window_m` wide around `point` [3]; None where too few returns
    lie near it.
    """
    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth],
                   axis=-1).reshape(-1, 3)
    wt = np.exp(-((pts - point) ** 2).sum(1) / (2 * window_m**2)) * (depth.reshape(-1) > 0)
    sw = wt.sum()
    if sw <= 1.0:
        return None
    c = pts - (wt[:, None] * pts).sum(0) / sw
    S = (wt[:, None, None] * c[:, :, None] * c[:, None, :]).sum(0) / sw
    A = S[:2, :2]
    if np.linalg.det(A) <= 1e-14:
        return None
    a, b = np.linalg.solve(A, S[:2, 2])
    n = np.array([-a, -b, 1.0])
    return n / np.linalg.norm(n)


def turn_onto(q: np.ndarray, normal: np.ndarray, within_rad: float = 0.0) -> np.ndarray:
    """Turn the orientation q (w, x, y, z) so its z axis (the probe axis) lies on `normal`.

    By the smallest rotation that does it: the roll about the axis is kept. With `within_rad`
    > 0 the axis is turned only as far as brings it within that angle of the normal (q unchanged
    where it is already within): the client's `orientation="limit"`.
    """
    q = quat_normalize(np.asarray(q, np.float64))
    axis = quat_to_matrix(q)[:, 2]
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    c = float(np.clip(axis @ n, -1.0, 1.0))
    k = np.cross(axis, n)
    s = float(np.linalg.norm(k))
    if s < 1e-12:
        return q
    half = (np.arctan2(s, c) - within_rad) / 2
    if half <= 0:
        return q
    turn = np.concatenate([[np.cos(half)], np.sin(half) * k / s])
    out = quat_normalize(quat_multiply(turn, q))
    return out if out @ q >= 0 else -out
