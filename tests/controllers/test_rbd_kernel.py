"""The compiled rigid-body passes (controllers.rbd_kernel) against Pinocchio, the oracle: M (crba,
mirrored), nle, CoM / its rate / drift / Jacobian, joint origins and LOCAL_WORLD_ALIGNED frame
J / v / classical a / oMf, on random states and heading-frame configurations of Krang
(free-flyer root) and wip7 (composite PX-PZ-RY root), and on a synthetic tree with every
supported joint kind."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from numba import njit

from controllers import rbd_kernel
from controllers.dynamics import WipModel
from controllers.errors import ModelError
from controllers.rbd_kernel import RbdModel
from robots import load_robot

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
N_STATES = 20
N_HEADING = 6  # of them, heading-frame configurations (as controllers.dynamics evaluates)
TOL = 1e-10  # absolute, times max(1, |reference|) for the large quantities (M, nle)


class _Rig:
    """A pin model with the frames / joints the kernel reports and its output buffers."""

    def __init__(self, pm: pin.Model, frame_ids: list[int], joint_ids: list[int]):
        self.pm, self.pd = pm, pm.createData()
        self.frame_ids, self.joint_ids = frame_ids, joint_ids
        self.rbd = RbdModel.from_pin(pm, frame_ids, joint_ids)
        self.work = self.rbd.workspace()
        nv, nf, nj = pm.nv, len(frame_ids), len(joint_ids)
        self.M, self.nle = np.full((nv, nv), np.nan), np.full(nv, np.nan)
        self.joint_pos, self.com, self.vcom, self.acom = (
            np.full((nj, 3), np.nan),
            np.full(3, np.nan),
            np.full(3, np.nan),
            np.full(3, np.nan),
        )
        self.Jcom = np.full((3, nv), np.nan)
        self.J_f, self.v_f = np.full((nf, 6, nv), np.nan), np.full((nf, 6), np.nan)
        self.a_f, self.oMf = np.full((nf, 6), np.nan), np.full((nf, 4, 4), np.nan)

    def run_dynamics(self, q, v):
        rbd_kernel.dynamics(self.rbd.arrays, self.work, q, v, self.M, self.nle)

    def run_kinematics(self, q, v):
        rbd_kernel.kinematics(
            self.rbd.arrays,
            self.work,
            q,
            v,
            self.joint_pos,
            self.com,
            self.vcom,
            self.acom,
            self.Jcom,
            self.J_f,
            self.v_f,
            self.a_f,
            self.oMf,
        )


def _robot_rig(name: str) -> tuple[_Rig, object]:
    robot = load_robot(name)
    pm = robot.pin_model
    sites = list(robot.frames["end_effectors"].values())
    if robot.frames.get("gaze_site"):
        sites.append(robot.frames["gaze_site"])
    frame_ids = [int(pm.getFrameId(s)) for s in sites]
    joint_ids = [int(pm.getJointId(j)) for j in robot.wheel_joints] + [1]
    return _Rig(pm, frame_ids, joint_ids), robot


@pytest.fixture(scope="module", params=["krang", "wip7"])
def robot_rig(request):
    return _robot_rig(request.param)


def _random_q(pm: pin.Model, rng: np.random.Generator) -> np.ndarray:
    """Neutral plus noise (free-flyer translations have no finite limits), quaternions
    normalized by pin.normalize."""
    q = pin.neutral(pm) + rng.normal(scale=0.8, size=pm.nq)
    return pin.normalize(pm, q)


def _states(rig: _Rig, robot, seed: int):
    """N_STATES (q, v); the first N_HEADING at WipModel.heading_config (base on the origin,
    pitched by q1)."""
    rng = np.random.default_rng(seed)
    wip = WipModel.from_robot(robot)
    for k in range(N_STATES):
        q = _random_q(rig.pm, rng)
        if k < N_HEADING:
            q = wip.heading_config(q, float(rng.uniform(-0.6, 0.6)))
        yield q, rng.normal(size=rig.pm.nv)


def _close(actual, expected, name, scaled=False):
    scale = max(1.0, float(np.abs(expected).max())) if scaled else 1.0
    np.testing.assert_allclose(actual, expected, rtol=0.0, atol=TOL * scale, err_msg=name)


def _check_dynamics(rig: _Rig, q, v):
    rig.run_dynamics(q, v)
    M_upper = pin.crba(rig.pm, rig.pd, q)
    M_ref = np.triu(M_upper) + np.triu(M_upper, 1).T
    _close(rig.M, M_ref, "M", scaled=True)
    np.testing.assert_array_equal(rig.M, rig.M.T)
    _close(rig.nle, pin.nle(rig.pm, rig.pd, q, v), "nle", scaled=True)


def _check_kinematics(rig: _Rig, q, v):
    """Against the Pinocchio calls of controllers.dynamics._kinematics and tasks._frame_raw."""
    pm, pd, zeros = rig.pm, rig.pd, np.zeros(rig.pm.nv)
    rig.run_kinematics(q, v)
    pin.forwardKinematics(pm, pd, q, v, zeros)
    pin.computeJointJacobians(pm, pd, q)
    pin.updateFramePlacements(pm, pd)
    pin.centerOfMass(pm, pd, q, v, zeros, False)
    _close(rig.com, pd.com[0], "com")
    _close(rig.vcom, pd.vcom[0], "vcom")
    _close(rig.acom, pd.acom[0], "acom")
    for k, j in enumerate(rig.joint_ids):
        _close(rig.joint_pos[k], pd.oMi[j].translation, f"oMi[{j}]")
    for k, f in enumerate(rig.frame_ids):
        name = pm.frames[f].name
        _close(rig.J_f[k], pin.getFrameJacobian(pm, pd, f, LWA), f"J {name}")
        _close(rig.v_f[k], pin.getFrameVelocity(pm, pd, f, LWA).vector, f"v {name}")
        _close(rig.a_f[k], pin.getFrameClassicalAcceleration(pm, pd, f, LWA).vector, f"a {name}")
        _close(rig.oMf[k], pd.oMf[f].homogeneous, f"oMf {name}")
    _close(rig.Jcom, pin.jacobianCenterOfMass(pm, pd, q, False), "Jcom")


def test_dynamics_matches_pinocchio(robot_rig):
    rig, robot = robot_rig
    for q, v in _states(rig, robot, seed=1):
        _check_dynamics(rig, q, v)


def test_kinematics_matches_pinocchio(robot_rig):
    rig, robot = robot_rig
    for q, v in _states(rig, robot, seed=2):
        _check_kinematics(rig, q, v)


def test_gravity_is_read_from_the_model():
    """nle at v = 0 is the gravity torque; a tilted gravity must reach it."""
    rig, _ = _robot_rig("wip7")
    pm = pin.Model(rig.pm)  # a copy: the loaded robot's model keeps its gravity
    pm.gravity = pin.Motion(np.array([1.5, -0.5, -9.0]), np.zeros(3))
    rig = _Rig(pm, rig.frame_ids, rig.joint_ids)
    q = _random_q(rig.pm, np.random.default_rng(3))
    _check_dynamics(rig, q, np.zeros(rig.pm.nv))


# --- a synthetic tree with every supported joint kind --------------------------------------
def _random_se3(rng) -> pin.SE3:
    return pin.SE3(pin.rpy.rpyToMatrix(*rng.uniform(-np.pi, np.pi, 3)), rng.normal(size=3) * 0.3)


def _random_inertia(rng) -> pin.Inertia:
    A = rng.normal(size=(3, 3))
    return pin.Inertia(
        float(rng.uniform(0.5, 3.0)), rng.normal(size=3) * 0.1, A @ A.T * 0.05 + 0.01 * np.eye(3)
    )


def _unit(rng) -> np.ndarray:
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


def _synthetic_model(rng) -> tuple[pin.Model, list[int], list[int]]:
    """Composite root (PX, PY, RZ, RX, prismatic- and revolute-unaligned) and, below it,
    revolute RY / unaligned, prismatic PZ / unaligned, a free flyer, on two branches."""
    pm = pin.Model()
    root = pin.JointModelComposite()
    for sub in (
        pin.JointModelPX(),
        pin.JointModelPY(),
        pin.JointModelRZ(),
        pin.JointModelRX(),
        pin.JointModelPrismaticUnaligned(_unit(rng)),
        pin.JointModelRevoluteUnaligned(_unit(rng)),
    ):
        root.addJoint(sub, _random_se3(rng))
    kinds = [
        (1, pin.JointModelRY()),
        (2, pin.JointModelRevoluteUnaligned(_unit(rng))),
        (3, pin.JointModelPZ()),
        (2, pin.JointModelPrismaticUnaligned(_unit(rng))),
        (1, pin.JointModelFreeFlyer()),
        (6, pin.JointModelRX()),
    ]
    ids = [pm.addJoint(0, root, _random_se3(rng), "root")]
    for parent, joint in kinds:
        ids.append(pm.addJoint(parent, joint, _random_se3(rng), f"j{len(ids)}"))
    for j in ids:
        pm.appendBodyToJoint(j, _random_inertia(rng), pin.SE3.Identity())
    frame_ids = [
        pm.addFrame(pin.Frame(f"site{j}", j, _random_se3(rng), pin.FrameType.OP_FRAME)) for j in ids
    ]
    frame_ids.append(0)  # the universe frame: fixed
    return pm, frame_ids, [0, *ids]


def test_synthetic_tree_matches_pinocchio():
    rng = np.random.default_rng(4)
    pm, frame_ids, joint_ids = _synthetic_model(rng)
    rig = _Rig(pm, frame_ids, joint_ids)
    for _ in range(N_STATES):
        q, v = _random_q(pm, rng), rng.normal(size=pm.nv)
        _check_dynamics(rig, q, v)
        _check_kinematics(rig, q, v)


# --- errors and the numba call path ---------------------------------------------------------
def test_unsupported_joint_raises_model_error():
    pm = pin.Model()
    j = pm.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    pm.appendBodyToJoint(j, _random_inertia(np.random.default_rng(5)), pin.SE3.Identity())
    with pytest.raises(ModelError) as err:
        RbdModel.from_pin(pm, [], [])
    assert err.value.evidence == {"joint": "ball", "type": "JointModelSpherical"}


def test_out_of_range_ids_raise_model_error():
    pm = load_robot("wip7").pin_model
    with pytest.raises(ModelError) as err:
        RbdModel.from_pin(pm, [pm.nframes], [1])
    assert err.value.evidence["bad_frames"] == [pm.nframes]


@njit(cache=False)
def _fused(arrays, work, q, v, M, nle, jp, com, vcom, acom, Jcom, J_f, v_f, a_f, oMf):
    rbd_kernel.dynamics(arrays, work, q, v, M, nle)
    rbd_kernel.kinematics(arrays, work, q, v, jp, com, vcom, acom, Jcom, J_f, v_f, a_f, oMf)


def test_kernels_are_callable_from_njit_code():
    """The lead's fused tick calls both kernels from compiled code: same results."""
    rig, robot = _robot_rig("krang")
    q, v = next(_states(rig, robot, seed=6))
    _fused(
        rig.rbd.arrays,
        rig.work,
        q,
        v,
        rig.M,
        rig.nle,
        rig.joint_pos,
        rig.com,
        rig.vcom,
        rig.acom,
        rig.Jcom,
        rig.J_f,
        rig.v_f,
        rig.a_f,
        rig.oMf,
    )
    M_fused, Jcom_fused = rig.M.copy(), rig.Jcom.copy()
    _check_dynamics(rig, q, v)  # rerun from Python: compare with Pinocchio and with the fused
    np.testing.assert_array_equal(M_fused, rig.M)
    _check_kinematics(rig, q, v)
    np.testing.assert_array_equal(Jcom_fused, rig.Jcom)


