"""Surface helpers: smooth normals, the polygon target mask, perpendicular probe poses."""

import numpy as np
import pytest
import trimesh

from contract.pose import pose_to_matrix
from sim_harness.surface import SurfaceModel, polygon_mask, tip_pose_over_surface


def test_smooth_normals_on_a_sphere_are_radial_between_vertices():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    surf = SurfaceModel(sphere)
    rng = np.random.default_rng(0)
    pts, face = trimesh.sample.sample_surface(sphere, 200, seed=1)
    n = surf.smooth_normals(pts)
    radial = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    smooth_err = np.degrees(np.arccos(np.clip(np.sum(n * radial, 1), -1, 1)))
    flat_err = np.degrees(np.arccos(np.clip(np.sum(sphere.face_normals[face] * radial, 1), -1, 1)))
    assert np.linalg.norm(n, axis=1) == pytest.approx(1.0)
    assert smooth_err.mean() < 0.5 * flat_err.mean()  # interpolated beats per-face
    assert smooth_err.max() < 5.0
    assert rng is not None


def test_polygon_mask_marks_points_inside_the_polygon_in_world_xy():
    xs, ys = np.meshgrid(np.linspace(-0.05, 0.05, 101), np.linspace(-0.05, 0.05, 101))
    pts = np.stack([xs, ys, 0.01 * np.sin(30 * xs)], -1)  # z does not matter
    square = [[-0.02, -0.02], [0.02, -0.02], [0.02, 0.02], [-0.02, 0.02]]
    valid = np.ones(xs.shape, bool)
    m = polygon_mask(pts, valid, square)
    assert m.dtype == np.uint8 and set(np.unique(m)) == {0, 1}
    area = m.sum() * 0.001**2
    assert area == pytest.approx(0.04**2, rel=0.06)
    valid[:, :50] = False
    pts[0, 60] = np.nan
    assert polygon_mask(pts, valid, square)[:, :50].sum() == 0


def test_tip_pose_over_surface_is_perpendicular_at_the_standoff():
    pts = np.array([[0.0, 0.0, 0.01], [0.02, -0.01, 0.015]])
    normals = np.array([[0.0, 0.0, 1.0], [0.3, 0.1, 0.9]])
    poses = tip_pose_over_surface(pts, normals, 0.03)
    for pose, pt, n in zip(poses, pts, normals, strict=True):
        T = pose_to_matrix(pose)
        n = n / np.linalg.norm(n)
        assert T[:3, 2] == pytest.approx(-n)
        assert T[:3, 3] == pytest.approx(pt + 0.03 * n)
        assert T[:3, 0] @ np.array([-1.0, 0, 0]) > 0.9  # follows the x hint
    vertical = tip_pose_over_surface(pts[0], [1.0, 0, 0], 0.03, x_hint=(1.0, 0, 0))
    assert np.isfinite(vertical).all()  # hint along the axis: a perpendicular is chosen
