"""Build robots/krang/krang.xml (MJCF) from the authors' Krang URDF.

Reproducible conversion:

    .venv/bin/python tools/build_krang_mjcf.py [--urdf URDF] [--init INIT] [--out XML]

reads the authors' URDF and the initial pose (13b_defaultInit.txt), by default from the
reference folder beside the repository (../shared/reference/krang/), and writes the committed
robots/krang/krang.xml (tests/robots/test_krang_model.py rebuilds it and compares). The
conventions and every modelling choice are documented in robots/krang/README.md.

Frames: the URDF is y-up with x lateral (x_urdf = robot right, z_urdf = robot backward). The MJCF
"Base" body frame is world-aligned at zero base pitch (x forward, y left, z up) with its origin on
the wheel-axle midpoint; every other link keeps its URDF link frame. The base pitch q1 of the
paper (eq 2) is then the rotation of "Base" about its +y axis; positive leans forward.
"""

from __future__ import annotations

import argparse
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
REFERENCE_DIR = REPO_ROOT.parent / "shared" / "reference" / "krang"
URDF_PATH = REFERENCE_DIR / "urdf" / "Krang-Software__experiments_common_Krang.urdf"
INIT_PATH = REFERENCE_DIR / "cfg" / "13b_defaultInit.txt"
OUTPUT_PATH = REPO_ROOT / "robots" / "krang" / "krang.xml"

WHEEL_RADIUS_M = 0.25
WHEEL_HALF_WIDTH_M = 0.04  # 8 cm wide tyre; the URDF wheel is a mesh without size
WHEEL_MASS_KG = 4.66
# Stiffer tyre contact (time constant 5 timesteps): the default 0.02 s lets the axle sink 0.3 mm,
# which shrinks the rolling radius by 0.12 % and reads as odometry "slip".
TYRE_SOLREF = "0.005 1"
JOINT_DAMPING_NMS = 0.5  # viscous friction of the authors' DART simulation (field notes)
DROPPED_LINKS = ("lgPlate1", "lgPlate2", "rgPlate1", "rgPlate2")  # 0.0001 kg, no collision
# URDF base-link coordinates -> MJCF Base-body coordinates (columns: images of x_u, y_u, z_u).
R_BASE_FROM_URDF = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# Gripper tool point: the URDF mount point of the finger plates (joints LMotorPlate1/2).
TOOL_POINT_IN_GRIPPER_M = (0.0, 0.0, 0.127)
# tauLim of 13b_controlParams_HEAD.cfg line 7: tau1 = 300 N·m on -(tauL + tauR) -> 150 per wheel.
TORQUE_LIMIT_NM = {
    "JLWheel": 150.0,
    "JRWheel": 150.0,
    "JWaist": 740.0,
    "JTorso": 370.0,
    "JKinect": 10.0,
    **{
        f"LJ{i}": t for i, t in zip("123456", (370.0, 370.0, 175.0, 175.0, 40.0, 40.0), strict=True)
    },
    "LJFT": 9.5,
    **{
        f"RJ{i}": t for i, t in zip("123456", (370.0, 370.0, 175.0, 175.0, 40.0, 40.0), strict=True)
    },
    "RJFT": 9.5,
}
ACTUATED_JOINTS = tuple(TORQUE_LIMIT_NM)
UNLIMITED_JOINTS = ("JLWheel", "JRWheel")
TRAY_SIZE_M = (0.30, 0.40, 0.01)  # depth (x) x width (y) x thickness, heading-aligned
TRAY_MASS_KG = 0.5
TRAY_RIM_HEIGHT_M = 0.02
TRAY_CLEAR_OF_GEOMS = ("Base_box", "Spine_box")  # the tray sits in front of these
TRAY_CLEARANCE_M = 0.03
TRAY_CUP_FRICTION = 0.30  # 13b_controlParams_HEAD.cfg line 6
CUP_RADIUS_M = 0.035
CUP_HEIGHT_M = 0.10
CUP_MASS_KG = 0.2
# Contact bits: robot geoms touch only the floor; the tray touches floor and cup; the cup touches
# floor and tray. (a, b) collide iff (a.contype & b.conaffinity) or (b.contype & a.conaffinity).
BITS = {"floor": (1, 1), "robot": (2, 1), "tray": (4, 1), "cup": (8, 5)}


