"""Robot loader: one folder per robot, no Python per robot.

`load_robot(name)` reads `robots/<name>/robot.toml`, loads the MJCF it names into MuJoCo, builds
the Pinocchio model from the same MJCF text (`pinocchio.buildModelFromMJCF`), and returns a
`Robot` holding both with the mapping between their conventions (docs/architecture.md).
robot.toml is checked against `robots/schema.py` first: a key no code reads is an error.

- MuJoCo free joint: qpos = [p, quat wxyz], qvel = [v_world, ω_local].
- Pinocchio free-flyer: q = [p, quat xyzw], v = [v_local, ω_local].
- Planar robots use slide/hinge root joints, which both engines order identically.

The cup (a free body) exists only in MuJoCo: Pinocchio models the robot's single tree. The
robot's coordinates come first in MuJoCo's qpos/qvel, scene objects after them.
"""

from __future__ import annotations

import tempfile
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import mujoco
import numba
import numpy as np
import pinocchio as pin

from robots import schema

ROBOTS_DIR = Path(__file__).resolve().parent


class RobotError(Exception):
    """Base of the robots package's errors."""


class UnknownRobotError(RobotError):
    def __init__(self, name: str, known: list[str]):
        super().__init__(f"unknown robot {name!r}; known robots: {', '.join(known) or '(none)'}")
        self.name, self.known = name, known


class RobotConfigError(RobotError):
    """robot.toml or MJCF inconsistent; the message names the file and the key."""


def list_robots() -> list[str]:
    """Names of the folders under robots/ that hold a robot.toml."""
    return sorted(p.parent.name for p in ROBOTS_DIR.glob("*/robot.toml"))


def list_scenarios(name: str) -> list[str]:
    return sorted(p.stem for p in (ROBOTS_DIR / name / "scenarios").glob("*.toml"))


@dataclass(frozen=True)
class SceneOptions:
    tray: bool = True
    cup: bool = True


