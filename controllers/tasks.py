"""Tasks of the low-level weighted QP (paper III-A-2, eq 8 and 16), Pink/mink style.

Each task maps the body accelerations q̈ (q1..qn, n = WipModel.n_body) to a task acceleration:
ẍ_t = J_t q̈ + J̇_t q̇, and asks for ẍ_t^ref = ẍ^d - Kp (x_t - x^d) - Kv (ẋ_t - ẋ^d). The base
class builds the least-squares rows of eq 16: P_t = J_t, b_t = ẍ_t^ref - J̇_t q̇; the QP stacks
them scaled by the task weights (eq 8). Kinematics come from the heading-frame configuration
(controllers.dynamics), so every target is expressed in the heading frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numba import njit

from controllers import qp_kernel
from controllers.dynamics import WipData, WipModel
from controllers.interface import TaskParams
from controllers.wipm import GRAVITY_MPS2


@dataclass
class TaskTerms:
    """What a task contributes: Jacobian, drift J̇q̇, current error and velocity (for logs)."""

    J: np.ndarray
    drift: np.ndarray
    error: np.ndarray  # x_t - x^d
    velocity: np.ndarray  # ẋ_t - ẋ^d


@dataclass
class TaskRows:
    """Views of one task's rows in the QP's preallocated stack (controllers.qp_kernel), the
    targets of `Task.write_terms`. They start zeroed and only their task writes them."""

    J: np.ndarray  # dim × n
    drift: np.ndarray
    error: np.ndarray
    velocity: np.ndarray
    feedforward: np.ndarray


class Task:
    """Base: subclasses implement `terms`; `rows` builds (P_t, b_t) of eq 16; `write_terms`
    writes the same terms into preallocated rows (the compiled QP build, no new arrays).

    `kind` names the compiled version of `write_terms` in `qp_kernel.task_rows` (the fused
    tick writes those rows itself, from `target_vector`: the task's targets, flat, updated in
    place by its setters and never rebound, since the QP's task stack holds it);
    `TASK_PYTHON` (custom tasks) keeps `write_terms` in Python."""

    name: str = "task"
    dim: int = 1
    kind: int = qp_kernel.TASK_PYTHON
    target_vector: np.ndarray = np.zeros(0)  # read-only default: no targets

    def terms(self, wip: WipModel, data: WipData) -> TaskTerms:
        raise NotImplementedError

    def write_terms(self, wip: WipModel, data: WipData, out: TaskRows) -> None:
        """`terms` and `feedforward` copied into `out` (subclasses write in place, same
        values: tests/controllers/test_qp_kernel.py checks them equal)."""
        t = self.terms(wip, data)
        out.J[:] = t.J
        out.drift[:] = t.drift
        out.error[:] = t.error
        out.velocity[:] = t.velocity
        out.feedforward[:] = self.feedforward()

    def feedforward(self) -> np.ndarray:
        """ẍ^d, the desired task acceleration (zero unless a planner provides one)."""
        zero = getattr(self, "_zero_feedforward", None)
        if zero is None or zero.shape[0] != self.dim:
            zero = self._zero_feedforward = np.zeros(self.dim)  # read-only use: allocated once
        return zero

    def rows(self, wip: WipModel, data: WipData, params: TaskParams):
        t = self.terms(wip, data)
        a_ref = self.feedforward() - params.kp * t.error - params.kv * t.velocity
        return t.J, a_ref - t.drift, t


class ComAngleTask(Task):
    """θ, the body-CoM angle from the vertical (III-B-2), tracking the MPC's θ, θ̇, θ̈_ref."""

    name, dim, kind = "com_angle", 1, qp_kernel.TASK_COM_ANGLE

    def __init__(self):
        self.target_vector = np.zeros(3)  # θ^d, θ̇^d, θ̈^d

    def set_reference(self, theta: float, theta_dot: float, theta_ddot: float) -> None:
        v = self.target_vector
        v[0], v[1], v[2] = theta, theta_dot, theta_ddot

    @property
    def theta_ref(self) -> float:
        return float(self.target_vector[0])

    @property
    def theta_dot_ref(self) -> float:
        return float(self.target_vector[1])

    @property
    def theta_ddot_ref(self) -> float:
        return float(self.target_vector[2])

    def feedforward(self) -> np.ndarray:
        return np.array([self.theta_ddot_ref])

    def terms(self, wip, data):
        return TaskTerms(
            data.J_theta[None, :],
            np.array([data.theta_drift]),
            np.array([data.theta - self.theta_ref]),
            np.array([data.theta_dot - self.theta_dot_ref]),
        )

    def rows(self, wip, data, params):
        """Task.rows in scalar arithmetic (the same IEEE operations on 1-vectors)."""
        t = self.terms(wip, data)
        error, velocity = data.theta - self.theta_ref, data.theta_dot - self.theta_dot_ref
        a_ref = self.theta_ddot_ref - params.kp * error - params.kv * velocity
        return t.J, np.array([a_ref - data.theta_drift]), t

    def write_terms(self, wip, data, out):
        out.J[0] = data.J_theta
        out.drift[0] = data.theta_drift
        out.error[0] = data.theta - self.theta_ref
        out.velocity[0] = data.theta_dot - self.theta_dot_ref
        out.feedforward[0] = self.theta_ddot_ref


class ComRadiusTask(Task):
    """L, the body CoM's distance from the wheel axle in the sagittal plane (the WIPM's
    pendulum length, §III-B: L = hypot(X_com, Z_com)), held at its initial value. The CoM-angle
    task sets only the CoM's direction; without this one the QP reaches a fast lean by folding
    the body, and the CoM then falls faster than g: in a hard catch the wheels left the floor.
    With the heading-frame CoM (X, Z), its rates and drift (J̇q̇):
        J_L = (X J_X + Z J_Z) / L,   L̇ = (X Ẋ + Z Ż) / L,
        J̇_L q̇ = (X a_X + Z a_Z + Ẋ² + Ż² - L̇²) / L."""

    name, dim, kind = "com_radius", 1, qp_kernel.TASK_COM_RADIUS

    def __init__(self):
        self.target_vector = np.zeros(1)  # L^d [m]

    @property
    def radius_ref_m(self) -> float:
        return float(self.target_vector[0])

    @radius_ref_m.setter
    def radius_ref_m(self, value: float) -> None:
        self.target_vector[0] = value

    def terms(self, wip, data):
        t = TaskTerms(np.zeros((1, wip.n_body)), np.zeros(1), np.zeros(1), np.zeros(1))
        self._rows(data, t)
        return t

    def write_terms(self, wip, data, out):
        self._rows(data, out)
        out.feedforward[0] = 0.0

    def _rows(self, data, out) -> None:
        """The compiled rows (`qp_kernel.com_radius_rows`, the one implementation)."""
        qp_kernel.com_radius_rows(
            data.J_com_body,
            data.com_body_in_heading_m,
            data.com_body_vel_in_heading,
            data.com_body_drift,
            self.target_vector,
            out.J,
            out.drift,
            out.error,
            out.velocity,
        )


class _FrameTask(Task):
    """Shared kinematics of a MuJoCo site seen by Pinocchio as a frame (heading frame): its
    terms are those `WipModel.compute` filled in `data.frame_*[slot]`."""

    def __init__(self, wip: WipModel, site: str):
        self.site = site
        self.slot = wip.frame_slot(site)
        self.frame_id = wip.frame_ids[self.slot]
        self.initial: tuple[np.ndarray, np.ndarray] | None = None  # (position, R) at the reset

    def _frame(self, wip: WipModel, data: WipData):
        """(J (6 × n, w.r.t. the body rates), v6, a6, oMf (4 × 4)), world-aligned."""
        k = self.slot
        return (
            data.frame_jac[k] @ data.J_tf_body,
            data.frame_vel[k],
            data.frame_acc[k],
            data.frame_pose[k],
        )

    def _frame_raw(self, wip: WipModel, data: WipData):
        """(J_frame (6 × nv), v6, a6, oMf (4 × 4)): the compiled task rows' inputs."""
        k = self.slot
        return data.frame_jac[k], data.frame_vel[k], data.frame_acc[k], data.frame_pose[k]

    def pose_in_heading(self, wip: WipModel, data: WipData) -> tuple[np.ndarray, np.ndarray]:
        oMf = data.frame_pose[self.slot]
        return oMf[:3, 3] - data.axle_in_world_m, oMf[:3, :3].copy()


class EePositionTask(_FrameTask):
    """End-effector position in the heading frame (eq 16's r_ee)."""

    dim, kind = 3, qp_kernel.TASK_EE_POSITION

    def __init__(self, wip, site, name):
        super().__init__(wip, site)
        self.name = name
        self.target_vector = np.zeros(3)

    @property
    def target_in_heading_m(self) -> np.ndarray:
        return self.target_vector

    @target_in_heading_m.setter
    def target_in_heading_m(self, value) -> None:
        self.target_vector[:] = value

    def terms(self, wip, data):
        J6, vel, acc, oMf = self._frame(wip, data)
        position = oMf[:3, 3] - data.axle_in_world_m
        return TaskTerms(J6[:3], acc[:3], position - self.target_in_heading_m, vel[:3])

    def write_terms(self, wip, data, out):  # feedforward: zero (the rows start zeroed)
        J_frame, v6, a6, oMf = self._frame_raw(wip, data)
        qp_kernel.position_task_rows(
            J_frame,
            data.J_tf_body,
            data.jtf_pattern,
            v6,
            a6,
            oMf,
            data.axle_in_world_m,
            np.asarray(self.target_in_heading_m, dtype=float),
            out.J,
            out.drift,
            out.error,
            out.velocity,
        )


class EeOrientationTask(_FrameTask):
    """End-effector orientation (eq 16's φ_ee): error log3(R_dᵀ R) expressed in the world."""

    dim, kind = 3, qp_kernel.TASK_EE_ORIENTATION

    def __init__(self, wip, site, name):
        super().__init__(wip, site)
        self.name = name
        self.target_vector = np.eye(3).ravel()  # R_d, row-major
        self._scratch = np.zeros(12)  # the kernel's R_dᵀ R and log

    @property
    def target_rotation(self) -> np.ndarray:
        return self.target_vector.reshape(3, 3)

    @target_rotation.setter
    def target_rotation(self, value) -> None:
        self.target_vector[:] = np.asarray(value, dtype=float).ravel()

    def terms(self, wip, data):
        J6, vel, acc, oMf = self._frame(wip, data)
        error = self.target_rotation @ pin.log3(self.target_rotation.T @ oMf[:3, :3])
        return TaskTerms(J6[3:], acc[3:], error, vel[3:])

    def write_terms(self, wip, data, out):  # feedforward: zero (the rows start zeroed)
        J_frame, v6, a6, oMf = self._frame_raw(wip, data)
        qp_kernel.orientation_task_rows(
            J_frame,
            data.J_tf_body,
            data.jtf_pattern,
            v6,
            a6,
            oMf,
            self.target_rotation,
            out.J,
            out.drift,
            out.error,
            out.velocity,
            self._scratch,
        )


WAITER_TILT_MAX_RAD = 0.3


class WaiterTask(EeOrientationTask):
    """A non-slip tray: the tray frame's orientation task (eq 16's φ_ee rows, the compiled
    EE-orientation kind) whose target tilts the held ("level") orientation so that the tray
    normal follows the specific force a cup on it feels, f = a_tray - g (heading frame). With
    the normal along f the cup feels no shear in the tray's plane, whatever the robot's
    acceleration: a waiter's tilt. a_tray comes feed-forward from the MPC's plan
    (`follow`); the level task on the same frame is the other choice (one of them enabled)."""

    def __init__(self, wip, site):
        super().__init__(wip, site, "waiter")
        self.level_rotation = np.eye(3)
        self.tilt_rad = 0.0  # the last target's tilt from the level orientation

    def follow(self, accel_in_heading_mps2: tuple[float, float]) -> None:
        """Target = the rotation taking the vertical onto f = (a_x, a_y, g), times the level
        orientation; the tilt saturates at WAITER_TILT_MAX_RAD (a cup that needs more is lost
        anyway, and a tray swung further takes the arm's torque from the balance). One
        compiled call writes the target in place (`tilted_target`)."""
        a_x, a_y = accel_in_heading_mps2
        self.tilt_rad = tilted_target(
            float(a_x), float(a_y), WAITER_TILT_MAX_RAD, self.level_rotation, self.target_vector
        )


@njit(cache=True)
def tilted_target(a_x, a_y, tilt_max_rad, level, out) -> float:
    """out (R_d, 9 entries row-major) = `tilt_to_specific_force` of the acceleration, scaled
    down to tilt_max_rad, times `level`; returns the tilt [rad]."""
    a = math.hypot(a_x, a_y)
    scale = min(1.0, GRAVITY_MPS2 * math.tan(tilt_max_rad) / max(a, 1e-12))
    R = tilt_to_specific_force(scale * a_x, scale * a_y)
    for i in range(3):
        for j in range(3):
            out[3 * i + j] = R[i, 0] * level[0, j] + R[i, 1] * level[1, j] + R[i, 2] * level[2, j]
    return math.atan2(scale * a, GRAVITY_MPS2)


@njit(cache=True)
def tilt_to_specific_force(a_x, a_y):
    """The smallest rotation taking e_z onto the unit vector of (a_x, a_y, g) (Rodrigues)."""
    norm = math.sqrt(a_x * a_x + a_y * a_y + GRAVITY_MPS2 * GRAVITY_MPS2)
    nx, ny, nz = a_x / norm, a_y / norm, GRAVITY_MPS2 / norm
    s = math.hypot(nx, ny)  # sin of the angle; the axis is e_z × n / s = (-ny, nx, 0) / s
    R = np.eye(3)
    if s < 1e-12:
        return R
    kx, ky, c = -ny / s, nx / s, nz
    v = 1.0 - c
    R[0, 0], R[0, 1], R[0, 2] = c + kx * kx * v, kx * ky * v, ky * s
    R[1, 0], R[1, 1], R[1, 2] = kx * ky * v, c + ky * ky * v, -kx * s
    R[2, 0], R[2, 1], R[2, 2] = -ky * s, kx * s, c
    return R


class GazeTask(_FrameTask):
    """The gaze site's +x axis points at a target point (heading frame): a 2-DoF pointing task.

    Error: the rotation vector a × u (a the line of sight, u the unit vector to the target),
    projected orthogonally to a; its rate is the angular velocity's part orthogonal to a.
    """

    name, dim = "gaze", 3

    def __init__(self, wip, site):
        super().__init__(wip, site)
        self.target_in_heading_m = np.array([3.0, 0.0, 1.0])

    def terms(self, wip, data):
        J6, vel, acc, oMf = self._frame(wip, data)
        axis = oMf[:3, 0]
        to_target = self.target_in_heading_m - (oMf[:3, 3] - data.axle_in_world_m)
        u = to_target / max(np.linalg.norm(to_target), 1e-6)
        proj = np.eye(3) - np.outer(axis, axis)
        error = -np.cross(axis, u)  # rotating by +a×u brings a onto u: error = -(a×u)
        return TaskTerms(proj @ J6[3:], proj @ acc[3:], error, proj @ vel[3:])


class PostureTask(Task):
    """Body joints q2..qn toward a reference posture (the initial one by default)."""

    name, kind = "posture", qp_kernel.TASK_POSTURE

    def __init__(self, wip: WipModel, joint_weights: np.ndarray | None = None):
        self.dim = wip.n_body - 1
        self.target_vector = np.zeros(2 * self.dim)  # q_ref, then the joint weights
        self.joint_weights = np.ones(self.dim) if joint_weights is None else joint_weights
        self._J = np.hstack([np.zeros((self.dim, 1)), np.eye(self.dim)])
        self._zero = np.zeros(self.dim)  # the drift (read-only)

    @property
    def q_ref(self) -> np.ndarray:
        return self.target_vector[: self.dim]

    @q_ref.setter
    def q_ref(self, value) -> None:
        self.target_vector[: self.dim] = value

    @property
    def joint_weights(self) -> np.ndarray:
        return self.target_vector[self.dim :]

    @joint_weights.setter
    def joint_weights(self, value) -> None:
        self.target_vector[self.dim :] = value

    def terms(self, wip, data):
        k = wip.n_wheel_coords
        error = self.joint_weights * (data.q_body[1:] - self.q_ref)
        velocity = self.joint_weights * data.qd_min[k + 1 :]
        return TaskTerms(self.joint_weights[:, None] * self._J, self._zero, error, velocity)

    def write_terms(self, wip, data, out):  # drift, feedforward: zero (rows start zeroed)
        k, w = wip.n_wheel_coords, self.joint_weights
        np.multiply(w[:, None], self._J, out=out.J)
        np.subtract(data.q_body[1:], self.q_ref, out=out.error)
        out.error *= w  # == w * (q - q_ref): the product commutes exactly
        np.multiply(w, data.qd_min[k + 1 :], out=out.velocity)


class RegularizationTask(Task):
    """Damps all body rates: q̈ = -Kv q̇ (the authors' speed regulation, eq 16's w_reg rows)."""

    name, kind = "regularization", qp_kernel.TASK_REGULARIZATION

    def __init__(self, wip: WipModel):
        self.dim = wip.n_body
        self._J = np.eye(self.dim)
        self._zero = np.zeros(self.dim)  # drift and error (read-only)

    def terms(self, wip, data):
        k = wip.n_wheel_coords
        return TaskTerms(self._J, self._zero, self._zero, data.qd_min[k:].copy())

    def write_terms(self, wip, data, out):  # drift, error, feedforward: zero
        out.J[:] = self._J
        out.velocity[:] = data.qd_min[wip.n_wheel_coords :]