@dataclass
class UrdfLink:
    name: str
    mass_kg: float
    com_m: np.ndarray
    box_size_m: np.ndarray | None = None
    box_pos_m: np.ndarray | None = None
    box_rot: np.ndarray | None = None


@dataclass
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    xyz_m: np.ndarray
    rot: np.ndarray
    axis: np.ndarray
    lower_rad: float
    upper_rad: float


@dataclass
class UrdfRobot:
    links: dict[str, UrdfLink] = field(default_factory=dict)
    joints: list[UrdfJoint] = field(default_factory=list)

    def child_joints(self, link: str) -> list[UrdfJoint]:
        return [j for j in self.joints if j.parent == link and j.child not in DROPPED_LINKS]


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cx, sx, cy, sy, cz, sz = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _vec(text: str | None, default: str = "0 0 0") -> np.ndarray:
    return np.array([float(v) for v in (text or default).split()])


def _origin(elem: ET.Element | None) -> tuple[np.ndarray, np.ndarray]:
    if elem is None:
        return np.zeros(3), np.eye(3)
    return _vec(elem.get("xyz")), rpy_to_matrix(_vec(elem.get("rpy")))


def parse_urdf(path: Path) -> UrdfRobot:
    root = ET.parse(path).getroot()
    robot = UrdfRobot()
    for le in root.findall("link"):
        inertial = le.find("inertial")
        com, _ = _origin(inertial.find("origin"))
        link = UrdfLink(le.get("name"), float(inertial.find("mass").get("value")), com)
        box = le.find("collision/geometry/box")
        if box is not None:
            link.box_size_m = _vec(box.get("size"))
            link.box_pos_m, link.box_rot = _origin(le.find("collision/origin"))
        robot.links[link.name] = link
    for je in root.findall("joint"):
        xyz, rot = _origin(je.find("origin"))
        limit = je.find("limit")
        robot.joints.append(
            UrdfJoint(
                je.get("name"),
                je.get("type"),
                je.find("parent").get("link"),
                je.find("child").get("link"),
                xyz,
                rot,
                _vec(je.find("axis").get("xyz")),
                float(limit.get("lower")),
                float(limit.get("upper")),
            )
        )
    return robot


def box_inertia_about_com(link: UrdfLink) -> np.ndarray:
    """Uniform box of the link's mass (collision box), about the URDF CoM (parallel axis)."""
    a, b, c = link.box_size_m
    m = link.mass_kg
    i_box = (
        link.box_rot
        @ np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
        @ link.box_rot.T
        * (m / 12.0)
    )
    d = link.box_pos_m - link.com_m
    return i_box + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))


def fmt(values, digits: int = 9) -> str:
    return " ".join(f"{0.0 if abs(v) < 1e-15 else v:.{digits}g}" for v in np.ravel(values))


def mat_to_quat(rot: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=float).ravel())
    return quat


def fullinertia(inertia: np.ndarray) -> str:
    """MJCF fullinertia order: ixx iyy izz ixy ixz iyz."""
    i = inertia
    return fmt([i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]])


@dataclass
class LinkPlacement:
    """Where a URDF link frame sits in its MJCF body frame (identity except for Base)."""

    rot: np.ndarray
    offset_m: np.ndarray

    def point(self, p: np.ndarray) -> np.ndarray:
        return self.rot @ p + self.offset_m


IDENTITY = LinkPlacement(np.eye(3), np.zeros(3))


def robot_geom(parent: ET.Element, name: str, **attrs: str) -> ET.Element:
    contype, conaffinity = BITS["robot"]
    return ET.SubElement(
        parent, "geom", name=name, contype=str(contype), conaffinity=str(conaffinity), **attrs
    )


def add_link_content(body: ET.Element, link: UrdfLink, place: LinkPlacement) -> None:
    inertia = place.rot @ box_inertia_about_com(link) @ place.rot.T
    ET.SubElement(
        body,
        "inertial",
        pos=fmt(place.point(link.com_m)),
        mass=fmt([link.mass_kg]),
        fullinertia=fullinertia(inertia),
    )
    robot_geom(
        body,
        f"{link.name}_box",
        type="box",
        size=fmt(link.box_size_m / 2),
        pos=fmt(place.point(link.box_pos_m)),
        quat=fmt(mat_to_quat(place.rot @ link.box_rot)),
        material="body",
    )