@dataclass(frozen=True)
class Robot:
    """A robot loaded in both engines. Immutable; create MjData / pin.Data per user."""

    name: str
    folder: Path
    config: dict[str, Any]
    scene: SceneOptions
    mj_model: mujoco.MjModel = field(repr=False)
    pin_model: pin.Model = field(repr=False)
    mjcf_text: str = field(repr=False)
    keyframes: dict[str, np.ndarray] = field(repr=False, default_factory=dict)

    # --- config accessors -------------------------------------------------------------
    @property
    def planar(self) -> bool:
        return bool(self.config.get("planar", False))

    @property
    def wheel_radius_m(self) -> float:
        return float(self.config["geometry"]["wheel_radius_m"])

    @property
    def track_width_m(self) -> float | None:
        value = self.config["geometry"].get("track_width_m")
        return None if value is None else float(value)

    @property
    def frames(self) -> dict[str, Any]:
        return self.config["frames"]

    @property
    def body_joints(self) -> list[str]:
        return list(self.config["joints"]["body"])

    @property
    def wheel_joints(self) -> list[str]:
        return list(self.frames["wheel_joints"])

    @cached_property
    def actuator_names(self) -> list[str]:
        m = self.mj_model
        return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]

    @cached_property
    def torque_limits_nm(self) -> np.ndarray:
        """Per actuator, in actuator order (from the MJCF ctrlrange, checked against robot.toml)."""
        return np.abs(self.mj_model.actuator_ctrlrange[:, 1]).copy()

    # --- engine index maps ------------------------------------------------------------
    @cached_property
    def has_free_root(self) -> bool:
        return int(self.mj_model.jnt_type[0]) == int(mujoco.mjtJoint.mjJNT_FREE)

    @cached_property
    def nq_robot(self) -> int:
        """Length of the robot's part of MuJoCo's qpos (== Pinocchio nq)."""
        return self.pin_model.nq

    @cached_property
    def nv_robot(self) -> int:
        return self.pin_model.nv

    def mj_joint_qpos_adr(self, joint: str) -> int:
        return int(self.mj_model.jnt_qposadr[self._mj_joint_id(joint)])

    def mj_joint_dof_adr(self, joint: str) -> int:
        return int(self.mj_model.jnt_dofadr[self._mj_joint_id(joint)])

    def pin_joint_idx_q(self, joint: str) -> int:
        return int(self.pin_model.idx_qs[self._pin_joint_id(joint)])

    def pin_joint_idx_v(self, joint: str) -> int:
        return int(self.pin_model.idx_vs[self._pin_joint_id(joint)])

    def _mj_joint_id(self, joint: str) -> int:
        jid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if jid < 0:
            raise RobotConfigError(f"{self.name}: joint {joint!r} not in the MJCF")
        return jid

    def _pin_joint_id(self, joint: str) -> int:
        if not self.pin_model.existJointName(joint):
            raise RobotConfigError(f"{self.name}: joint {joint!r} not in the Pinocchio model")
        return int(self.pin_model.getJointId(joint))

    @cached_property
    def actuator_dof_adr_mj(self) -> np.ndarray:
        """MuJoCo dof index driven by each actuator (actuators act on single hinge joints)."""
        m = self.mj_model
        return np.array([m.jnt_dofadr[m.actuator_trnid[i, 0]] for i in range(m.nu)], dtype=int)

    @cached_property
    def actuator_idx_v_pin(self) -> np.ndarray:
        """Pinocchio velocity index driven by each actuator."""
        m = self.mj_model
        names = [
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0])
            for i in range(m.nu)
        ]
        return np.array([self.pin_joint_idx_v(n) for n in names], dtype=int)

    # --- conventions ------------------------------------------------------------------
    def mj_to_pin(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo (qpos, qvel) of the whole scene → Pinocchio (q, v) of the robot (new arrays;
        compiled for a free root: it runs every tick, and its numpy form cost ~10 µs)."""
        if not self.has_free_root:  # slide/hinge roots: the same coordinates in both engines
            return qpos[: self.nq_robot].copy(), qvel[: self.nv_robot].copy()
        return _free_root_mj_to_pin(qpos, qvel, self.nq_robot, self.nv_robot)

    def pin_to_mj(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pinocchio (q, v) → the robot's part of MuJoCo (qpos, qvel)."""
        qpos, qvel = np.array(q, dtype=float), np.array(v, dtype=float)
        if self.has_free_root:
            qpos[3], qpos[4:7] = q[6], q[3:6]
            qvel[:3] = quat_wxyz_to_matrix(qpos[3:7]) @ v[:3]
        return qpos, qvel

    def velocity_map_pin_to_mj(self, qpos: np.ndarray) -> np.ndarray:
        """T with v_pin = T @ qvel_mj (robot part): blockdiag(Rᵀ, I) for a free root."""
        T = np.eye(self.nv_robot)
        if self.has_free_root:
            T[:3, :3] = quat_wxyz_to_matrix(qpos[3:7]).T
        return T

    # --- data ------------------------------------------------------------------------
    def initial_qpos(self) -> np.ndarray:
        """The scene's qpos at the robot's initial keyframe."""
        key = self.config.get("initial", {}).get("keyframe", "init")
        if key not in self.keyframes:
            raise RobotConfigError(f"{self.name}: keyframe {key!r} not in the MJCF")
        qpos = self.mj_model.qpos0.copy()
        values = self.keyframes[key][: self.mj_model.nq]
        qpos[: len(values)] = values
        return qpos

    def make_mj_data(self) -> mujoco.MjData:
        """MjData at the initial keyframe, forward-computed."""
        data = mujoco.MjData(self.mj_model)
        data.qpos[:] = self.initial_qpos()
        mujoco.mj_forward(self.mj_model, data)
        return data

    def pin_mass_kg(self) -> float:
        return float(sum(self.pin_model.inertias[i].mass for i in range(self.pin_model.njoints)))


@numba.njit(cache=True)
def _free_root_mj_to_pin(qpos, qvel, nq, nv):
    """`Robot.mj_to_pin` of a free root: its quaternion wxyz → xyzw and its linear velocity
    world → local (v_local = Rᵀ v_world, R of the unit quaternion)."""
    q, v = qpos[:nq].copy(), qvel[:nv].copy()
    w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]
    q[3], q[4], q[5], q[6] = x, y, z, w
    a, b, c = qvel[0], qvel[1], qvel[2]  # v_world; v_local[j] = Σ_i R[i, j] v_world[i]
    v[0] = (
        (w * w + x * x - y * y - z * z) * a + 2.0 * (x * y + w * z) * b + 2.0 * (x * z - w * y) * c
    )
    v[1] = (
        2.0 * (x * y - w * z) * a + (w * w - x * x + y * y - z * z) * b + 2.0 * (y * z + w * x) * c
    )
    v[2] = (
        2.0 * (x * z + w * y) * a + 2.0 * (y * z - w * x) * b + (w * w - x * x - y * y + z * z) * c
    )
    return q, v


def quat_wxyz_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, dtype=float))
    return mat.reshape(3, 3)


def load_robot(name: str, tray: bool | None = None, cup: bool | None = None) -> Robot:
    """Load `robots/<name>` in MuJoCo and Pinocchio. `tray`/`cup` override the robot's defaults."""
    folder = ROBOTS_DIR / name
    if not (folder / "robot.toml").is_file():
        raise UnknownRobotError(name, list_robots())
    config = read_config(folder / "robot.toml")
    defaults = config.get("scene", {})
    tray = bool(defaults.get("tray", False)) if tray is None else tray
    cup = tray and (bool(defaults.get("cup", False)) if cup is None else cup)  # a cup needs a tray
    root = ET.parse(folder / config["mjcf"]).getroot()
    keyframes = _pop_keyframes(root)
    frames = config.get("frames", {})
    if not tray:
        _remove_body(root, frames.get("tray_body"))
    if not cup:
        _remove_body(root, frames.get("cup_body"))
    mj_text = ET.tostring(root, encoding="unicode")
    mj_model = _load_with(mujoco.MjModel.from_xml_path, mj_text, folder)
    _remove_body(root, frames.get("cup_body"))
    _remove_tags(root, ("actuator", "sensor", "contact", "equality"))
    pin_model = _load_with(pin.buildModelFromMJCF, ET.tostring(root, encoding="unicode"), folder)
    robot = Robot(
        name, folder, config, SceneOptions(tray, cup), mj_model, pin_model, mj_text, keyframes
    )
    _check_consistency(robot)
    return robot


