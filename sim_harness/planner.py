"""The paper's expert, steps 1-2: a random target area and its grid-based coverage path, in 2-D.

Coordinates are in the scan plane: u along the image's rows (left to right, the sweep
direction), v along its columns (top to bottom), metres. Raster lines run along u at a swath
spacing, joined in boustrophedon order starting at the top (smallest v) going right, so the same
polygon always gives the same path and the sweep direction can be read from a single frame.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Literal

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

Cover = Literal["clipped", "full"]


@dataclasses.dataclass(frozen=True)
class TargetAreaConfig:
    """Step 1: points from a 2-D Gaussian, then their convex hull.

    sigma_m is the Gaussian's standard deviation [m]; each demonstration draws its own sigma as
    sigma_m * exp(N(0, sigma_log)), so areas vary in size as the paper's do.
    """

    n_points: int = 10
    sigma_m: float = 0.012  # with spacing 2.2 cm: the paper's quartiles (tests)
    sigma_log: float = 0.3
    min_area_m2: float = 0.5e-4  # a hull thinner than this (collinear draws) is redrawn

    def __post_init__(self) -> None:
        if self.n_points < 3:
            raise ValueError(f"n_points: a hull needs at least 3 points, got {self.n_points}")
        if not self.sigma_m > 0:
            raise ValueError(f"sigma_m: must be > 0, got {self.sigma_m}")


@dataclasses.dataclass(frozen=True)
class CoverageConfig:
    """Step 2: raster lines `spacing_m` apart over the target polygon.

    `cover` 'clipped' (lines clipped to the polygon, the paper's planner) or 'full' (each line
    spans the polygon within its band, so every point of the area is within half a spacing of
    the path); `angle_deg` turns the sweep direction.
    """

    spacing_m: float = 0.022
    cover: Cover = "clipped"
    angle_deg: float = 0.0

    def __post_init__(self) -> None:
        if not self.spacing_m > 0:
            raise ValueError(f"spacing_m: must be > 0, got {self.spacing_m}")
        if self.cover not in ("clipped", "full"):
            raise ValueError(f"cover: must be 'clipped' or 'full', got {self.cover!r}")


def sample_target_area(
    rng: np.random.Generator, center_uv: np.ndarray, cfg: TargetAreaConfig = TargetAreaConfig()
) -> Polygon:
    """Step 1: the convex hull of Gaussian points around center_uv [m]."""
    for _ in range(100):
        sigma = cfg.sigma_m * math.exp(rng.normal(0.0, cfg.sigma_log))
        pts = np.asarray(center_uv, float) + rng.normal(0.0, sigma, size=(cfg.n_points, 2))
        hull = shapely.MultiPoint(pts).convex_hull
        if isinstance(hull, Polygon) and hull.area >= cfg.min_area_m2:
            return shapely.orient_polygons(hull)
    raise RuntimeError("could not draw a target area with a non-degenerate hull in 100 tries")


def _rotate(points: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.asarray(points, float) @ np.array([[c, s], [-s, c]])


def raster_lines(polygon: Polygon, cfg: CoverageConfig = CoverageConfig()) -> list[np.ndarray]:
    """Return the raster segments, top to bottom, each [2, 2] (start, end), boustrophedon."""
    if polygon.is_empty or polygon.area <= 0:
        raise ValueError("polygon: the target area is empty")
    angle = math.radians(cfg.angle_deg)
    # Work in the sweep frame (u along the lines), then turn back.
    local = Polygon(_rotate(np.asarray(polygon.exterior.coords), -angle))
    umin, vmin, umax, vmax = local.bounds
    height = vmax - vmin
    if cfg.cover == "full":
        # Bands of width `spacing` centred on the polygon's extent: together they cover it all.
        n = max(1, math.ceil(height / cfg.spacing_m - 1e-9))
        centres = vmin + height / 2 + (np.arange(n) - (n - 1) / 2) * cfg.spacing_m
    else:
        # The paper's grid: the first line half a spacing below the top, then every spacing
        # while inside the area (at least one line, through the middle of a thin area).
        n = max(1, math.ceil((height - cfg.spacing_m / 2) / cfg.spacing_m - 1e-9))
        centres = vmin + cfg.spacing_m / 2 + np.arange(n) * cfg.spacing_m
        if height < cfg.spacing_m / 2:
            centres = np.array([vmin + height / 2])
    segments = []
    for k, vc in enumerate(centres):
        if cfg.cover == "full":
            band = box(umin - 1, vc - cfg.spacing_m / 2, umax + 1, vc + cfg.spacing_m / 2)
            part = local.intersection(band)
            if part.is_empty:
                continue
            u0, _, u1, _ = part.bounds
        else:
            cut = local.intersection(LineString([(umin - 1, vc), (umax + 1, vc)]))
            if cut.is_empty:
                continue
            u0, _, u1, _ = cut.bounds
        seg = np.array([[u0, vc], [u1, vc]])
        segments.append(seg if k % 2 == 0 else seg[::-1])
    return [_rotate(s, angle) for s in segments]


def coverage_path(polygon: Polygon, cfg: CoverageConfig = CoverageConfig()) -> np.ndarray:
    """Step 2: return the waypoints [M, 2] of the boustrophedon path.

    The waypoints are line ends; transitions between lines are the straight moves from one
    line's end to the next line's start.
    """
    pts = np.concatenate(raster_lines(polygon, cfg), axis=0)
    keep = np.ones(len(pts), bool)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9  # a line that is one point
    return pts[keep]


def path_length(path: np.ndarray) -> float:
    """Length of a polyline [M, d] in its units."""
    path = np.asarray(path, float)
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def covered_fraction(polygon: Polygon, path: np.ndarray, radius_m: float) -> float:
    """Share of the polygon's area within radius_m of the path (a point path: of the point)."""
    geom = shapely.Point(path[0]) if len(path) == 1 else LineString(path)
    return float(polygon.intersection(geom.buffer(radius_m, quad_segs=32)).area / polygon.area)


def densify(path: np.ndarray, step_m: float) -> np.ndarray:
    """Points along a polyline at most step_m apart, keeping every vertex."""
    path = np.asarray(path, float)
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, math.ceil(np.linalg.norm(b - a) / step_m))
        s = np.linspace(0, 1, n + 1)[1:, None]
        out.append(a + s * (b - a))
    return np.concatenate(out, axis=0)