def add_joint(body: ET.Element, joint: UrdfJoint, axis: np.ndarray) -> None:
    attrs = {
        "name": joint.name,
        "type": "hinge",
        "axis": fmt(axis),
        "damping": fmt([JOINT_DAMPING_NMS]),
        "armature": "0",
    }
    if joint.name not in UNLIMITED_JOINTS:
        attrs["range"] = fmt([joint.lower_rad, joint.upper_rad])
    ET.SubElement(body, "joint", **attrs)


def add_wheel(base: ET.Element, joint: UrdfJoint, place: LinkPlacement) -> None:
    """Wheel body frame is Base-aligned; the axis is +y so positive rotation rolls forward."""
    body = ET.SubElement(base, "body", name=joint.child, pos=fmt(place.point(joint.xyz_m)))
    i_diam = WHEEL_MASS_KG * WHEEL_RADIUS_M**2 / 4.0  # uniform thin disc
    i_axis = WHEEL_MASS_KG * WHEEL_RADIUS_M**2 / 2.0
    ET.SubElement(
        body,
        "inertial",
        pos="0 0 0",
        mass=fmt([WHEEL_MASS_KG]),
        diaginertia=fmt([i_diam, i_axis, i_diam]),
    )
    add_joint(body, joint, np.array([0.0, 1.0, 0.0]))
    # Contact: a sphere of the wheel radius touches the floor in ONE point under the axle. A
    # cylinder touches at both rim edges, and turning then scrubs those points sideways: a yaw
    # friction torque the rolling model (eq 2) has not got, which left Krang's heading short of
    # its target. The cylinder stays as the visual.
    robot_geom(
        body,
        f"{joint.child}_tyre",
        type="sphere",
        size=fmt([WHEEL_RADIUS_M]),
        friction="1.5 0.02 0.001",
        condim="3",
        priority="1",
        solref=TYRE_SOLREF,
        rgba="0 0 0 0",
    )
    ET.SubElement(
        body,
        "geom",
        name=f"{joint.child}_rim",
        type="cylinder",
        contype="0",
        conaffinity="0",
        size=fmt([WHEEL_RADIUS_M, WHEEL_HALF_WIDTH_M]),
        quat=fmt(mat_to_quat(np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]))),
        material="tyre",
    )


def add_link_body(
    parent: ET.Element, robot: UrdfRobot, joint: UrdfJoint, place: LinkPlacement
) -> ET.Element:
    body = ET.SubElement(
        parent,
        "body",
        name=joint.child,
        pos=fmt(place.point(joint.xyz_m)),
        quat=fmt(mat_to_quat(place.rot @ joint.rot), digits=12),
    )
    link = robot.links[joint.child]
    add_joint(body, joint, joint.axis)
    add_link_content(body, link, IDENTITY)
    add_sites(body, link.name)
    for child in robot.child_joints(link.name):
        add_link_body(body, robot, child, IDENTITY)
    return body


def add_sites(body: ET.Element, link: str) -> None:
    if link in ("lGripper", "rGripper"):
        name = "left_ee" if link == "lGripper" else "right_ee"
        ET.SubElement(
            body,
            "site",
            name=name,
            pos=fmt(TOOL_POINT_IN_GRIPPER_M),
            size="0.02",
            rgba="1 0.2 0.2 1",
        )
    if link == "Kinect":
        # Line of sight is -z of the Kinect link frame; the site's +x points along it.
        rot = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]).T
        ET.SubElement(
            body,
            "site",
            name="gaze",
            pos="0 -0.0251 -0.05",
            quat=fmt(mat_to_quat(rot)),
            size="0.015",
            rgba="0.2 0.2 1 1",
        )


def build_robot(world: ET.Element, robot: UrdfRobot) -> ET.Element:
    wheels = [j for j in robot.joints if j.name in ("JLWheel", "JRWheel")]
    axle_mid_urdf = np.mean([j.xyz_m for j in wheels], axis=0)
    place = LinkPlacement(R_BASE_FROM_URDF, -R_BASE_FROM_URDF @ axle_mid_urdf)
    base = ET.SubElement(world, "body", name="Base", pos=fmt([0, 0, WHEEL_RADIUS_M]))
    ET.SubElement(base, "freejoint", name="root")
    add_link_content(base, robot.links["Base"], place)
    for joint in robot.child_joints("Base"):
        if joint in wheels:
            add_wheel(base, joint, place)
        else:
            add_link_body(base, robot, joint, place)
    return base


