"""Properties of robots/krang/krang.xml: MuJoCo and Pinocchio load the same file and agree."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

KRANG_DIR = Path(__file__).resolve().parents[2] / "robots" / "krang"
MJCF_PATH = KRANG_DIR / "krang.xml"
ROBOT_QPOS_SIZE = 7 + 19  # free joint + 19 hinges; the cup's free joint follows
WHEEL_RADIUS_M = 0.25
BODY_JOINTS = (
    ["JWaist", "JTorso", "JKinect"]
    + [f"LJ{i}" for i in "123456"]
    + ["LJFT"]
    + [f"RJ{i}" for i in "123456"]
    + ["RJFT"]
)
TORQUE_LIMIT_NM = {
    "JLWheel": 150.0,
    "JRWheel": 150.0,
    "JWaist": 740.0,
    "JTorso": 370.0,
    "JKinect": 10.0,
}
for _side in "LR":
    TORQUE_LIMIT_NM.update(
        zip(
            [f"{_side}J{i}" for i in "123456"] + [f"{_side}JFT"],
            [370.0, 370.0, 175.0, 175.0, 40.0, 40.0, 9.5],
            strict=True,
        )
    )


def _find_body(root: ET.Element, name: str) -> tuple[ET.Element, ET.Element]:
    """(parent, body) of the body element named `name`."""
    for parent in root.iter():
        for child in parent.findall("body"):
            if child.get("name") == name:
                return parent, child
    raise KeyError(name)


def _xml_without_cup() -> ET.Element:
    """What the loader does with scene cup=false: drop the cup body, truncate the keyframe."""
    root = ET.parse(MJCF_PATH).getroot()
    parent, cup = _find_body(root, "cup")
    parent.remove(cup)
    for key in root.iter("key"):
        key.set("qpos", " ".join(key.get("qpos").split()[:ROBOT_QPOS_SIZE]))
    return root


def _write(root: ET.Element, tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    path.write_text(ET.tostring(root, encoding="unicode"))
    return path


def _key_qpos(model: mujoco.MjModel) -> np.ndarray:
    return model.key("init").qpos.copy()


def _fixed_base_xml(slides: tuple[str, ...] = ()) -> ET.Element:
    """Copy with the root free joint replaced by `slides` (world x/z slides) or by nothing
    (base welded) at the keyframe pitch, so the robot can be held without a balance controller."""
    model = mujoco.MjModel.from_xml_path(str(MJCF_PATH))
    key = _key_qpos(model)
    root = ET.parse(MJCF_PATH).getroot()
    _, base = _find_body(root, "Base")
    base.remove(base.find("freejoint"))
    base.set("pos", " ".join(f"{v:.12g}" for v in key[0:3]))
    base.set("quat", " ".join(f"{v:.12g}" for v in key[3:7]))
    rot_wb = np.zeros(9)
    mujoco.mju_quat2Mat(rot_wb, key[3:7])
    for i, axis in enumerate(slides):
        axis_in_base = rot_wb.reshape(3, 3).T @ {"x": [1.0, 0, 0], "z": [0, 0, 1.0]}[axis]
        base.insert(
            i,
            ET.Element(
                "joint",
                name=f"root_{axis}",
                type="slide",
                axis=" ".join(f"{v:.12g}" for v in axis_in_base),
            ),
        )
    for key_elem in root.iter("key"):
        values = key_elem.get("qpos").split()
        key_elem.set("qpos", " ".join(["0"] * len(slides) + values[7:]))
    return root


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MJCF_PATH))


@pytest.fixture(scope="module")
def engines(tmp_path_factory) -> tuple[mujoco.MjModel, pin.Model]:
    path = _write(_xml_without_cup(), tmp_path_factory.mktemp("krang"), "krang_nocup.xml")
    return mujoco.MjModel.from_xml_path(str(path)), pin.buildModelFromMJCF(str(path))


def test_actuators_are_the_19_joints_with_torque_limits(mj_model):
    assert mj_model.nu == 19
    for name, limit in TORQUE_LIMIT_NM.items():
        act = mj_model.actuator(name)
        assert mj_model.joint(act.trnid[0]).name == name
        assert act.gear[0] == 1.0
        assert mj_model.actuator_ctrllimited[act.id]
        np.testing.assert_allclose(act.ctrlrange, [-limit, limit])


def test_joints_damped_without_armature_and_wheels_unlimited(mj_model):
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    hinges = [j for j in range(mj_model.njnt) if mj_model.jnt_type[j] == hinge]
    assert len(hinges) == 19
    for j in hinges:
        dof = mj_model.jnt_dofadr[j]
        assert mj_model.dof_damping[dof] == 0.5
        assert mj_model.dof_armature[dof] == 0.0
        is_wheel = mj_model.joint(j).name in ("JLWheel", "JRWheel")
        assert bool(mj_model.jnt_limited[j]) == (not is_wheel)


def test_wheel_axes_lateral_left_wheel_at_plus_y(mj_model):
    data = mujoco.MjData(mj_model)
    mujoco.mj_kinematics(mj_model, data)  # qpos0: zero pitch
    for name, side in (("JLWheel", 1.0), ("JRWheel", -1.0)):
        joint = mj_model.joint(name)
        np.testing.assert_allclose(mj_model.jnt_axis[joint.id], [0.0, 1.0, 0.0])
        body = mj_model.body(joint.bodyid[0])
        np.testing.assert_allclose(mj_model.body_pos[body.id], [0.0, side * 0.3575, 0.0])


def test_robot_mass_matches_urdf(mj_model):
    cup, tray = mj_model.body("cup").id, mj_model.body("tray").id
    robot_kg = mj_model.body_mass.sum() - mj_model.body_mass[cup] - mj_model.body_mass[tray]
    assert abs(robot_kg - 142.64) / 142.64 < 0.01


def test_keyframe_com_over_axle_and_wheels_on_ground(mj_model):
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("init").id)
    mujoco.mj_forward(mj_model, data)
    masses = mj_model.body_mass.copy()
    masses[mj_model.body("cup").id] = 0.0
    com_w = masses @ data.xipos / masses.sum()
    axle_mid_w = data.xpos[mj_model.body("Base").id]
    # Heading frame = world here (heading 0): x from pitch; y from the asymmetric arm pose.
    assert np.hypot(*(com_w[:2] - axle_mid_w[:2])) < 1e-3
    assert abs(com_w[0] - axle_mid_w[0]) < 1e-9
    assert axle_mid_w[2] == pytest.approx(WHEEL_RADIUS_M)
    np.testing.assert_allclose(data.qpos[[4, 6]], [0.0, 0.0])  # pure pitch about y


def test_tray_level_in_front_and_cup_on_it(mj_model):
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("init").id)
    mujoco.mj_forward(mj_model, data)
    tray_z_axis = data.site("tray_center").xmat.reshape(3, 3)[:, 2]
    np.testing.assert_allclose(tray_z_axis, [0, 0, 1], atol=1e-9)
    assert data.site("tray_center").xpos[0] > 0.3
    np.testing.assert_allclose(
        data.site("cup_bottom").xpos, data.site("tray_center").xpos, atol=1e-9
    )
    assert mj_model.body("cup").id == mj_model.nbody - 1


def _pin_state(model_mj, qpos, qvel):
    quat_wxyz = qpos[3:7]
    rot_wb = np.zeros(9)
    mujoco.mju_quat2Mat(rot_wb, quat_wxyz)
    rot_wb = rot_wb.reshape(3, 3)
    q = np.concatenate([qpos[:3], quat_wxyz[[1, 2, 3, 0]], qpos[7:]])
    v_local = rot_wb.T @ qvel[:3]
    v = np.concatenate([v_local, qvel[3:]])
    return q, v, rot_wb


def test_mujoco_and_pinocchio_agree_on_mass_matrix_and_bias(engines):
    model_mj, model_pin = engines
    data_mj, data_pin = mujoco.MjData(model_mj), model_pin.createData()
    assert [model_pin.names[i] for i in range(2, model_pin.njoints)] == [
        model_mj.joint(j).name for j in range(1, model_mj.njnt)
    ]
    rng = np.random.default_rng(7)
    nv = model_mj.nv
    for _ in range(20):
        qpos = model_mj.qpos0.copy()
        qpos[:3] = rng.normal(size=3)
        quat = rng.normal(size=4)
        qpos[3:7] = quat / np.linalg.norm(quat)
        qpos[7:] = rng.uniform(-1.5, 1.5, size=model_mj.nq - 7)
        qvel = rng.normal(size=nv)
        data_mj.qpos[:], data_mj.qvel[:] = qpos, qvel
        mujoco.mj_forward(model_mj, data_mj)
        mass_mj = np.zeros((nv, nv))
        mujoco.mj_fullM(model_mj, data_mj, mass_mj)

        q, v, rot_wb = _pin_state(model_mj, qpos, qvel)
        mass_pin = pin.crba(model_pin, data_pin, q)
        mass_pin = np.triu(mass_pin) + np.triu(mass_pin, 1).T
        nle_pin = pin.nle(model_pin, data_pin, q, v)
        transform = np.eye(nv)
        transform[:3, :3] = rot_wb.T
        drift = np.zeros(nv)
        drift[:3] = -np.cross(v[3:6], v[:3])
        mass_conv = transform.T @ mass_pin @ transform
        bias_conv = transform.T @ (nle_pin + mass_pin @ drift)
        assert np.abs(mass_conv - mass_mj).max() <= 1e-8 * np.abs(mass_mj).max()
        assert np.abs(bias_conv - data_mj.qfrc_bias).max() <= 1e-8 * np.abs(data_mj.qfrc_bias).max()


def _hold_joints(model, data, qpos_ref, dofs, kp=400.0, kv=40.0):
    """Computed-torque hold of the actuated body joints (wheels left free: ctrl 0)."""
    qacc = np.zeros(model.nv)
    for dof in dofs:
        jnt = model.dof_jntid[dof]
        err = qpos_ref[model.jnt_qposadr[jnt]] - data.qpos[model.jnt_qposadr[jnt]]
        qacc[dof] = kp * err - kv * data.qvel[dof]
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    tau = mass @ qacc + data.qfrc_bias - data.qfrc_passive
    for name in BODY_JOINTS:
        act = model.actuator(name)
        data.ctrl[act.id] = tau[model.jnt_dofadr[act.trnid[0]]]


def _body_dofs(model):
    return [model.jnt_dofadr[model.joint(n).id] for n in BODY_JOINTS]


def test_cup_rests_on_tray_when_robot_is_held(tmp_path):
    model = mujoco.MjModel.from_xml_path(str(_write(_fixed_base_xml(), tmp_path, "held.xml")))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("init").id)
    qpos_ref = data.qpos.copy()
    mujoco.mj_forward(model, data)
    start_in_tray = _cup_in_tray(model, data)
    dofs = _body_dofs(model)
    for _ in range(1000):
        _hold_joints(model, data, qpos_ref, dofs)
        mujoco.mj_step(model, data)
    moved = _cup_in_tray(model, data) - start_in_tray
    assert np.linalg.norm(moved) < 2e-3, moved
    assert np.all(np.abs(data.ctrl) <= model.actuator_ctrlrange[:, 1] + 1e-9)


def _cup_in_tray(model, data):
    tray = data.site("tray_center")
    return tray.xmat.reshape(3, 3).T @ (data.site("cup_bottom").xpos - tray.xpos)


def measure_slip(tmp_path: Path, wheel_torque_nm: float = 40.0, duration_s: float = 2.0) -> float:
    """Relative slip (odometry - displacement) / odometry of a forward drive with the base pitch
    locked at the keyframe (root x/z slides instead of the free joint, full weight on the wheels),
    body joints held, both wheels driven with `wheel_torque_nm`."""
    model = mujoco.MjModel.from_xml_path(
        str(_write(_fixed_base_xml(("x", "z")), tmp_path, "slides.xml"))
    )
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("init").id)
    qpos_ref = data.qpos.copy()
    dofs = _body_dofs(model)
    wheel_dofs = [model.jnt_dofadr[model.joint(n).id] for n in ("JLWheel", "JRWheel")]
    for _ in range(200):  # settle on the ground first
        _hold_joints(model, data, qpos_ref, dofs)
        mujoco.mj_step(model, data)
    x0, odometry_m = data.qpos[0], 0.0
    for _ in range(int(duration_s / model.opt.timestep)):
        _hold_joints(model, data, qpos_ref, dofs)
        data.ctrl[model.actuator("JLWheel").id] = wheel_torque_nm
        data.ctrl[model.actuator("JRWheel").id] = wheel_torque_nm
        mujoco.mj_step(model, data)
        odometry_m += WHEEL_RADIUS_M * data.qvel[wheel_dofs].mean() * model.opt.timestep
    displacement_m = data.qpos[0] - x0
    assert displacement_m > 0.5, "positive wheel torque must roll the robot forward"
    return (odometry_m - displacement_m) / odometry_m


def test_wheels_roll_forward_without_measurable_slip(tmp_path):
    slip = measure_slip(tmp_path)
    assert abs(slip) < 1e-3, f"slip {slip:.2e}"


def test_the_converter_rebuilds_the_committed_mjcf(tmp_path, capsys):
    """tools/build_krang_mjcf.py from the reference URDF writes krang.xml byte for byte (where
    the reference folder is present: it lives beside the repository, not in it)."""
    import tools.build_krang_mjcf as build

    if not (build.URDF_PATH.is_file() and build.INIT_PATH.is_file()):
        pytest.skip(f"no reference URDF at {build.URDF_PATH}")
    out = tmp_path / "krang.xml"
    build.main(["--urdf", str(build.URDF_PATH), "--init", str(build.INIT_PATH), "--out", str(out)])
    assert out.read_bytes() == build.OUTPUT_PATH.read_bytes()
    assert "nu=19" in capsys.readouterr().out