def read_config(path: Path) -> dict[str, Any]:
    """robot.toml parsed and checked against `robots.schema` (RobotConfigError if not)."""
    try:
        config = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RobotConfigError(f"{path}: not valid TOML: {exc}") from exc
    schema.validate(config, path)
    return config


def _pop_keyframes(root: ET.Element) -> dict[str, np.ndarray]:
    """Keyframes are kept aside: removing a scene body changes nq, and MuJoCo rejects keys then."""
    keys = {
        k.get("name", ""): np.array(k.get("qpos", "").split(), dtype=float)
        for k in root.iter("key")
    }
    _remove_tags(root, ("keyframe",))
    return keys


def _remove_tags(root: ET.Element, tags: tuple[str, ...]) -> None:
    for parent in list(root.iter()):
        for child in list(parent):
            if child.tag in tags:
                parent.remove(child)


def _remove_body(root: ET.Element, body_name: str | None) -> None:
    for parent in root.iter():
        for child in list(parent):
            if child.tag == "body" and child.get("name") == body_name:
                parent.remove(child)
                return


def _load_with(loader, text: str, folder: Path):
    # Written next to the original so that relative asset paths (if any) resolve.
    with tempfile.NamedTemporaryFile("w", suffix=".xml", dir=folder, delete=True) as f:
        f.write(text)
        f.flush()
        return loader(f.name)


def _check_consistency(robot: Robot) -> None:
    cfg_limits = robot.config.get("actuators", {}).get("torque_limit_nm", {})
    unknown = sorted(set(cfg_limits) - set(robot.actuator_names))
    if unknown:
        raise RobotConfigError(
            f"{robot.folder / 'robot.toml'}: [actuators] torque_limit_nm names "
            f"{', '.join(unknown)}, not MJCF actuators; valid: {', '.join(robot.actuator_names)}"
        )
    for name, limit in zip(robot.actuator_names, robot.torque_limits_nm, strict=True):
        if name in cfg_limits and abs(float(cfg_limits[name]) - limit) > 1e-9:
            raise RobotConfigError(
                f"{robot.name}: actuator {name} ctrlrange {limit} != robot.toml {cfg_limits[name]}"
            )
    for joint in robot.body_joints + robot.wheel_joints:
        robot._mj_joint_id(joint)
        robot._pin_joint_id(joint)


def engine_agreement(robot: Robot, n_states: int = 100, seed: int = 0) -> float:
    """Max relative error between MuJoCo (mj_fullM, qfrc_bias) and Pinocchio (crba, nle).

    Random robot states; MuJoCo's free-joint velocity convention is mapped with
    qd_pin = T qd_mj, T = blockdiag(Rᵀ, I): M_mj = Tᵀ M_pin T, bias_mj = Tᵀ(nle + M_pin Ṫ qd_mj).
    """
    m, pm = robot.mj_model, robot.pin_model
    d, pd = mujoco.MjData(m), pm.createData()
    rng = np.random.default_rng(seed)
    nv = robot.nv_robot
    worst = 0.0
    for _ in range(n_states):
        d.qpos[:] = robot.initial_qpos()
        d.qpos[: robot.nq_robot] += rng.uniform(-0.5, 0.5, robot.nq_robot)
        if robot.has_free_root:
            d.qpos[3:7] /= np.linalg.norm(d.qpos[3:7])
        d.qvel[:] = 0.0
        d.qvel[:nv] = rng.normal(size=nv)
        mujoco.mj_forward(m, d)
        M_full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M_full)
        q, v = robot.mj_to_pin(d.qpos, d.qvel)
        M_pin = pin.crba(pm, pd, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        T = robot.velocity_map_pin_to_mj(d.qpos)
        T_dot_qd = np.zeros(nv)
        if robot.has_free_root:
            T_dot_qd[:3] = -np.cross(v[3:6], v[:3])
        M_mj = T.T @ M_pin @ T
        bias = T.T @ (pin.nle(pm, pd, q, v) + M_pin @ T_dot_qd)
        worst = max(
            worst,
            np.abs(M_mj - M_full[:nv, :nv]).max() / np.abs(M_full[:nv, :nv]).max(),
            np.abs(bias - d.qfrc_bias[:nv]).max() / max(np.abs(d.qfrc_bias[:nv]).max(), 1e-12),
        )
    return float(worst)