def mjcf_skeleton() -> ET.Element:
    root = ET.Element("mujoco", model="krang")
    ET.SubElement(root, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    ET.SubElement(root, "option", timestep="0.001", integrator="implicitfast")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth="1280", offheight="960")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(
        asset,
        "texture",
        name="grid",
        type="2d",
        builtin="checker",
        width="512",
        height="512",
        rgb1="0.82 0.84 0.86",
        rgb2="0.68 0.70 0.72",
    )
    ET.SubElement(asset, "material", name="grid", texture="grid", texrepeat="8 8")
    ET.SubElement(asset, "material", name="body", rgba="0.55 0.58 0.62 1")
    ET.SubElement(asset, "material", name="tyre", rgba="0.12 0.12 0.12 1")
    ET.SubElement(asset, "material", name="tray", rgba="0.80 0.55 0.25 1")
    ET.SubElement(asset, "material", name="cup", rgba="0.15 0.45 0.85 1")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", name="sun", pos="2 -2 4", dir="-0.4 0.4 -1", directional="true")
    contype, conaffinity = BITS["floor"]
    ET.SubElement(
        world,
        "geom",
        name="floor",
        type="plane",
        size="0 0 0.05",
        material="grid",
        friction="1.5 0.02 0.001",
        contype=str(contype),
        conaffinity=str(conaffinity),
    )
    return root


def add_actuators(root: ET.Element) -> None:
    actuator = ET.SubElement(root, "actuator")
    for name, limit in TORQUE_LIMIT_NM.items():
        ET.SubElement(
            actuator,
            "motor",
            name=name,
            joint=name,
            gear="1",
            ctrllimited="true",
            ctrlrange=fmt([-limit, limit]),
        )


@dataclass
class TrayMount:
    """Tray pose in the left gripper body frame (weld), and the cup pose in world."""

    pos_m: np.ndarray
    quat: np.ndarray


def add_tray(gripper: ET.Element, mount: TrayMount) -> None:
    tray = ET.SubElement(
        gripper,
        "body",
        name="tray",
        pos=fmt(mount.pos_m, digits=12),
        quat=fmt(mount.quat, digits=12),
    )
    lx, ly, lz = TRAY_SIZE_M
    # The rim is a massless contact lip; the plate carries the tray's mass.
    inertia = TRAY_MASS_KG / 12.0 * np.array([ly**2 + lz**2, lx**2 + lz**2, lx**2 + ly**2])
    ET.SubElement(
        tray,
        "inertial",
        pos=fmt([0, 0, -lz / 2]),
        mass=fmt([TRAY_MASS_KG]),
        diaginertia=fmt(inertia),
    )
    contype, conaffinity = BITS["tray"]
    common = {
        "contype": str(contype),
        "conaffinity": str(conaffinity),
        "material": "tray",
        "friction": fmt([TRAY_CUP_FRICTION, 0.005, 0.0001]),
    }
    ET.SubElement(
        tray,
        "geom",
        name="tray_plate",
        type="box",
        size=fmt([lx / 2, ly / 2, lz / 2]),
        pos=fmt([0, 0, -lz / 2]),
        **common,
    )
    rim = TRAY_RIM_HEIGHT_M
    for side, (px, py, sx, sy) in {
        "front": (lx / 2, 0, 0.005, ly / 2),
        "back": (-lx / 2, 0, 0.005, ly / 2),
        "left": (0, ly / 2, lx / 2, 0.005),
        "right": (0, -ly / 2, lx / 2, 0.005),
    }.items():
        ET.SubElement(
            tray,
            "geom",
            name=f"tray_rim_{side}",
            type="box",
            size=fmt([sx, sy, rim / 2]),
            pos=fmt([px, py, rim / 2]),
            **common,
        )
    ET.SubElement(tray, "site", name="tray_center", pos="0 0 0", size="0.01", rgba="0 1 0 1")


def add_cup(world: ET.Element) -> None:
    cup = ET.SubElement(world, "body", name="cup", pos=fmt([0.5, 0, CUP_HEIGHT_M / 2 + 1.0]))
    ET.SubElement(cup, "freejoint", name="cup_root")
    r, h, m = CUP_RADIUS_M, CUP_HEIGHT_M, CUP_MASS_KG
    i_diam = m * (3 * r * r + h * h) / 12.0
    ET.SubElement(
        cup,
        "inertial",
        pos="0 0 0",
        mass=fmt([m]),
        diaginertia=fmt([i_diam, i_diam, m * r * r / 2.0]),
    )
    contype, conaffinity = BITS["cup"]
    ET.SubElement(
        cup,
        "geom",
        name="cup_shell",
        type="cylinder",
        size=fmt([r, h / 2]),
        friction=fmt([TRAY_CUP_FRICTION, 0.005, 0.0001]),
        condim="4",
        contype=str(contype),
        conaffinity=str(conaffinity),
        material="cup",
    )
    ET.SubElement(
        cup, "site", name="cup_bottom", pos=fmt([0, 0, -h / 2]), size="0.01", rgba="1 1 0 1"
    )


