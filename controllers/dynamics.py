"""WIP humanoid dynamics in minimal coordinates (paper section II, III-A-1, III-B-1/2).

Model (immutable) / data (preallocated workspace) split, as in Crocoddyl:

    wip = WipModel.from_robot(robot)
    data = wip.create_data()
    wip.compute(data, q, v)          # fills data.A, data.h, data.B, kinematics, λ(q)

Conventions (docs/architecture.md): minimal velocities `qd_min = [xd, psid, q1d..qnd]` (3D) or
`[xd, q1d..qnd]` (planar); q1 is the base pitch (positive leans forward), the heading frame is
gravity aligned with its origin on the axle midpoint. Wheels: left at +y; a positive wheel
joint rate rolls forward.

Everything is evaluated at the *heading-frame configuration*: the base on the origin with pitch
q1 only (no heading, no translation). Floating-base inertia and bias terms in Pinocchio's local
frame are invariant to the base's position and heading on flat ground, so A and h are exact;
task kinematics (CoM, end-effectors) then come out directly in the heading frame.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from controllers import dynamics_kernel, dynamics_layout
from controllers.arena import Arena
from controllers.errors import ModelError, NonFiniteError
from controllers.rbd_kernel import RbdModel
from robots import Robot

WORLD_ALIGNED = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class WipModel:
    """Index maps and constants of one robot; never mutated after construction."""

    pin_model: pin.Model = field(repr=False)
    planar: bool
    wheel_radius_m: float
    track_width_m: float  # L; 0 for planar
    iv_wheels: tuple[int, ...]  # Pinocchio v index of each wheel joint (left, right | single)
    iq_wheels: tuple[int, ...]
    jid_wheels: tuple[int, ...]  # Pinocchio joint ids of the wheels (their origins: the axle)
    iv_body: tuple[int, ...]  # v index of q2..qn
    iq_body: tuple[int, ...]
    act_wheels: tuple[int, ...]  # actuator index of each wheel
    act_body: tuple[int, ...]  # actuator index of q2..qn
    damping_v: np.ndarray = field(repr=False)  # viscous coefficient per Pinocchio dof
    mass_body_kg: float  # M: everything but the wheels (paper III-B-2)
    mass_wheels_kg: float  # both wheels together
    wheel_axial_inertia: float  # I_w of both wheels together, about the axle
    torque_limits_nm: np.ndarray = field(repr=False)  # per actuator
    frame_ids: tuple[int, ...] = ()  # Pinocchio ids of the task frames (end effectors, gaze)
    rbd: RbdModel | None = field(default=None, repr=False)  # the compiled passes' model

    @property
    def n_body(self) -> int:
        """n: base pitch q1 plus the body joints q2..qn."""
        return 1 + len(self.iv_body)

    @functools.cached_property
    def wheel_damping_nm_s(self) -> float:
        """Mean viscous friction coefficient of the wheel joints (the WIPM's c_wheel)."""
        return float(self.damping_v[list(self.iv_wheels)].mean())

    @functools.cached_property
    def wheels_yaw_inertia(self) -> float:
        """The wheels' yaw inertia about the axle midpoint, m_w (L/2)² + I_w/2 + I_w (L/2R)²
        (what λ(q)'s whole-robot a_ψψ holds beside the body's: `HierarchicalController`)."""
        m_w, I_w = self.mass_wheels_kg, self.wheel_axial_inertia
        half_track = 0.5 * self.track_width_m
        return m_w * half_track**2 + 0.5 * I_w + I_w * (half_track / self.wheel_radius_m) ** 2

    @property
    def n_wheel_coords(self) -> int:
        """Wheel-driven coordinates: x (planar) or x, psi (3D)."""
        return 1 if self.planar else 2

    @property
    def n_min(self) -> int:
        return self.n_wheel_coords + self.n_body

    @property
    def n_act(self) -> int:
        return len(self.torque_limits_nm)

    def frame_slot(self, frame_name: str) -> int:
        """Index of a task frame in `WipData.frame_*` (the frames `compute` evaluates)."""
        pm = self.pin_model
        if not pm.existFrame(frame_name) or pm.getFrameId(frame_name) not in self.frame_ids:
            raise ModelError(
                f"{frame_name!r} is not a task frame of this model",
                task_frames=[pm.frames[f].name for f in self.frame_ids],
            )
        return self.frame_ids.index(pm.getFrameId(frame_name))

    @classmethod
    def from_robot(cls, robot: Robot) -> WipModel:
        pm = robot.pin_model
        wheels = robot.wheel_joints
        body = robot.body_joints
        names = robot.actuator_names
        missing = [j for j in wheels + body if j not in names]
        if missing:
            raise ModelError(f"{robot.name}: joints without an actuator: {missing}")
        if robot.has_free_root != (not robot.planar):
            raise ModelError(
                f"{robot.name}: planar={robot.planar} but free root={robot.has_free_root}"
            )
        if len(names) != len(wheels) + len(body):
            raise ModelError(f"{robot.name}: actuators {names} != wheels + body joints")
        damping_v = _damping_per_pin_dof(robot)
        frame_ids = _task_frame_ids(robot)
        mass_wheels = sum(_subtree_mass(pm, pm.getJointId(j)) for j in wheels)
        axial = sum(_axial_inertia(pm, pm.getJointId(j)) for j in wheels)
        return cls(
            pin_model=pm,
            planar=robot.planar,
            wheel_radius_m=robot.wheel_radius_m,
            track_width_m=robot.track_width_m or 0.0,
            iv_wheels=tuple(robot.pin_joint_idx_v(j) for j in wheels),
            iq_wheels=tuple(robot.pin_joint_idx_q(j) for j in wheels),
            jid_wheels=tuple(int(pm.getJointId(j)) for j in wheels),
            iv_body=tuple(robot.pin_joint_idx_v(j) for j in body),
            iq_body=tuple(robot.pin_joint_idx_q(j) for j in body),
            act_wheels=tuple(names.index(j) for j in wheels),
            act_body=tuple(names.index(j) for j in body),
            damping_v=damping_v,
            mass_body_kg=robot.pin_mass_kg() - mass_wheels,
            mass_wheels_kg=mass_wheels,
            wheel_axial_inertia=axial,
            torque_limits_nm=robot.torque_limits_nm.copy(),
            frame_ids=frame_ids,
            rbd=RbdModel.from_pin(pm, frame_ids, [pm.getJointId(j) for j in wheels]),
        )

    def create_data(self) -> WipData:
        return WipData(self)

    # --- coordinates ------------------------------------------------------------------
    def heading_pitch_from_q(self, q: np.ndarray) -> tuple[float, float]:
        """(psi, q1) of the base: R_base = Rz(psi) Ry(q1) on flat ground
        (`dynamics_kernel.heading_pitch`)."""
        return dynamics_kernel.heading_pitch(np.asarray(q, dtype=float), self.planar)

    def heading_config(self, q: np.ndarray, q1: float) -> np.ndarray:
        """Pinocchio q with the base on the origin, pitched by q1, heading 0 (module doc)."""
        q_h = np.array(q, dtype=float)
        if self.planar:
            q_h[0], q_h[1], q_h[2] = 0.0, 0.0, q1
        else:
            q_h[:3] = 0.0
            q_h[3:7] = [0.0, math.sin(q1 / 2), 0.0, math.cos(q1 / 2)]  # xyzw of Ry(q1)
        return q_h

    def update_transform_jacobian(self, J: np.ndarray, q1: float) -> None:
        """Refresh in place the only q1-dependent entries of a `transform_jacobian` matrix."""
        if not self.planar:
            c, s = math.cos(q1), math.sin(q1)
            J[0, 0], J[2, 0] = c, s
            J[3, 1], J[5, 1] = -s, c

    def transform_jacobian(self, q1: float) -> np.ndarray:
        """J_tf of eq 2: v_pin = J_tf @ qd_min under rolling without slip.

        3D: base linear velocity (local) = xd (cos q1, 0, sin q1), angular (local) =
        psid (-sin q1, 0, cos q1) + q1d e_y; wheel rates = (xd ∓ psid L/2)/R - q1d.
        Planar: root_x rate = xd, root_z rate = 0, pitch rate = q1d, wheel = xd/R - q1d.
        """
        nv, R, L = self.pin_model.nv, self.wheel_radius_m, self.track_width_m
        J = np.zeros((nv, self.n_min))
        c, s = math.cos(q1), math.sin(q1)
        iq1 = self.n_wheel_coords  # column of q1d
        if self.planar:
            J[0, 0] = 1.0
            J[2, iq1] = 1.0
            J[self.iv_wheels[0], 0], J[self.iv_wheels[0], iq1] = 1.0 / R, -1.0
        else:
            J[0, 0], J[2, 0] = c, s
            J[3, 1], J[5, 1] = -s, c
            J[4, iq1] = 1.0
            for iv, side in zip(self.iv_wheels, (-1.0, 1.0), strict=True):
                J[iv, 0], J[iv, 1], J[iv, iq1] = 1.0 / R, side * L / (2 * R), -1.0
        for k, iv in enumerate(self.iv_body):
            J[iv, iq1 + 1 + k] = 1.0
        return J

    def transform_jacobian_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """(col_ptr, rows): J_tf's structural nonzeros column by column, rows ascending (at
        q1 = 0.3 every q1-dependent entry is nonzero)."""
        return dynamics_kernel.csc_pattern(self.transform_jacobian(0.3) != 0.0)

    def transform_jacobian_dot_v(self, q1: float, qd_min: np.ndarray) -> np.ndarray:
        """J̇_tf @ qd_min (J_tf depends on q1 only, so this is ∂(J_tf qd)/∂q1 · q1d)."""
        out = np.zeros(self.pin_model.nv)
        if self.planar:
            return out
        c, s = math.cos(q1), math.sin(q1)
        xd, psid, q1d = qd_min[0], qd_min[1], qd_min[2]
        out[0], out[2] = -s * xd * q1d, c * xd * q1d
        out[3], out[5] = -c * psid * q1d, -s * psid * q1d
        return out

    def actuation_matrix(self) -> np.ndarray:
        """B of eq 3-4 in the actuator order: B tau = J_tfᵀ Sᵀ tau (constant)."""
        S_T = np.zeros((self.pin_model.nv, self.n_act))
        for a, iv in zip(
            self.act_wheels + self.act_body, self.iv_wheels + self.iv_body, strict=True
        ):
            S_T[iv, a] = 1.0
        return self.transform_jacobian(0.0).T @ S_T

    # --- wheel torques (eq 5) -----------------------------------------------------------
    def tau01_from_wheels(self, tau_wheels: np.ndarray) -> tuple[float, float]:
        """(tau0, tau1) of eq 5 from (tau_L, tau_R) (planar: tau_wheel).

        tau1 = -(tau_L + tau_R). tau0 = L/(2R) (tau_R - tau_L): with the left wheel at +y and
        psi counter-clockwise this is the psi row of eq 4's B̄; eq 5 prints the opposite sign.
        """
        if self.planar:
            return 0.0, -float(tau_wheels[0])
        tau_l, tau_r = float(tau_wheels[0]), float(tau_wheels[1])
        return self.track_width_m / (2 * self.wheel_radius_m) * (tau_r - tau_l), -(tau_l + tau_r)

    def wheels_from_tau01(self, tau0: float, tau1: float) -> np.ndarray:
        """Inverse of eq 5: tau_L,R = -tau1/2 ∓ (R/L) tau0 (planar: tau_wheel = -tau1)."""
        if self.planar:
            return np.array([-tau1])
        k = self.wheel_radius_m / self.track_width_m
        return np.array([-tau1 / 2 - k * tau0, -tau1 / 2 + k * tau0])

    def compute(self, data: WipData, q: np.ndarray, v: np.ndarray) -> None:
        """Fill `data` from a Pinocchio state (q, v): minimal state, A, h, B, kinematics, λ.

        One compiled call (`dynamics_kernel.compute`, its rigid-body passes in
        `controllers.rbd_kernel`); `compute_reference` is the same computation with
        Pinocchio and numpy, the oracle of the tests. Raises NonFiniteError (and writes
        nothing) when q or v is not finite.
        """
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        out = dynamics_kernel.compute(
            q, v, *data.kernel_consts, data.arena.buffer, data.arena.layout
        )
        if out[0] != out[0]:  # NaN: q or v is not finite (the kernel's check: nothing written)
            raise NonFiniteError(
                "non-finite state",
                q_bad=np.flatnonzero(~np.isfinite(q)).tolist(),
                v_bad=np.flatnonzero(~np.isfinite(v)).tolist(),
            )
        (data.psi, data.q1, data.X0_m, data.Y0_m, data.theta, data.theta_dot, data.theta_drift) = (
            out
        )


@dataclass
class WipData:
    """Preallocated workspace of one WipModel user (controller, test, benchmark)."""

    model: WipModel = field(repr=False)
    pin_dyn: pin.Data = field(init=False, repr=False)
    pin_kin: pin.Data = field(init=False, repr=False)
    q_h: np.ndarray = field(init=False, repr=False)
    psi: float = 0.0
    q1: float = 0.0
    X0_m: float = 0.0
    Y0_m: float = 0.0
    q_body: np.ndarray = field(init=False)  # [q1, q2..qn]
    qd_min: np.ndarray = field(init=False)
    J_tf: np.ndarray = field(init=False, repr=False)  # updated in place (eq 2)
    J_tf_body: np.ndarray = field(init=False, repr=False)
    M_sym: np.ndarray = field(init=False, repr=False)
    lower_idx: tuple = field(init=False, repr=False)
    zeros_nv: np.ndarray = field(init=False, repr=False)
    iq_body: np.ndarray = field(init=False, repr=False)
    iv_body: np.ndarray = field(init=False, repr=False)
    # the task frames (WipModel.frame_ids) of the kinematics pass, world-aligned at the frame:
    frame_jac: np.ndarray = field(init=False, repr=False)  # (n_frames, 6, nv) Jacobians
    frame_vel: np.ndarray = field(init=False, repr=False)  # (n_frames, 6) velocities
    frame_acc: np.ndarray = field(init=False, repr=False)  # (n_frames, 6) classical J̇v
    frame_pose: np.ndarray = field(init=False, repr=False)  # (n_frames, 4, 4) placements
    v_full: np.ndarray = field(init=False, repr=False)  # J_tf qd_min (eq 2)
    v_body: np.ndarray = field(init=False, repr=False)  # == v_body_pin, preallocated
    jtf_col_ptr: np.ndarray = field(init=False, repr=False)  # J_tf's nonzeros (CSC)
    jtf_rows: np.ndarray = field(init=False, repr=False)
    MJ: np.ndarray = field(init=False, repr=False)  # M J_tf scratch
    force_nv: np.ndarray = field(init=False, repr=False)  # M J̇_tf qd + nle + D v scratch
    A: np.ndarray = field(init=False, repr=False)
    h: np.ndarray = field(init=False, repr=False)  # C qd + Q - Γ_fric (eq 3, 6)
    B: np.ndarray = field(init=False, repr=False)
    axle_in_world_m: np.ndarray = field(init=False, repr=False)  # of the heading config
    com_body_in_heading_m: np.ndarray = field(init=False)
    com_body_vel_in_heading: np.ndarray = field(init=False)
    J_com_body: np.ndarray = field(init=False, repr=False)  # 3 × n (w.r.t. q_body rates)
    com_body_drift: np.ndarray = field(init=False, repr=False)  # J̇ q̇ of the body CoM
    theta: float = 0.0
    theta_dot: float = 0.0
    J_theta: np.ndarray = field(init=False, repr=False)  # 1 × n
    theta_drift: float = 0.0
    # the compiled compute's buffers: nle of the heading config (M: M_sym), the kinematics
    # pass' CoM (total), its Jacobian and the wheel joints' origins; all written in place
    nle: np.ndarray = field(init=False, repr=False)
    com_total: np.ndarray = field(init=False, repr=False)  # c, ċ, J̇q̇ of the whole robot
    Jc_total: np.ndarray = field(init=False, repr=False)
    wheel_origins: np.ndarray = field(init=False, repr=False)
    # compute's constant arenas: int64 buffer and layout, float64 buffer and layout
    kernel_consts: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(
        init=False, repr=False
    )
    arena: Arena = field(init=False, repr=False)  # compute's arrays, one buffer
    theta_terms: np.ndarray = field(init=False, repr=False)  # θ, θ̇, J̇_θq̇ (compiled compute)

    def __post_init__(self):
        m = self.model
        self.pin_dyn = m.pin_model.createData()
        self.pin_kin = m.pin_model.createData()
        self.q_h = pin.neutral(m.pin_model)
        self.q_body = np.zeros(m.n_body)
        self.qd_min = np.zeros(m.n_min)
        self.J_tf = m.transform_jacobian(0.0)
        # Per-tick workspaces and index vectors (fancy indexing with lists costs a conversion).
        k = m.n_wheel_coords
        self.J_tf_body = np.ascontiguousarray(self.J_tf[:, k:])  # body columns: q1-independent
        self.M_sym = np.zeros((m.pin_model.nv, m.pin_model.nv))
        self.lower_idx = np.tril_indices(m.pin_model.nv, -1)
        self.zeros_nv = np.zeros(m.pin_model.nv)
        self.iq_body = np.array(m.iq_body, dtype=np.intp)
        self.iv_body = np.array(m.iv_body, dtype=np.intp)
        nv, nf = m.pin_model.nv, len(m.frame_ids)
        self.frame_jac, self.frame_vel = np.zeros((nf, 6, nv)), np.zeros((nf, 6))
        self.frame_acc, self.frame_pose = np.zeros((nf, 6)), np.zeros((nf, 4, 4))
        self.v_full, self.v_body, self.force_nv = np.zeros(nv), np.zeros(nv), np.zeros(nv)
        self.jtf_col_ptr, self.jtf_rows = m.transform_jacobian_pattern()
        # what the compiled task rows take to map a Jacobian onto the body rates
        self.jtf_pattern = (self.jtf_col_ptr, self.jtf_rows, k)
        self.MJ = np.zeros((nv, m.n_min))
        self.A = np.zeros((m.n_min, m.n_min))
        self.h = np.zeros(m.n_min)
        self.B = m.actuation_matrix()
        self.axle_in_world_m = np.zeros(3)
        self.com_body_in_heading_m = np.zeros(3)
        self.com_body_vel_in_heading = np.zeros(3)
        self.J_com_body = np.zeros((3, m.n_body))
        self.com_body_drift = np.zeros(3)
        self.J_theta = np.zeros(m.n_body)
        self.nle = np.zeros(nv)
        self.com_total, self.Jc_total = np.zeros((3, 3)), np.zeros((3, nv))
        self.wheel_origins = np.zeros((len(m.jid_wheels), 3))
        com_scale = (m.mass_body_kg + m.mass_wheels_kg) / m.mass_body_kg
        # compute's constants, in two arenas (int64, float64): 4 arrays to unbox, not ~24;
        # their order is `dynamics_layout.constants`'
        rbd_ints, rbd_floats = m.rbd.constants()
        ints = Arena(
            rbd_ints
            + [
                self.iq_body,
                self.iv_body,
                self.jtf_col_ptr,
                self.jtf_rows,
                np.array([int(m.planar)]),
            ],
            dtype=np.int64,
        )
        floats = Arena(rbd_floats + [np.asarray(m.damping_v, dtype=float), np.array([com_scale])])
        self.kernel_consts = (ints.buffer, ints.layout, floats.buffer, floats.layout)
        self.theta_terms = np.zeros(3)
        self._to_arena()

    def _to_arena(self) -> None:
        """The compiled compute's arrays (dynamics_layout.BUFFERS, then a fresh rigid-body
        workspace) become views of one buffer (`arena`): its call unboxes two arrays, not 38."""
        names = dynamics_layout.BUFFERS
        rbd = self.model.rbd
        assert rbd is not None  # (WipModel.from_pin builds it)
        arena = Arena([getattr(self, name) for name in names] + list(rbd.workspace()))
        if arena.ndims != dynamics_layout.BUFFER_NDIMS + dynamics_layout.WORK_NDIMS:
            raise ModelError("compute's buffers changed shape", ndims=arena.ndims)
        for name, view in zip(names, arena.views, strict=False):
            setattr(self, name, view)
        self.arena = arena

    @property
    def wipm(self) -> dict[str, float]:
        """`wipm_lambda` of the last compute (built when read: only the MPC needs it, every
        10th tick)."""
        return wipm_lambda(self.model, self)

    @property
    def v_body_pin(self) -> np.ndarray:
        """Pinocchio v of the heading-frame configuration moving with the body rates only."""
        return self.J_tf_body @ self.qd_min[self.model.n_wheel_coords :]


def fill_minimal_state_reference(
    wip: WipModel, data: WipData, q: np.ndarray, v: np.ndarray
) -> None:
    """`fill_minimal_state` in numpy (the oracle of its compiled kernel)."""
    data.psi, data.q1 = wip.heading_pitch_from_q(q)
    data.X0_m, data.Y0_m = float(q[0]), (0.0 if wip.planar else float(q[1]))
    data.q_body[0] = data.q1
    data.q_body[1:] = q[data.iq_body]
    wip.update_transform_jacobian(data.J_tf, data.q1)
    k = wip.n_wheel_coords
    if wip.planar:
        data.qd_min[0] = v[0]
        data.qd_min[1] = v[2]
    else:
        c, s = math.cos(data.q1), math.sin(data.q1)
        data.qd_min[0] = c * v[0] + s * v[2]  # forward speed: v_local · (cos q1, 0, sin q1)
        data.qd_min[1] = -s * v[3] + c * v[5]  # yaw rate: ω_local · (-sin q1, 0, cos q1)
        data.qd_min[2] = v[4]
    data.qd_min[k + 1 :] = v[data.iv_body]
    _fill_heading_config(wip, data.q_h, q, data.q1)


def _fill_heading_config(wip: WipModel, q_h: np.ndarray, q: np.ndarray, q1: float) -> None:
    """`WipModel.heading_config` written into a preallocated q_h (same values)."""
    q_h[:] = q
    if wip.planar:
        q_h[0], q_h[1], q_h[2] = 0.0, 0.0, q1
    else:
        q_h[0] = q_h[1] = q_h[2] = 0.0
        q_h[3], q_h[4], q_h[5], q_h[6] = 0.0, math.sin(q1 / 2), 0.0, math.cos(q1 / 2)


def fill_dynamics_reference(wip: WipModel, data: WipData) -> None:
    """A, h of eq 3: A = J_tfᵀ A_full J_tf, h = J_tfᵀ (A_full J̇_tf qd + nle + D J_tf qd),
    with Pinocchio's crba and nle in numpy (the oracle of the compiled `compute`). h holds
    C qd + Q - Γ_fric of eq 6, with Γ_fric the viscous joint and wheel friction."""
    pm, pd = wip.pin_model, data.pin_dyn
    v_full = data.J_tf @ data.qd_min
    M = data.M_sym
    M[:] = pin.crba(pm, pd, data.q_h)
    # the upper triangle mirrored (== np.triu(M) + np.triu(M, 1).T, one indexing op)
    M[data.lower_idx] = M.T[data.lower_idx]
    nle = pin.nle(pm, pd, data.q_h, v_full)
    Jdv = wip.transform_jacobian_dot_v(data.q1, data.qd_min)
    data.A[:] = data.J_tf.T @ M @ data.J_tf
    data.h[:] = data.J_tf.T @ (M @ Jdv + nle + wip.damping_v * v_full)


def _kinematics(wip: WipModel, data: WipData, v_b: np.ndarray) -> None:
    """Body CoM in the heading frame, its Jacobian and drift J̇q̇ w.r.t. the body rates, and
    the task frames, with Pinocchio (the oracle of the compiled `compute`).

    The wheels' CoM sits on the axle (the heading frame's origin), so the body CoM is the
    total CoM scaled by M_total / M_body (paper III-B-2 sums the body links only).
    """
    pm, pd = wip.pin_model, data.pin_kin
    pin.forwardKinematics(pm, pd, data.q_h, v_b, data.zeros_nv)
    pin.computeJointJacobians(pm, pd, data.q_h)
    pin.updateFramePlacements(pm, pd)
    pin.centerOfMass(pm, pd, data.q_h, v_b, data.zeros_nv, False)
    scale = (wip.mass_body_kg + wip.mass_wheels_kg) / wip.mass_body_kg
    Jc = pin.jacobianCenterOfMass(pm, pd, data.q_h, False)
    for k, f in enumerate(wip.frame_ids):
        data.frame_jac[k] = pin.getFrameJacobian(pm, pd, f, WORLD_ALIGNED)
        data.frame_vel[k] = pin.getFrameVelocity(pm, pd, f, WORLD_ALIGNED).vector
        data.frame_acc[k] = pin.getFrameClassicalAcceleration(pm, pd, f, WORLD_ALIGNED).vector
        data.frame_pose[k] = pd.oMf[f].homogeneous
    data.axle_in_world_m[:] = _axle_midpoint(pd, wip.jid_wheels)
    body_com_theta_reference(data, Jc, pd.com[0], pd.vcom[0], pd.acom[0], scale)


def compute_reference(wip: WipModel, data: WipData, q: np.ndarray, v: np.ndarray) -> None:
    """`WipModel.compute` with Pinocchio and numpy (the oracle of the compiled path)."""
    fill_minimal_state_reference(wip, data, q, v)
    fill_dynamics_reference(wip, data)
    _kinematics(wip, data, data.v_body_pin)


def body_com_theta_reference(
    data: WipData, Jc: np.ndarray, com: np.ndarray, vcom: np.ndarray, acom: np.ndarray, scale: float
) -> None:
    """The CoM/θ part of the kinematics in numpy (the oracle of its compiled kernel)."""
    data.J_com_body[:] = scale * (Jc @ data.J_tf_body)
    data.com_body_in_heading_m[:] = scale * (com - data.axle_in_world_m)
    data.com_body_vel_in_heading[:] = scale * vcom
    data.com_body_drift[:] = scale * acom
    X, Z = data.com_body_in_heading_m[0], data.com_body_in_heading_m[2]
    Xd, Zd = data.com_body_vel_in_heading[0], data.com_body_vel_in_heading[2]
    L2 = X * X + Z * Z
    data.theta = math.atan2(X, Z)
    # θ̇ = (cos θ / Z)[cos θ, -sin θ] J_com q̇ (III-B-2) == (Z Ẋ - X Ż) / L².
    data.J_theta[:] = (Z * data.J_com_body[0] - X * data.J_com_body[2]) / L2
    data.theta_dot = (Z * Xd - X * Zd) / L2
    ax, az = data.com_body_drift[0], data.com_body_drift[2]
    data.theta_drift = (Z * ax - X * az) / L2 - 2 * data.theta_dot * (X * Xd + Z * Zd) / L2
    data.theta_terms[:] = (data.theta, data.theta_dot, data.theta_drift)


def _axle_midpoint(pd: pin.Data, jid_wheels: tuple[int, ...]) -> np.ndarray:
    """Mean of the wheel joints' origins (== np.mean over them: (a + b) / 2 or a)."""
    if len(jid_wheels) == 2:
        return (pd.oMi[jid_wheels[0]].translation + pd.oMi[jid_wheels[1]].translation) / 2.0
    return np.mean([pd.oMi[j].translation for j in jid_wheels], axis=0)


def lambda_values(wip: WipModel, data: WipData) -> tuple[float, float, float, float]:
    """λ(q)'s state-dependent values of the last `compute` on `data` (III-B-2): the body CoM's
    X_com, Z_com in the heading frame, I = a_(q1)(q1) and the whole robot's a_ψψ (0 planar)."""
    k, com, A = wip.n_wheel_coords, data.com_body_in_heading_m, data.A
    return (float(com[0]), float(com[2]), float(A[k, k]), 0.0 if wip.planar else float(A[1, 1]))


def wipm_lambda(wip: WipModel, data: WipData) -> dict[str, float]:
    """λ(q) = (X_com, Z_com, θ, θ̇, I) of III-B-2 plus the constants of the WIPM (eq 11-15),
    from the last `compute` on `data`."""
    x_com, z_com, inertia, inertia_yaw = lambda_values(wip, data)
    return {
        "R": wip.wheel_radius_m,
        "L": wip.track_width_m,
        "M": wip.mass_body_kg,
        "m_w": wip.mass_wheels_kg,
        "I_w": wip.wheel_axial_inertia,
        "X_com": x_com,
        "Z_com": z_com,
        "theta": data.theta,
        "theta_dot": data.theta_dot,
        "I": inertia,
        "I_yaw": inertia_yaw,
    }


# --- eq 7: isolated manipulator dynamics -------------------------------------------------
def isolated_manipulator(wip: WipModel, A: np.ndarray, h: np.ndarray, tau0: float = 0.0):
    """(𝒜, p) with Γ = 𝒜 q̈ + p, Γ = [τ1, τ2..τn], from the block formulas of eq 7.

    Planar: 𝒜 = (I - βB) A*_qq, p = (I - βB)(h_q - a_xq h_x / a_xx), A*_qq = A_qq - a_xq a_xqᵀ/a_xx,
    B = [a_xq/(R a_xx), 0], β = 1/(1+α), α = a_xq1/(R a_xx). 3D: the wheel coordinates w = (x, ψ)
    are eliminated together through their 2×2 block (closed form), with τ0 (the ψ row's torque)
    given; this reduces to the paper's formulas when the ψ couplings vanish. No n×n inverse.
    """
    k = wip.n_wheel_coords
    R = wip.wheel_radius_m
    A_ww, A_qw, A_qq = A[:k, :k], A[k:, :k], A[k:, k:]
    h_w, h_q = h[:k], h[k:]
    G = A_qw / A_ww[0, 0] if k == 1 else A_qw @ _inv2(A_ww)  # A_qw A_ww⁻¹
    A_star = A_qq - G @ A_qw.T
    rhs = h_q - G @ h_w
    if k == 2:
        rhs = rhs + G[:, 1] * tau0
    b = G[:, 0] / R  # B's first column; α = b[0]
    beta = 1.0 / (1.0 + b[0])
    calA = A_star - beta * (b[:, None] * A_star[0][None, :])  # == np.outer, less overhead
    p = rhs - beta * b * rhs[0]
    return calA, p


def _inv2(M: np.ndarray) -> np.ndarray:
    m00, m01, m10, m11 = (float(v) for v in M.ravel())
    det = m00 * m11 - m01 * m10
    return np.array([[m11, -m01], [-m10, m00]]) / det


def wheel_accelerations(
    wip: WipModel, A: np.ndarray, h: np.ndarray, qdd_body: np.ndarray, tau0: float, tau1: float
) -> np.ndarray:
    """ẍ (and ψ̈) implied by eq 6's wheel rows for given body accelerations and torques."""
    k = wip.n_wheel_coords
    rhs = np.array([-tau1 / wip.wheel_radius_m] + ([tau0] if k == 2 else []))
    rhs = rhs - A[:k, k:] @ qdd_body - h[:k]
    return rhs / A[0, 0] if k == 1 else _inv2(A[:k, :k]) @ rhs


# --- helpers ----------------------------------------------------------------------------
def _damping_per_pin_dof(robot: Robot) -> np.ndarray:
    """MuJoCo dof_damping mapped to Pinocchio dofs (1-dof joints only carry damping here)."""
    import mujoco

    m = robot.mj_model
    damping = np.zeros(robot.pin_model.nv)
    for j in range(m.njnt):
        if int(m.jnt_type[j]) in (
            int(mujoco.mjtJoint.mjJNT_HINGE),
            int(mujoco.mjtJoint.mjJNT_SLIDE),
        ):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            if robot.pin_model.existJointName(name):
                damping[robot.pin_joint_idx_v(name)] = m.dof_damping[m.jnt_dofadr[j]]
    return damping


def _task_frame_ids(robot: Robot) -> tuple[int, ...]:
    """The frames tasks track: the end-effector sites, then the gaze site (robot.toml)."""
    pm, frames = robot.pin_model, robot.frames
    names = list(frames.get("end_effectors", {}).values())
    names += [frames["gaze_site"]] if frames.get("gaze_site") else []
    missing = [n for n in names if not pm.existFrame(n)]
    if missing:
        raise ModelError(f"{robot.name}: no frame {missing} in the Pinocchio model")
    return tuple(int(pm.getFrameId(n)) for n in names)


def _subtree_mass(pm: pin.Model, joint_id: int) -> float:
    return float(sum(pm.inertias[j].mass for j in pm.subtrees[joint_id]))


def _axial_inertia(pm: pin.Model, joint_id: int) -> float:
    """Inertia of a wheel's subtree about its own joint axis (at the joint origin)."""
    joint = pm.joints[joint_id]
    axis = _joint_axis(joint)
    inertia = pm.inertias[joint_id]
    c = inertia.lever
    I_origin = inertia.inertia + inertia.mass * (c @ c * np.eye(3) - np.outer(c, c))
    return float(axis @ I_origin @ axis)


def _joint_axis(joint) -> np.ndarray:
    short = joint.shortname()
    if short.endswith("RX"):
        return np.array([1.0, 0.0, 0.0])
    if short.endswith("RY"):
        return np.array([0.0, 1.0, 0.0])
    if short.endswith("RZ"):
        return np.array([0.0, 0.0, 1.0])
    if hasattr(joint, "extract"):
        ext = joint.extract()
        if hasattr(ext, "axis"):
            return np.asarray(ext.axis, dtype=float)
    raise ModelError(f"cannot read the axis of joint type {short}")
