"""Expert steps 1-2: target areas and boustrophedon coverage paths, with the paper's statistics."""

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from gammapilot.sim_harness.planner import (
    CoverageConfig,
    TargetAreaConfig,
    coverage_path,
    covered_fraction,
    densify,
    path_length,
    raster_lines,
    sample_target_area,
)

PAPER_LENGTH_CM = (2.64, 4.82, 9.12)
PAPER_AREA_CM2 = (5.01, 7.29, 11.22)


def areas(n=60, seed=0):
    rng = np.random.default_rng(seed)
    return [sample_target_area(rng, rng.uniform(-0.03, 0.03, 2)) for _ in range(n)]


def test_target_area_is_a_convex_polygon_around_its_centre():
    rng = np.random.default_rng(3)
    poly = sample_target_area(rng, np.array([0.01, -0.02]))
    assert isinstance(poly, Polygon) and poly.is_valid
    assert abs(poly.area - poly.convex_hull.area) < 1e-12
    assert poly.centroid.distance(Point(0.01, -0.02)) < 0.02


def test_clipped_waypoints_lie_inside_the_polygon():
    for poly in areas():
        path = coverage_path(poly)
        grown = poly.buffer(1e-9)
        assert all(grown.contains(Point(p)) for p in densify(path, 0.002))


def test_full_cover_stays_within_half_a_spacing_and_covers_the_area():
    cfg = CoverageConfig(cover="full")
    fracs = []
    for poly in areas():
        path = coverage_path(poly, cfg)
        near = poly.buffer(cfg.spacing_m / 2 + 1e-9)
        assert all(near.contains(Point(p)) for p in path)
        fracs.append(covered_fraction(poly, path, cfg.spacing_m / 2))
    assert min(fracs) >= 0.99, min(fracs)


def test_clipped_lines_leave_corners_as_the_issue_measured():
    fracs = [covered_fraction(p, coverage_path(p), 0.011) for p in areas(200)]
    assert 0.93 <= np.median(fracs) <= 0.995
    assert np.percentile(fracs, 5) < 0.9  # why `--cover full` exists


def test_boustrophedon_starts_top_left_and_alternates():
    square = Polygon([(0, 0), (0.06, 0), (0.06, 0.06), (0, 0.06)])
    lines = raster_lines(square, CoverageConfig(spacing_m=0.02))
    assert len(lines) == 3
    assert np.allclose([seg[0, 1] for seg in lines], [0.01, 0.03, 0.05])  # top (small v) first
    assert lines[0][0, 0] < lines[0][1, 0]  # first line left to right
    assert lines[1][0, 0] > lines[1][1, 0]  # then right to left
    path = coverage_path(square, CoverageConfig(spacing_m=0.02))
    assert path_length(path) == pytest.approx(3 * 0.06 + 2 * 0.02)


def test_same_area_same_path_and_sweep_angle_turns_it():
    poly = areas(1, seed=7)[0]
    assert np.array_equal(coverage_path(poly), coverage_path(poly))
    turned = coverage_path(poly, CoverageConfig(angle_deg=90))
    d = turned[1] - turned[0]
    assert abs(d[0]) < 1e-9 and abs(d[1]) > 0  # lines now run along v


def test_default_statistics_match_the_paper_within_25_percent():
    rng = np.random.default_rng(2023)
    polys = [sample_target_area(rng, np.zeros(2)) for _ in range(250)]
    lengths = [100 * path_length(coverage_path(p)) for p in polys]
    area = [1e4 * p.area for p in polys]
    for ours, paper in (
        (np.percentile(lengths, [25, 50, 75]), PAPER_LENGTH_CM),
        (np.percentile(area, [25, 50, 75]), PAPER_AREA_CM2),
    ):
        rel = np.abs(np.asarray(ours) / np.asarray(paper) - 1)
        assert np.all(rel <= 0.25), (ours, paper)


def test_bad_configs_are_named():
    with pytest.raises(ValueError, match="spacing_m"):
        CoverageConfig(spacing_m=0)
    with pytest.raises(ValueError, match="cover"):
        CoverageConfig(cover="zigzag")
    with pytest.raises(ValueError, match="n_points"):
        TargetAreaConfig(n_points=2)