def read_init_pose(path: Path) -> dict[str, float]:
    """13b_defaultInit.txt: heading, qBase, x, y, z, qLWheel, qRWheel, waist, torso, kinect,
    7 left-arm, 7 right-arm. The waist -4.2976 is wrapped by +2*pi into the URDF range [0, 2.7]."""
    values = [float(v) for v in path.read_text().split()]
    waist = values[7] + 2.0 * math.pi if values[7] < 0.0 else values[7]
    names = (
        ["JWaist", "JTorso", "JKinect"]
        + [f"LJ{i}" for i in "123456"]
        + ["LJFT"]
        + [f"RJ{i}" for i in "123456"]
        + ["RJFT"]
    )
    return dict(zip(names, [waist] + values[8:24], strict=True))


def pitch_quat(pitch_rad: float) -> np.ndarray:
    return np.array([math.cos(pitch_rad / 2), 0.0, math.sin(pitch_rad / 2), 0.0])


def robot_qpos(model: mujoco.MjModel, pitch_rad: float, pose: dict[str, float]) -> np.ndarray:
    qpos = model.qpos0.copy()
    qpos[0:3] = [0.0, 0.0, WHEEL_RADIUS_M]
    qpos[3:7] = pitch_quat(pitch_rad)
    for name, value in pose.items():
        qpos[model.joint(name).qposadr[0]] = value
    return qpos


def com_offset_x_m(model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray) -> float:
    """Horizontal (heading x) CoM offset of the robot + tray (no cup) from the axle midpoint."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    cup = model.body("cup").id
    masses = model.body_mass.copy()
    masses[cup] = 0.0
    com = (masses[:, None] * data.xipos).sum(axis=0) / masses.sum()
    return float(com[0] - data.qpos[0])


def balance_pitch(model: mujoco.MjModel, pose: dict[str, float], guess: float) -> float:
    """Newton iteration (finite-difference slope) on the CoM x offset over the axle."""
    data = mujoco.MjData(model)
    pitch = guess
    for _ in range(50):
        f = com_offset_x_m(model, data, robot_qpos(model, pitch, pose))
        if abs(f) < 1e-12:
            break
        df = (com_offset_x_m(model, data, robot_qpos(model, pitch + 1e-6, pose)) - f) / 1e-6
        pitch -= f / df
    return pitch


def geom_corners_w(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """World coordinates of the 8 corners of a box geom."""
    g = model.geom(name).id
    half, rot = model.geom_size[g], data.geom_xmat[g].reshape(3, 3)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return data.geom_xpos[g] + (signs * half) @ rot.T


def tray_mount(model: mujoco.MjModel, qpos: np.ndarray) -> TrayMount:
    """Level, heading-aligned tray centred on the robot's midline, in front of the base and spine,
    its top 1 cm below the lowest point of the left gripper, welded to the left gripper.

    The 13b arm pose does not bring the two grippers together (left gripper low and in front,
    right arm raised to the side), so the tray hangs on a rigid virtual handle from lGripper."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    body_front_x = max(geom_corners_w(model, data, g)[:, 0].max() for g in TRAY_CLEAR_OF_GEOMS)
    gripper_bottom_z = geom_corners_w(model, data, "lGripper_box")[:, 2].min()
    center_w = np.array(
        [body_front_x + TRAY_SIZE_M[0] / 2 + TRAY_CLEARANCE_M, 0.0, gripper_bottom_z - 0.01]
    )
    gripper = model.body("lGripper").id
    rot_gw = data.xmat[gripper].reshape(3, 3)
    pos_in_gripper = rot_gw.T @ (center_w - data.xpos[gripper])
    return TrayMount(pos_in_gripper, mat_to_quat(rot_gw.T))


