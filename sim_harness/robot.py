"""The KUKA LBR iiwa 14 R820 with a flange, probe holder and SENSEI-sized gamma probe, as one URDF.

pybullet_data's `kuka_iiwa/model.urdf` carries the iiwa14 geometry; we wrap it (parse, patch the
velocity limits, point the meshes at pybullet_data, append fixed links) so that pybullet and
Pinocchio load the very same file and agree on every frame.
"""

from __future__ import annotations

import hashlib
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from gammapilot.common.atomic import atomic_write_text

# Real iiwa14 R820 joint velocity limits [rad/s] (KUKA data sheet); pybullet_data says 10 rad/s.
IIWA14_VELOCITY_LIMITS = (1.48, 1.48, 1.75, 1.31, 2.27, 2.36, 2.36)
JOINT_NAMES = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
FLANGE_LINK = "iiwa_flange"
HOLDER_LINK = "probe_holder"
PROBE_LINK = "gamma_probe"
TIP_LINK = "probe_tip"
N_JOINTS = 7

# A comfortable "probe pointing down, elbow up" posture [rad]: the IK posture target and the
# default initial configuration. Found by IK with the default base placement.
HOME_Q = np.array([0.0, 1.05, 0.0, -1.47, 0.0, 0.62, 0.0])


@dataclass(frozen=True)
class ProbeConfig:
    """Flange, holder and probe dimensions [m]. Defaults: iiwa flange, SENSEI drop-in probe."""

    flange_offset_m: float = 0.045  # link 7 frame to the flange face
    holder_length_m: float = 0.030
    holder_radius_m: float = 0.015
    probe_length_m: float = 0.035  # SENSEI: 35 mm long
    probe_radius_m: float = 0.006  # SENSEI: 12 mm diameter

    @property
    def tip_offset_m(self) -> float:
        """Distance from the link-7 frame to the probe tip along link 7's z axis [m]."""
        return self.flange_offset_m + self.holder_length_m + self.probe_length_m


@dataclass(frozen=True)
class RobotConfig:
    """Where the robot stands and what it holds.

    base_position_m: the base (link 0) origin in the world [m]. The default puts the base 0.55 m
    behind a tissue patch centred at the world origin (patch in the x-y plane, z up), from where
    every point of the patch is reachable with the probe perpendicular at 3 cm standoff.
    base_yaw_rad: rotation of the base about world z [rad].
    """

    base_position_m: tuple[float, float, float] = (-0.55, 0.0, 0.0)
    base_yaw_rad: float = 0.0
    probe: ProbeConfig = field(default_factory=ProbeConfig)

    def base_pose(self) -> np.ndarray:
        """T_world_base as a pose (x, y, z, qw, qx, qy, qz)."""
        h = 0.5 * self.base_yaw_rad
        return np.array([*self.base_position_m, np.cos(h), 0.0, 0.0, np.sin(h)])


