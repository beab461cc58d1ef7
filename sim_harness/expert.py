"""The paper's expert, steps 3-4: the 2-D coverage path laid on the tissue and timed.

The path is projected onto the tissue, offset 3 cm along the surface normal with the probe
axis on the inward normal, and time-parameterised.

The scan plane is horizontal (the tissue patch lies roughly in the world x-y plane, z up) with
axes u, v that follow the demonstration camera's image axes as they fall on the tissue, so the
raster lines run left to right in the image and the scan starts at the top.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from gammapilot.contract.pose import make_continuous, quat_angle, quat_slerp
from gammapilot.sim_harness.planner import densify
from gammapilot.sim_harness.surface import tip_pose_over_surface

UP = np.array([0.0, 0.0, 1.0])


class Surface(Protocol):
    """What the expert needs of a tissue scene."""

    def project_down(self, xy_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast vertical rays down at xy [M, 2] [m].

        Returns hit points [M, 3] [m], unit smooth normals [M, 3] (pointing out of the tissue,
        up-ish) and a hit mask [M].
        """
        ...


@dataclasses.dataclass(frozen=True)
class ScanPlane:
    """Scan-plane coordinates (u, v) [m] to world x-y: xy = origin + u * u_axis + v * v_axis."""

    origin_xy: np.ndarray
    u_axis: np.ndarray  # unit, world x-y
    v_axis: np.ndarray  # unit, world x-y, u x v = down (image-like: v runs down the image)

    @classmethod
    def from_camera(cls, T_world_cam: np.ndarray, origin_xy: np.ndarray) -> ScanPlane:
        """Axes from the camera's x (image right) axis laid flat; v = u x up (image down)."""
        x_cam = np.asarray(T_world_cam, float)[:3, 0]
        u = np.array([x_cam[0], x_cam[1], 0.0])
        if np.linalg.norm(u) < 1e-6:
            raise ValueError("T_world_cam: the camera's x axis is vertical; no scan direction")
        u /= np.linalg.norm(u)
        v = np.cross(u, UP)
        return cls(np.asarray(origin_xy, float), u[:2], v[:2])

    def to_world_xy(self, uv: np.ndarray) -> np.ndarray:
        """Map scan-plane coordinates uv [..., 2] [m] to world x-y [..., 2] [m]."""
        uv = np.asarray(uv, float)
        return self.origin_xy + uv[..., :1] * self.u_axis + uv[..., 1:2] * self.v_axis

    def to_uv(self, xy: np.ndarray) -> np.ndarray:
        """Map world x-y [..., 2] [m] to scan-plane coordinates uv [..., 2] [m]."""
        d = np.asarray(xy, float) - self.origin_xy
        return np.stack([d @ self.u_axis, d @ self.v_axis], axis=-1)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Steps 3-4 and timing. Units: m, m/s, rad/s, Hz."""

    standoff_m: float = 0.03
    speed_m_s: float = 0.01
    max_angular_rate_rad_s: float = np.radians(20.0)
    control_rate_hz: float = 10.0
    sample_step_m: float = 0.0005  # projection resolution along the path
    normal_smoothing_m: float = 0.002  # window of the moving average of normals along the path

    def __post_init__(self) -> None:
        for name in (
            "standoff_m",
            "speed_m_s",
            "max_angular_rate_rad_s",
            "control_rate_hz",
            "sample_step_m",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")


class PathOffTissueError(ValueError):
    """Part of the planned path does not project onto the tissue."""


def _smooth_normals(normals: np.ndarray, window: int) -> np.ndarray:
    if window <= 1:
        return normals
    kernel = np.ones(window) / window
    pad = window // 2
    padded = np.pad(normals, ((pad, window - 1 - pad), (0, 0)), mode="edge")
    out = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(3)], axis=-1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


@dataclasses.dataclass
class PlannedPath:
    """The time-parameterised expert path of the probe tip in the world frame."""

    time_s: np.ndarray  # [T]
    pose_world: np.ndarray  # [T, 7] tip poses, sign-continuous
    surface_world: np.ndarray  # [T, 3] the surface point under each tip pose
    normal_world: np.ndarray  # [T, 3]

    @property
    def duration_s(self) -> float:
        """The path's duration [s]."""
        return float(self.time_s[-1])


def plan_path(
    path_uv: np.ndarray,
    plane: ScanPlane,
    surface: Surface,
    cfg: ExpertConfig = ExpertConfig(),
    heading_world: np.ndarray | None = None,
) -> PlannedPath:
    """Run steps 3-4 for a 2-D coverage path.

    Args:
        path_uv: The coverage path [M, 2] in the scan plane [m].
        plane: The scan plane the path lies in.
        surface: The tissue, for projection and normals.
        cfg: The expert's settings (standoff [m], speed [m/s], control rate [Hz]).
        heading_world: The direction the tip's x axis is kept closest to (default: the scan
            plane's u axis); the collector passes the robot's natural wrist heading.
    """
    fine_uv = densify(np.asarray(path_uv, float), cfg.sample_step_m)
    pts, normals, hit = surface.project_down(plane.to_world_xy(fine_uv))
    if not np.all(hit):
        raise PathOffTissueError(f"{int((~hit).sum())} of {len(hit)} path points miss the tissue")
    window = max(1, round(cfg.normal_smoothing_m / cfg.sample_step_m))
    normals = _smooth_normals(np.asarray(normals, float), window)
    heading = np.array([*plane.u_axis, 0.0]) if heading_world is None else heading_world
    # One fixed heading for the tip's x axis keeps the probe from spinning about its axis.
    poses = tip_pose_over_surface(pts, normals, cfg.standoff_m, x_hint=heading)
    tips, quats = poses[:, :3], make_continuous(poses[:, 3:])

    # Time per fine segment: constant tip speed, slowed where the orientation would turn faster
    # than the angular-rate bound.
    ds = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    dtheta = quat_angle(quats[1:], quats[:-1])
    dt = np.maximum(ds / cfg.speed_m_s, dtheta / cfg.max_angular_rate_rad_s)
    t_fine = np.concatenate([[0.0], np.cumsum(dt)])
    n_ticks = max(1, int(np.floor(t_fine[-1] * cfg.control_rate_hz + 1e-9)) + 1)
    t = np.arange(n_ticks) / cfg.control_rate_hz
    if t[-1] < t_fine[-1] - 1e-9:  # end exactly on the last waypoint
        t = np.append(t, t_fine[-1])
    idx = np.clip(np.searchsorted(t_fine, t, side="right") - 1, 0, len(t_fine) - 2)
    span = np.where(dt[idx] > 0, dt[idx], 1.0)
    s = np.clip((t - t_fine[idx]) / span, 0.0, 1.0)[:, None]
    pos = tips[idx] + s * (tips[idx + 1] - tips[idx])
    q = make_continuous(quat_slerp(quats[idx], quats[idx + 1], s[:, 0]))
    surf = pts[idx] + s * (pts[idx + 1] - pts[idx])
    nrm = normals[idx] + s * (normals[idx + 1] - normals[idx])
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    return PlannedPath(t, np.concatenate([pos, q], axis=1), surf, nrm)
