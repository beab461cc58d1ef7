"""Camera: OpenCV frames, look-at, intrinsics, projection round trips, depth-buffer conversion."""

import numpy as np
import pytest

from gammapilot.contract.pose import pose_compose, pose_inverse, quat_angle
from gammapilot.sim_harness.camera import Camera, intrinsics_from_fov, look_at_matrix


def test_intrinsics_from_fov_follow_the_pinhole_formula_with_centred_pixels():
    K = intrinsics_from_fov(60.0, 128, 96)
    assert K[1, 1] == pytest.approx(48 / np.tan(np.radians(30)))
    assert K[0, 0] == K[1, 1]
    assert (K[0, 2], K[1, 2]) == (63.5, 47.5)
    with pytest.raises(ValueError):
        intrinsics_from_fov(0.0, 128, 128)


def test_look_at_points_the_optical_axis_at_the_target_with_up_at_the_image_top():
    eye, target = np.array([0.1, 0.0, 0.1]), np.array([0.0, 0.0, 0.0])
    T = look_at_matrix(eye, target, up=(0, 0, 1))
    R = T[:3, :3]
    assert pytest.approx(np.eye(3)) == R.T @ R
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert R[:, 2] == pytest.approx((target - eye) / np.linalg.norm(target - eye))
    assert R[:, 1] @ np.array([0, 0, 1]) < 0  # image y (down) points away from world up
    assert T[:3, 3] == pytest.approx(eye)
    down = look_at_matrix([0, 0, 0.2], [0, 0, 0], up=(0, 0, 1))  # degenerate up: falls back
    assert down[:3, 2] == pytest.approx([0, 0, -1])
    rolled = look_at_matrix(eye, target, roll_deg=90.0)
    assert rolled[:3, 2] == pytest.approx(R[:, 2])
    assert abs(rolled[:3, 0] @ R[:, 0]) < 1e-9


def test_project_and_back_project_are_inverse():
    cam = Camera.look_at([0.05, 0.02, 0.12], [0, 0, 0], width=64, height=48, fov_deg=50)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.05, 0.2, (48, 64)).astype(np.float32)
    pts = cam.back_project(depth)
    uv, z = cam.project(pts)
    u, v = cam.pixel_grid()
    assert uv[..., 0] == pytest.approx(u, abs=1e-6)
    assert uv[..., 1] == pytest.approx(v, abs=1e-6)
    assert z == pytest.approx(depth, rel=1e-6)
    depth[0, 0] = 0.0
    assert np.isnan(cam.back_project(depth)[0, 0]).all()


def test_pixel_rays_go_through_back_projected_points():
    cam = Camera.look_at([0.0, -0.1, 0.1], [0, 0, 0], width=32, height=32)
    origin, dirs = cam.pixel_rays_world()
    pts = cam.back_project(np.full((32, 32), 0.1, np.float32))
    d = pts - origin
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    assert d == pytest.approx(dirs, abs=1e-9)


def test_depth_buffer_conversion_inverts_the_opengl_projection():
    cam = Camera(K=intrinsics_from_fov(60, 8, 8), width=8, height=8, near_m=0.01, far_m=5.0)
    z = np.array([0.01, 0.05, 0.1, 1.0, 4.9])
    n, f = cam.near_m, cam.far_m
    z_ndc = ((f + n) / (f - n) * z - 2 * f * n / (f - n)) / z  # OpenGL perspective divide
    d = (z_ndc + 1) / 2
    assert cam.depth_from_buffer(d) == pytest.approx(z, rel=1e-5)
    assert cam.depth_from_buffer(np.array([1.0]))[0] == 0.0  # no return
    assert cam.depth_from_buffer(d).dtype == np.float32