def pybullet_iiwa_urdf() -> Path:
    """Path of pybullet_data's iiwa14 model (the file we wrap)."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"


def _cylinder_link(name: str, length: float, radius: float, rgba: str) -> ET.Element:
    """Return a link whose cylinder spans z in [0, length] of its frame, with a small inertia."""
    link = ET.Element("link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=f"0 0 {length / 2:.6f}", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value="0.05")
    ET.SubElement(
        inertial, "inertia", ixx="1e-5", ixy="0", ixz="0", iyy="1e-5", iyz="0", izz="1e-5"
    )
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        ET.SubElement(el, "origin", xyz=f"0 0 {length / 2:.6f}", rpy="0 0 0")
        geom = ET.SubElement(el, "geometry")
        ET.SubElement(geom, "cylinder", length=f"{length:.6f}", radius=f"{radius:.6f}")
        if tag == "visual":
            mat = ET.SubElement(el, "material", name=f"{name}_material")
            ET.SubElement(mat, "color", rgba=rgba)
    return link


def _frame_link(name: str) -> ET.Element:
    link = ET.Element("link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value="0.001")
    ET.SubElement(
        inertial, "inertia", ixx="1e-8", ixy="0", ixz="0", iyy="1e-8", iyz="0", izz="1e-8"
    )
    return link


def _fixed_joint(name: str, parent: str, child: str, z: float) -> ET.Element:
    j = ET.Element("joint", name=name, type="fixed")
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    ET.SubElement(j, "origin", xyz=f"0 0 {z:.6f}", rpy="0 0 0")
    return j


def urdf_text(probe: ProbeConfig | None = None, visual_mesh_dir: Path | None = None) -> str:
    """Return the wrapped iiwa14 + probe URDF as text (deterministic for a given ProbeConfig).

    visual_mesh_dir: where lighter copies of the link visual meshes lie (same file names, see
    write_urdf); collision meshes always stay pybullet_data's.
    """
    probe = probe or ProbeConfig()
    src = pybullet_iiwa_urdf()
    tree = ET.parse(src)
    robot = tree.getroot()
    robot.set("name", "iiwa14_gamma_probe")
    mesh_dir = src.parent
    for link in robot.iter("link"):
        for tag in ("visual", "collision"):
            for mesh in link.iter(tag):
                for m in mesh.iter("mesh"):
                    name = m.get("filename")
                    # Absolute mesh paths: the generated file may live anywhere (runs/ cache).
                    path = (mesh_dir / name).resolve()
                    if tag == "visual" and visual_mesh_dir is not None:
                        path = (Path(visual_mesh_dir) / Path(name).name).resolve()
                    m.set("filename", str(path))
    joints = {j.get("name"): j for j in robot.findall("joint")}
    for name, vmax in zip(JOINT_NAMES, IIWA14_VELOCITY_LIMITS, strict=True):
        joints[name].find("limit").set("velocity", f"{vmax}")
    robot.append(_cylinder_link(FLANGE_LINK, 0.005, 0.032, "0.25 0.25 0.25 1"))
    robot.append(
        _fixed_joint(
            "iiwa_flange_joint", "lbr_iiwa_link_7", FLANGE_LINK, probe.flange_offset_m - 0.005
        )
    )
    robot.append(
        _cylinder_link(
            HOLDER_LINK, probe.holder_length_m, probe.holder_radius_m, "0.15 0.15 0.18 1"
        )
    )
    robot.append(_fixed_joint("probe_holder_joint", FLANGE_LINK, HOLDER_LINK, 0.005))
    robot.append(
        _cylinder_link(PROBE_LINK, probe.probe_length_m, probe.probe_radius_m, "0.78 0.80 0.82 1")
    )
    robot.append(_fixed_joint("gamma_probe_joint", HOLDER_LINK, PROBE_LINK, probe.holder_length_m))
    # The tip frame: same orientation as link 7, so z points out of the tip along the probe axis.
    robot.append(_frame_link(TIP_LINK))
    robot.append(_fixed_joint("probe_tip_joint", PROBE_LINK, TIP_LINK, probe.probe_length_m))
    ET.indent(tree, space="  ")
    header = (
        '<?xml version="1.0" ?>\n'
        "<!-- Generated by gammapilot sim_harness.robot from pybullet_data kuka_iiwa/model.urdf:"
        " real iiwa14 velocity limits, flange, probe holder, gamma probe, tip frame. -->\n"
    )
    return header + ET.tostring(robot, encoding="unicode") + "\n"


def _write_visual_meshes(folder: Path, fraction: float) -> None:
    """Quadric-decimated copies of the link visual meshes, about `fraction` of their faces.

    The camera renders the arm every tick; the full meshes (15k triangles) cost about a sixth
    of a 128 x 128 TinyRenderer frame, and at laparoscope distance a fifth of them looks the
    same. Colours come from the URDF materials (the copies carry no MTL).
    """
    import trimesh

    src = pybullet_iiwa_urdf().parent / "meshes"
    for obj in sorted(src.glob("link_*.obj")):
        target = folder / obj.name
        if target.exists():
            continue
        mesh = trimesh.load(obj, force="mesh", process=False)
        light = mesh.simplify_quadric_decimation(
            face_count=max(100, int(len(mesh.faces) * fraction))
        )
        light.visual = trimesh.visual.ColorVisuals()
        text = trimesh.exchange.obj.export_obj(
            light,
            include_normals=True,
            include_color=False,
            include_texture=False,
            header=None,
            digits=6,
        )
        atomic_write_text(target, text)


def write_urdf(
    cache_dir: str | Path = "runs/robot",
    probe: ProbeConfig | None = None,
    visual_face_fraction: float = 0.2,
) -> Path:
    """Write the URDF into cache_dir (named by a hash of its content) and return its path.

    visual_face_fraction < 1 renders the arm with decimated copies of its visual meshes
    (written under cache_dir); 1.0 keeps pybullet_data's. Kinematics and collisions are the
    same either way.
    """
    if not 0.0 < visual_face_fraction <= 1.0:
        raise ValueError(f"visual_face_fraction must lie in (0, 1], got {visual_face_fraction}")
    mesh_dir = None
    if visual_face_fraction < 1.0:
        mesh_dir = Path(cache_dir) / f"iiwa_visual_{round(visual_face_fraction * 1000):04d}"
        _write_visual_meshes(mesh_dir, visual_face_fraction)
    text = urdf_text(probe, mesh_dir)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    path = Path(cache_dir) / f"iiwa14_gamma_probe_{digest}.urdf"
    if not path.exists():
        atomic_write_text(path, text)
    return path


def robot_config_dict(cfg: RobotConfig) -> dict:
    """Return a JSON-able description of the robot configuration (for dataset attributes)."""
    return asdict(cfg)