@pytest.mark.parametrize("name", ["krang", "wip7"])
def test_kinematics_after_dynamics_reuses_the_placements_exactly(name):
    """`kinematics_same_q` after `dynamics` at the same q (what dynamics_kernel.compute does,
    with another v) gives `kinematics`' outputs bit for bit."""
    rig, robot = _robot_rig(name)
    rng = np.random.default_rng(8)
    for q, v in list(_states(rig, robot, seed=8))[:5]:
        v_other = rng.normal(size=v.shape)
        rig.run_kinematics(q, v_other)
        want = [
            a.copy()
            for a in (
                rig.joint_pos,
                rig.com,
                rig.vcom,
                rig.acom,
                rig.Jcom,
                rig.J_f,
                rig.v_f,
                rig.a_f,
                rig.oMf,
            )
        ]
        rig.run_dynamics(q, v)
        rbd_kernel.kinematics_same_q(
            rig.rbd.arrays,
            rig.work,
            v_other,
            rig.joint_pos,
            rig.com,
            rig.vcom,
            rig.acom,
            rig.Jcom,
            rig.J_f,
            rig.v_f,
            rig.a_f,
            rig.oMf,
        )
        got = (
            rig.joint_pos,
            rig.com,
            rig.vcom,
            rig.acom,
            rig.Jcom,
            rig.J_f,
            rig.v_f,
            rig.a_f,
            rig.oMf,
        )
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
