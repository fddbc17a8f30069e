"""wip7 (the paper's 7-DOF planar robot, section IV): MJCF properties, engine agreement.

The same MJCF feeds both engines, so the joint-space inertia matrix A (paper eq 1, `mj_fullM` vs
`crba`) and the bias C q̇ + Q (`qfrc_bias` vs `nle`) must agree at any state.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

MJCF = Path(__file__).resolve().parents[2] / "robots" / "wip7" / "wip7.xml"
WHEEL_RADIUS_M = 0.25
JOINTS = ["root_x", "root_z", "root_pitch", "wheel", "j2", "j3", "j4", "j5", "j6"]
ACTUATED = ["wheel", "j2", "j3", "j4", "j5", "j6"]
HELD = ["root_pitch", "j2", "j3", "j4", "j5", "j6"]


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MJCF))


@pytest.fixture(scope="module")
def pin_model() -> pin.Model:
    return pin.buildModelFromMJCF(str(MJCF))


def _init_data(m: mujoco.MjModel) -> mujoco.MjData:
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("init").id)
    mujoco.mj_forward(m, d)
    return d


def _name(m, obj, i) -> str:
    return mujoco.mj_id2name(m, obj, i)


def test_joint_order_actuators_and_friction(mj_model):
    m = mj_model
    assert [_name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)] == JOINTS
    assert list(m.jnt_dofadr) == list(range(9)), "one dof per joint, in qpos order"
    names = [_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    assert names == ACTUATED
    driven = [_name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0]) for i in range(m.nu)]
    assert driven == ACTUATED, "motors are named as their joints"
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], [300, 600, 350, 200, 100, 30])
    np.testing.assert_allclose(m.dof_damping, [0, 0, 0] + [0.5] * 6)
    np.testing.assert_allclose(m.dof_armature, 0.0)
    assert m.opt.timestep == 0.001
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_engines_agree_on_inertia_and_bias(mj_model, pin_model):
    m, pm = mj_model, pin_model
    d, pd = mujoco.MjData(m), pm.createData()
    assert (pm.nq, pm.nv) == (m.nq, m.nv) == (9, 9)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q, v = rng.uniform(-1.5, 1.5, m.nq), rng.uniform(-3.0, 3.0, m.nv)
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        mass_mj = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, mass_mj)
        mass_pin = np.triu(pin.crba(pm, pd, q))
        mass_pin = mass_pin + np.triu(mass_pin, 1).T  # crba fills the upper triangle only
        bias_pin = pin.nle(pm, pd, q, v)
        assert np.abs(mass_mj - mass_pin).max() <= 1e-8 * np.abs(mass_mj).max(), q
        assert np.abs(d.qfrc_bias - bias_pin).max() <= 1e-8 * np.abs(d.qfrc_bias).max(), (q, v)
        com_pin = pin.centerOfMass(pm, pd, q)
        np.testing.assert_allclose(com_pin, d.subtree_com[1], atol=1e-12)
    mass_pin_kg = sum(pm.inertias[i].mass for i in range(pm.njoints))
    assert mass_pin_kg == pytest.approx(m.body_mass.sum(), abs=1e-12)
    assert 130.0 < mass_pin_kg < 150.0, "Krang's ballpark (~142 kg)"


def test_init_keyframe_balanced_and_tray_level(mj_model):
    m = mj_model
    d = _init_data(m)
    com_offset_m = d.subtree_com[m.body("base").id][0] - d.xpos[m.body("base").id][0]
    assert abs(com_offset_m) < 1e-3, com_offset_m
    np.testing.assert_allclose(d.xmat[m.body("tray").id].reshape(3, 3), np.eye(3), atol=1e-9)
    np.testing.assert_allclose(d.site("ee").xmat, d.site("tray_center").xmat, atol=1e-12)
    np.testing.assert_allclose(d.site("ee").xpos, d.site("tray_center").xpos, atol=1e-12)
    assert d.site("ee").xpos[0] > 0.3, "the tray is held in front of the body"
    assert d.xpos[m.body("base").id][2] == pytest.approx(WHEEL_RADIUS_M)


def test_positive_pitch_leans_forward(mj_model):
    m = mj_model
    d = mujoco.MjData(m)
    d.qpos[JOINTS.index("root_pitch")] = 0.1
    mujoco.mj_forward(m, d)
    assert d.xpos[m.body("hand").id][0] > 0.1


def test_only_the_wheel_touches_the_floor_at_rest(mj_model):
    m = mj_model
    floor = m.geom("floor").id
    robot_geoms = [i for i in range(m.ngeom) if i != floor]
    assert all(m.geom_contype[i] == 0 for i in robot_geoms), "no robot-robot contacts"
    d = _init_data(m)
    for _ in range(200):
        mujoco.mj_step(m, d)
    touching = {_name(m, mujoco.mjtObj.mjOBJ_GEOM, int(c.geom[1])) for c in d.contact[: d.ncon]}
    touching |= {_name(m, mujoco.mjtObj.mjOBJ_GEOM, int(c.geom[0])) for c in d.contact[: d.ncon]}
    assert touching == {"floor", "wheel"}


def _body_held_model(m: mujoco.MjModel) -> mujoco.MjModel:
    """The MJCF plus joint equality constraints holding root_pitch and j2..j6 at the keyframe."""
    q0 = m.key("init").qpos
    eqs = "".join(
        f'<joint joint1="{j}" polycoef="{float(q0[JOINTS.index(j)])!r} 0 0 0 0"/>' for j in HELD
    )
    xml = MJCF.read_text().replace("</actuator>", f"</actuator><equality>{eqs}</equality>")
    return mujoco.MjModel.from_xml_string(xml)


def test_wheel_rolls_forward_without_slip(mj_model):
    m = _body_held_model(mj_model)
    d = _init_data(m)
    for _ in range(300):  # settle on the floor
        mujoco.mj_step(m, d)
    x0_m, phi0_rad = d.qpos[0], d.qpos[2] + d.qpos[3]
    d.ctrl[0] = 150.0
    for _ in range(500):
        mujoco.mj_step(m, d)
    travel_m = d.qpos[0] - x0_m
    rolled_m = WHEEL_RADIUS_M * (d.qpos[2] + d.qpos[3] - phi0_rad)  # absolute wheel angle
    assert travel_m > 0.3, "positive wheel torque rolls forward"
    slip = (rolled_m - travel_m) / rolled_m
    assert abs(slip) < 0.005, slip  # measured 0.06 % (README)


def test_loader_builds_both_engines_with_and_without_tray():
    import robots  # the generic loader (repo root on sys.path: `python -m pytest`)

    robot = robots.load_robot("wip7")
    assert robot.planar and robot.actuator_names == ACTUATED
    assert robot.pin_mass_kg() == pytest.approx(139.31)
    no_tray = robots.load_robot("wip7", tray=False)
    assert no_tray.pin_mass_kg() == pytest.approx(139.31 - 0.5)
    assert mujoco.mj_name2id(no_tray.mj_model, mujoco.mjtObj.mjOBJ_SITE, "ee") >= 0
