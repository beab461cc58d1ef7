"""The generated iiwa14 + probe URDF: limits, flange, probe, tip frame; both loaders agree."""

from pathlib import Path

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest

from gammapilot.sim_harness.robot import (
    IIWA14_VELOCITY_LIMITS,
    JOINT_NAMES,
    TIP_LINK,
    ProbeConfig,
    pybullet_iiwa_urdf,
    urdf_text,
    write_urdf,
)


@pytest.fixture(scope="module")
def urdf(tmp_path_factory):
    return write_urdf(tmp_path_factory.mktemp("robot"))


def test_velocity_limits_are_the_real_iiwa14s_in_both_loaders(urdf):
    model = pin.buildModelFromUrdf(str(urdf))
    assert model.velocityLimit == pytest.approx(IIWA14_VELOCITY_LIMITS)
    cid = p.connect(p.DIRECT)
    try:
        rid = p.loadURDF(str(urdf), useFixedBase=True, physicsClientId=cid)
        info = [p.getJointInfo(rid, i, physicsClientId=cid) for i in range(7)]
        assert [i[1].decode() for i in info] == list(JOINT_NAMES)
        assert [i[11] for i in info] == pytest.approx(IIWA14_VELOCITY_LIMITS)
        assert [i[2] for i in info] == [p.JOINT_REVOLUTE] * 7
    finally:
        p.disconnect(cid)


def test_position_limits_are_the_iiwa14s(urdf):
    model = pin.buildModelFromUrdf(str(urdf))
    deg = np.degrees(model.upperPositionLimit)
    assert deg == pytest.approx([170, 120, 170, 120, 170, 120, 175], abs=0.01)
    assert model.lowerPositionLimit == pytest.approx(-model.upperPositionLimit)


def test_tip_frame_sits_flange_holder_and_probe_past_link7_along_its_z(urdf):
    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.zeros(7))
    M7 = data.oMf[model.getFrameId("lbr_iiwa_link_7")]
    Mf = data.oMf[model.getFrameId("iiwa_flange")]
    Mt = data.oMf[model.getFrameId(TIP_LINK)]
    rel = M7.actInv(Mt)
    assert rel.rotation == pytest.approx(np.eye(3))
    assert rel.translation == pytest.approx([0, 0, 0.045 + 0.030 + 0.035])
    # The flange face is 0.045 m past link 7 (its 5 mm plate ends there).
    assert M7.actInv(Mf).translation[2] + 0.005 == pytest.approx(0.045)
    # At q = 0 the arm points straight up: 0.36 + 0.42 + 0.40 + 0.081 + tip offset.
    assert Mt.translation == pytest.approx([0, 0, 1.261 + 0.11], abs=1e-9)
    assert Mt.rotation[:, 2] == pytest.approx([0, 0, 1])


def test_probe_has_sensei_dimensions():
    text = urdf_text()
    assert 'length="0.035000" radius="0.006000"' in text  # 35 mm long, 12 mm diameter
    custom = urdf_text(ProbeConfig(probe_length_m=0.05))
    assert 'length="0.050000"' in custom and custom != text


def test_write_urdf_is_content_addressed(tmp_path):
    a = write_urdf(tmp_path)
    b = write_urdf(tmp_path)
    c = write_urdf(tmp_path, ProbeConfig(holder_length_m=0.04))
    full = write_urdf(tmp_path, visual_face_fraction=1.0)
    assert a == b and a != c and a != full and full.read_text() == urdf_text()
    with pytest.raises(ValueError):
        write_urdf(tmp_path, visual_face_fraction=0.0)


def test_light_visual_meshes_keep_collisions_and_kinematics(tmp_path):
    import re

    import trimesh

    light, full = (
        write_urdf(tmp_path, visual_face_fraction=0.2),
        write_urdf(tmp_path, visual_face_fraction=1.0),
    )
    files = re.findall(r'filename="([^"]+)"', light.read_text())
    visuals = [f for f in files if f.endswith(".obj")]
    collisions = [f for f in files if f.endswith(".stl")]
    assert len(visuals) == 8 and len(collisions) == 8
    assert collisions == [
        f for f in re.findall(r'filename="([^"]+)"', full.read_text()) if f.endswith(".stl")
    ]
    for v in visuals:
        orig = trimesh.load(pybullet_iiwa_urdf().parent / "meshes" / Path(v).name, force="mesh")
        assert len(trimesh.load(v, force="mesh").faces) <= 0.21 * len(orig.faces) + 100
    qs = np.random.default_rng(0).uniform(-1.0, 1.0, (20, 7))
    m1, m2 = pin.buildModelFromUrdf(str(light)), pin.buildModelFromUrdf(str(full))
    d1, d2 = m1.createData(), m2.createData()
    for q in qs:
        pin.framesForwardKinematics(m1, d1, q)
        pin.framesForwardKinematics(m2, d2, q)
        tip = m1.getFrameId(TIP_LINK)
        assert d1.oMf[tip].homogeneous == pytest.approx(d2.oMf[tip].homogeneous)
