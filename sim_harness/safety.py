"""The safety filter between a policy's target pose and the robot.

Per tick at most max_step_m and max_step_rad of motion, inside the workspace (the patch's x-y
bounds plus a margin, at most max_height_m above the tissue), and never closer than
min_standoff_m to the tissue along the probe axis. World frame; units m, rad.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

from gammapilot.contract.pose import quat_angle, quat_rotate, quat_slerp

Z_AXIS = np.array([0.0, 0.0, 1.0])


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """The clamps. Units: m, rad."""

    max_step_m: float = 0.005
    max_step_rad: float = math.radians(3.0)
    min_standoff_m: float = 0.01
    max_height_m: float = 0.08  # workspace: tip at most this far above the tissue
    workspace_margin_m: float = 0.01  # beyond the patch's x-y bounds

    def __post_init__(self) -> None:
        if self.min_standoff_m < 0.01:
            raise ValueError(
                f"min_standoff_m: the probe is never commanded closer than 1 cm, got "
                f"{self.min_standoff_m!r}"
            )
        for name in ("max_step_m", "max_step_rad", "max_height_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        if not self.workspace_margin_m >= 0:
            raise ValueError(f"workspace_margin_m: must be >= 0, got {self.workspace_margin_m!r}")


class Tissue(Protocol):
    """What the filter needs of the world (sim_harness.world.SimWorld has both)."""

    def project_down(self, xy_world: np.ndarray, normals: bool = True
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast vertical rays down at xy [M, 2] [m].

        Returns hit points [M, 3], normals [M, 3] (the filter reads none and asks for none:
        normals=False) and a hit mask [M].
        """
        ...

    def standoff(self, tip_pose_world: np.ndarray) -> float:
        """Tip to tissue along the probe axis [m] (negative: inside; NaN: the axis misses)."""
        ...


@dataclasses.dataclass
class Clamps:
    """Which clamps changed this tick's target."""

    step: bool = False
    workspace: bool = False
    standoff: bool = False


def limit_step(now: np.ndarray, target: np.ndarray, max_m: float, max_rad: float):
    """Return (target, clamped): target [7] limited to a step from now [7].

    The target is moved at most max_m [m] and turned at most max_rad [rad] from now
    (translation scaled back along the step, orientation slerped toward the target).
    """
    out = np.array(target, np.float64)
    step = out[:3] - now[:3]
    length = float(np.linalg.norm(step))
    clamped = length > max_m
    if clamped:
        out[:3] = now[:3] + step * (max_m / length)
    angle = float(quat_angle(now[3:], out[3:]))
    if angle > max_rad:
        out[3:] = quat_slerp(now[3:], out[3:], max_rad / angle)
        clamped = True
    return out, clamped


class SafetyFilter:
    """The clamps for one tissue patch.

    `filter(now, target)` returns the pose to command and which clamps acted. bounds_xy
    [2, 2]: the patch's (min, max) x-y [m].
    """

    def __init__(self, config: SafetyConfig, tissue: Tissue, bounds_xy: np.ndarray):
        self.config = config
        self.tissue = tissue
        self.bounds_xy = np.asarray(bounds_xy, np.float64)[:, :2]

    def filter(self, now: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, Clamps]:
        """Return the commanded pose [7] for a target [7] from the current tip pose now [7]."""
        cfg = self.config
        out, step = limit_step(now, target, cfg.max_step_m, cfg.max_step_rad)
        out, workspace = self.limit_workspace(out)
        out, standoff = self.limit_standoff(out)
        return out, Clamps(step, workspace, standoff)

    def limit_workspace(self, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """Return (target, clamped), the target kept inside the workspace.

        x-y inside the bounds plus the margin, at most max_height_m above the tissue under it.
        """
        cfg, out = self.config, np.array(target, np.float64)
        xy = np.clip(out[:2], self.bounds_xy[0] - cfg.workspace_margin_m,
                     self.bounds_xy[1] + cfg.workspace_margin_m)
        clamped = not np.allclose(xy, out[:2])
        out[:2] = xy
        below, _, hit = self.tissue.project_down(out[None, :2], normals=False)
        if hit[0] and out[2] > below[0, 2] + cfg.max_height_m:
            out[2] = below[0, 2] + cfg.max_height_m
            clamped = True
        return out, clamped

    def limit_standoff(self, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """Return (target, clamped), the target backed off along the probe axis to min_standoff_m.

        The standoff is measured from the tissue along the axis; where the axis misses the tissue,
        vertically.
        """
        out = np.array(target, np.float64)
        standoff = self.tissue.standoff(out)
        if not np.isfinite(standoff):
            below, _, hit = self.tissue.project_down(out[None, :2], normals=False)
            standoff = out[2] - below[0, 2] if hit[0] else float("nan")
        if not (np.isfinite(standoff) and standoff < self.config.min_standoff_m):
            return out, False
        axis = quat_rotate(out[3:], Z_AXIS)
        out[:3] -= (self.config.min_standoff_m - standoff) * axis
        return out, True