def test_projection_matrix_maps_a_point_to_its_opencv_pixel():
    cam = Camera.look_at([0.03, 0.01, 0.1], [0, 0, 0], width=80, height=60, fov_deg=55)
    P = np.array(cam.projection_matrix()).reshape(4, 4).T
    V = np.array(cam.view_matrix()).reshape(4, 4).T
    X = np.array([0.01, -0.02, 0.005, 1.0])
    clip = P @ V @ X
    ndc = clip[:3] / clip[3]
    # TinyRenderer samples column i at window x = i and row v at window y = H - 1 - v.
    col = (ndc[0] + 1) / 2 * 80
    row = 60 - 1 - (ndc[1] + 1) / 2 * 60
    uv, _ = cam.project(X[:3])
    assert (col, row) == pytest.approx(tuple(uv), abs=1e-9)


def test_poses_move_between_world_and_camera_frames():
    cam = Camera.look_at([0.1, 0.1, 0.1], [0, 0, 0])
    pose_w = np.array([0.01, 0.02, 0.03, 0.0, 1.0, 0.0, 0.0])
    pose_c = cam.pose_in_camera(pose_w)
    ref = pose_compose(pose_inverse(cam.pose_world), pose_w)
    assert pose_c[:3] == pytest.approx(ref[:3])
    assert quat_angle(pose_c[3:], ref[3:]) < 1e-7
    assert cam.pose_in_world(pose_c) == pytest.approx(pose_w)  # sign kept through both ways
    pose_neg = pose_w * [1, 1, 1, -1, -1, -1, -1]
    assert cam.pose_in_camera(pose_neg)[3:] == pytest.approx(-pose_c[3:])


def test_camera_round_trips_through_a_dict_and_rejects_bad_shapes():
    cam = Camera.look_at([0.1, 0, 0.1], [0, 0, 0], width=64, height=32)
    back = Camera.from_dict(cam.to_dict())
    assert pytest.approx(cam.K) == back.K and back.T_world_cam == pytest.approx(cam.T_world_cam)
    assert (back.width, back.height) == (64, 32)
    assert cam.fov_deg == pytest.approx(60.0)
    with pytest.raises(ValueError):
        Camera(K=np.eye(2))
    with pytest.raises(ValueError):
        Camera(K=np.eye(3), near_m=1.0, far_m=0.5)


def test_what_the_loop_asks_every_tick_is_computed_once_and_never_served_stale():
    """pose_in_camera / pose_in_world / back_project keep what depends only on the camera;
    the answers are change_frame's and the plain formula's, bit for bit, and a camera whose
    arrays are changed in place answers for the new values."""
    from gammapilot.contract.pose import change_frame

    cam = Camera.look_at([0.1, -0.2, 0.3], [0.0, 0.0, 0.0], width=32, height=24)
    rng = np.random.default_rng(1)
    poses = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(20, 4))], axis=1)
    for p in poses:
        assert (cam.pose_in_camera(p).tobytes()
                == change_frame(p, np.linalg.inv(cam.T_world_cam)).tobytes())
        assert cam.pose_in_world(p).tobytes() == change_frame(p, cam.T_world_cam).tobytes()
    depth = rng.uniform(0.0, 0.5, (24, 32)).astype(np.float32)
    depth[0, :5] = 0.0

    def plain(c: Camera) -> np.ndarray:
        u, v = c.pixel_grid()
        z = np.where(depth > 0, depth, np.nan).astype(np.float64)
        pc = np.stack([(u - c.K[0, 2]) / c.K[0, 0] * z, (v - c.K[1, 2]) / c.K[1, 1] * z, z], -1)
        return pc @ c.T_world_cam[:3, :3].T + c.T_world_cam[:3, 3]

    assert cam.back_project(depth).tobytes() == plain(cam).tobytes()
    before = cam.pose_in_camera(poses[0])
    cam.T_world_cam[:3, 3] += 0.05  # in place: the cache must not answer for the old pose
    cam.K[0, 2] += 1.0
    assert not np.allclose(cam.pose_in_camera(poses[0]), before)
    assert (cam.pose_in_camera(poses[0]).tobytes()
            == change_frame(poses[0], np.linalg.inv(cam.T_world_cam)).tobytes())
    assert cam.back_project(depth).tobytes() == plain(cam).tobytes()