def build_xml(robot: UrdfRobot, mount: TrayMount | None, key_qpos: np.ndarray | None) -> ET.Element:
    root = mjcf_skeleton()
    world = root.find("worldbody")
    build_robot(world, robot)
    if mount is not None:
        gripper = next(b for b in world.iter("body") if b.get("name") == "lGripper")
        add_tray(gripper, mount)
    add_cup(world)
    add_actuators(root)
    if key_qpos is not None:
        keyframe = ET.SubElement(root, "keyframe")
        ET.SubElement(keyframe, "key", name="init", qpos=fmt(key_qpos, digits=12))
    return root


def to_model(root: ET.Element) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def cup_qpos_on_tray(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    center = data.site("tray_center").xpos.copy()
    return np.concatenate([center + [0.0, 0.0, CUP_HEIGHT_M / 2], [1.0, 0.0, 0.0, 0.0]])


def solve_initial_state(robot: UrdfRobot, pose: dict[str, float]) -> tuple[TrayMount, np.ndarray]:
    """Fixed point: tray placement depends on the pitch, the balancing pitch on the tray."""
    mount = TrayMount(np.zeros(3), np.array([1.0, 0, 0, 0]))
    pitch = 0.0
    for _ in range(10):
        model = to_model(build_xml(robot, mount, None))
        pitch = balance_pitch(model, pose, pitch)
        new_mount = tray_mount(model, robot_qpos(model, pitch, pose))
        converged = np.allclose(new_mount.pos_m, mount.pos_m, atol=1e-12)
        mount = new_mount
        if converged:
            break
    model = to_model(build_xml(robot, mount, None))
    pitch = balance_pitch(model, pose, pitch)
    qpos = robot_qpos(model, pitch, pose)
    cup_adr = model.joint("cup_root").qposadr[0]
    qpos[cup_adr : cup_adr + 7] = cup_qpos_on_tray(model, qpos)
    return mount, qpos


HEADER = """
  Golem Krang, generated by tools/build_krang_mjcf.py from
  Krang-Software__experiments_common_Krang.urdf (see robots/krang/README.md). Do not edit by hand.
  Frames: world z-up; Base body x forward, y left, z up at zero pitch, origin on the wheel-axle
  midpoint. Wheel axes +y (positive rolls forward). Links below Base keep their URDF frames.
"""


def write_mjcf(root: ET.Element, path: Path) -> None:
    root.insert(0, ET.Comment(HEADER))
    ET.indent(root, space="  ")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(ET.tostring(root, encoding="unicode") + "\n")


def render_png(mjcf_path: Path, png_path: Path) -> None:
    """Two views of the keyframe (front three-quarter, left side); needs MUJOCO_GL=egl/osmesa."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model = mujoco.MjModel.from_xml_path(str(mjcf_path))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("init").id)
    mujoco.mj_forward(model, data)
    views = []
    with mujoco.Renderer(model, 720, 720) as renderer:
        for azimuth, elevation in ((-150.0, -20.0), (-90.0, -5.0)):
            camera = mujoco.MjvCamera()
            camera.lookat[:] = [0.1, 0.0, 0.65]
            camera.distance, camera.azimuth, camera.elevation = 2.6, azimuth, elevation
            renderer.update_scene(data, camera)
            views.append(renderer.render())
    png_path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(png_path, np.concatenate(views, axis=1))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--urdf", type=Path, default=URDF_PATH, help="the robot's URDF")
    parser.add_argument(
        "--init", type=Path, default=INIT_PATH, help="initial pose (13b_defaultInit.txt format)"
    )
    parser.add_argument("--out", type=Path, default=OUTPUT_PATH)
    parser.add_argument("--render", type=Path, help="also write a PNG of the keyframe here")
    args = parser.parse_args(argv)
    for flag, path in (("--urdf", args.urdf), ("--init", args.init)):
        if not path.is_file():
            parser.error(f"{flag} {path}: no such file")
    robot = parse_urdf(args.urdf)
    pose = read_init_pose(args.init)
    mount, qpos = solve_initial_state(robot, pose)
    root = build_xml(robot, mount, qpos)
    write_mjcf(root, args.out)
    model = to_model(root)
    print(
        f"wrote {args.out}: nq={model.nq} nv={model.nv} nu={model.nu} "
        f"base pitch={2 * math.atan2(qpos[5], qpos[3]):.6f} rad "
        f"mass={model.body_mass.sum():.4f} kg"
    )
    if args.render:
        render_png(args.out, args.render)


if __name__ == "__main__":
    main()
