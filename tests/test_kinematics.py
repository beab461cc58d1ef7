"""Pinocchio kinematics: FK against pybullet, IK accuracy, limits, tracking, unreachable targets."""

import numpy as np
import pybullet as p
import pytest

from gammapilot.contract.pose import pose_from_pos_quat_xyzw, quat_angle
from gammapilot.sim_harness.kinematics import IKError, IKStatus, Kinematics
from gammapilot.sim_harness.robot import HOME_Q, RobotConfig, write_urdf
from gammapilot.sim_harness.scenes import builtin_scene
from gammapilot.sim_harness.surface import SurfaceModel, random_probe_poses, tip_pose_over_surface


@pytest.fixture(scope="module")
def kin(tmp_path_factory):
    return Kinematics(urdf_path=write_urdf(tmp_path_factory.mktemp("robot")))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return builtin_scene(1, tmp_path_factory.mktemp("scenes"))


def test_pinocchio_fk_matches_pybullet_over_1000_random_configurations(kin):
    cfg = RobotConfig(base_position_m=(-0.5, 0.1, 0.02), base_yaw_rad=0.3)
    k = Kinematics(cfg, urdf_path=kin.urdf_path)
    cid = p.connect(p.DIRECT)
    try:
        from gammapilot.contract.pose import pose_to_pos_quat_xyzw

        pos, q_xyzw = pose_to_pos_quat_xyzw(k.T_world_base)
        rid = p.loadURDF(
            str(k.urdf_path), pos.tolist(), q_xyzw.tolist(), useFixedBase=True, physicsClientId=cid
        )
        tip = p.getNumJoints(rid, physicsClientId=cid) - 1
        assert p.getJointInfo(rid, tip, physicsClientId=cid)[12].decode() == "probe_tip"
        qs = k.random_configurations(1000, np.random.default_rng(0))
        dpos, dang = [], []
        for q in qs:
            for j in range(7):
                p.resetJointState(rid, j, q[j], physicsClientId=cid)
            s = p.getLinkState(rid, tip, computeForwardKinematics=True, physicsClientId=cid)
            ref = pose_from_pos_quat_xyzw(np.array(s[4]), np.array(s[5]))
            ours = k.tip_pose(q)
            dpos.append(np.linalg.norm(ours[:3] - ref[:3]))
            dang.append(quat_angle(ours[3:], ref[3:]))
    finally:
        p.disconnect(cid)
    assert max(dpos) < 1e-6
    assert max(dang) < 1e-5


def test_ik_reaches_99_percent_of_random_tissue_targets_within_half_mm_and_degree(kin, scene):
    targets = random_probe_poses(scene.mesh, 150, seed=1)
    results = [kin.solve_ik(t) for t in targets]
    ok = [r.ok for r in results]
    assert sum(ok) >= 148, sum(ok)  # >= 99 %
    for t, r in zip(targets, results, strict=True):
        assert kin.within_limits(r.q)
        if r.ok:  # check with an independent FK call, not the solver's own bookkeeping
            got = kin.tip_pose(r.q)
            assert np.linalg.norm(got[:3] - t[:3]) <= 5e-4
            assert quat_angle(got[3:], t[3:]) <= np.radians(0.5)


def test_ik_tracks_a_scanning_path_with_warm_starts_on_every_waypoint(kin, scene):
    surf = SurfaceModel(scene.mesh)
    # A boustrophedon over 6 x 6 cm with 2 mm between waypoints (row changes included).
    xs = np.arange(-0.03, 0.0301, 0.002)
    ys = np.arange(-0.03, 0.0301, 0.012)
    parts = []
    for i, y in enumerate(ys):
        row = xs if i % 2 == 0 else xs[::-1]
        parts.append(np.column_stack([row, np.full_like(row, y)]))
        if i + 1 < len(ys):
            step = np.arange(y + 0.002, ys[i + 1] - 1e-9, 0.002)
            parts.append(np.column_stack([np.full_like(step, row[-1]), step]))
    xy = np.concatenate(parts)
    tri_pts = []
    for x, y in xy:  # the patch is a height field: nearest surface point straight below
        loc, _, _ = scene.mesh.ray.intersects_location([[x, y, 1.0]], [[0, 0, -1.0]])
        tri_pts.append(loc[0])
    pts = np.array(tri_pts)
    targets = tip_pose_over_surface(pts, surf.smooth_normals(pts), 0.03)
    q = HOME_Q.copy()
    steps = []
    for t in targets:
        r = kin.solve_ik(t, q).raise_for_status()
        steps.append(np.abs(r.q - q).max())
        q = r.q
    assert len(targets) > 150
    # No branch flips: the surface turns up to ~10 deg between waypoints, joints follow.
    assert max(steps[1:]) < 0.35


def test_unreachable_target_is_reported_never_a_silent_answer(kin):
    far = np.array([1.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0])
    r = kin.solve_ik(far)
    assert r.status is IKStatus.OUT_OF_REACH and not r.ok
    with pytest.raises(IKError, match="out_of_reach"):
        r.raise_for_status()
    # Inside the outer reach but beyond the folded arm: the tip on the robot's own base.
    base = kin.T_world_base.copy()
    at_base = np.array([base[0], base[1], 0.02, 0.0, 1.0, 0.0, 0.0])
    r = kin.solve_ik(at_base)
    assert not r.ok and kin.within_limits(r.q)
    # A pose the wrist can reach but the limits forbid: probe pointing up under the tissue.
    up = np.array([0.3, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0])
    r = kin.solve_ik(up)
    got = kin.tip_pose(r.q)
    reached = np.linalg.norm(got[:3] - up[:3]) <= 5e-4 and quat_angle(got[3:], up[3:]) < 0.0088
    assert r.ok == reached and kin.within_limits(r.q)


def test_ik_is_damped_at_the_stretched_singularity(kin):
    top = kin.tip_pose(np.zeros(7))  # arm straight up: the Jacobian loses rank
    beyond = top.copy()
    beyond[2] += 0.01
    assert kin.solve_ik(beyond).status is IKStatus.OUT_OF_REACH
    for dz in (0.0, -0.002, -0.02):  # on, and just inside, the singular boundary
        target = top.copy()
        target[2] += dz
        r = kin.solve_ik(target, q_init=np.full(7, 0.05))
        assert np.all(np.isfinite(r.q)) and kin.within_limits(r.q)
        assert r.ok, (dz, r)


def test_posture_term_keeps_the_elbow_near_home_for_targets_near_home(kin):
    home = kin.tip_pose(HOME_Q)
    t = home.copy()
    t[:3] += [0.02, -0.02, 0.01]
    r = kin.solve_ik(t).raise_for_status()
    assert np.abs(r.q - HOME_Q).max() < 0.3


def test_limit_step_respects_velocity_limits(kin):
    q1 = HOME_Q + 1.0
    q = kin.limit_step(HOME_Q, q1, dt_s=0.1)
    assert np.all(np.abs(q - HOME_Q) <= kin.v_max * 0.1 + 1e-12)
    assert np.allclose(
        (q - HOME_Q) / np.linalg.norm(q - HOME_Q), (q1 - HOME_Q) / np.linalg.norm(q1 - HOME_Q)
    )
    small = HOME_Q + 0.01
    assert np.allclose(kin.limit_step(HOME_Q, small, 0.1), small)
