"""The hierarchical whole-body controller (paper section III, Fig. 2a).

High level: DDP plans the WIPM trajectory to the goal over t_f (III-B-3); every T_s = 10 ms the
MPC re-solves over a 1 s horizon from λ(q) of the current full state, tracking that plan (or a
teleop velocity reference). Low level, every tick: the weighted-task QP (eq 8, 16) on the
isolated manipulator dynamics (eq 7) gives q̈ and Γ; wheel torques come from τ1 and the MPC's
τ0 (eq 5).

`step` never raises: failures fall back (previous damped QP solution, or a hold reference for
the MPC) and are counted in the diagnostics.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numba import njit

from controllers import ddp, mpc, qp_kernel, wipm
from controllers.dynamics import WipData, WipModel, lambda_values
from controllers.errors import ControllerError, NonFiniteError, all_finite
from controllers.interface import (
    ControlOutput,
    Goal,
    LazyDiagnostics,
    RobotState,
    Targets,
    TaskParams,
)
from controllers.limits import PhysicalLimits, physical_limits
from controllers.planning import PLAN_DT_S, Planner
from controllers.qp import ACC_BOUND_BIG, WeightedTaskQp, task_norms
from controllers.tasks import (
    ComAngleTask,
    ComRadiusTask,
    EeOrientationTask,
    EePositionTask,
    GazeTask,
    PostureTask,
    RegularizationTask,
    WaiterTask,
)
from robots import Robot

MPC_PERIOD_S = 0.01
# A solve that ends within one stage has failed its first rollout (a plan takes a rollout and a
# backward pass at least), so a spread solve is asked about from two stages on: the same plans
# at the same ticks, a failure noticed a tick later, and no wait at the tick after the start
# for a worker thread that has only just begun.
MIN_STAGES_ASKED = 2

DEFAULT_TASKS = {
    "com_angle": TaskParams(weight=100.0, kp=400.0, kv=40.0),
    "com_radius": TaskParams(weight=30.0, kp=100.0, kv=20.0, enabled=False),
    "ee_position": TaskParams(weight=10.0, kp=400.0, kv=40.0),
    "ee_orientation": TaskParams(weight=10.0, kp=400.0, kv=40.0),
    "gaze": TaskParams(weight=0.5, kp=50.0, kv=14.0, enabled=False),
    "posture": TaskParams(weight=1.0, kp=25.0, kv=10.0),
    "regularization": TaskParams(weight=0.1, kp=0.0, kv=10.0),
    # (off unless robot.toml or a scenario turns it on, in place of the tray frame's level
    # orientation task)
    "waiter": TaskParams(weight=30.0, kp=900.0, kv=60.0, enabled=False),
}
# The waiter's feed-forward looks this far along the MPC's plan (about the orientation task's
# lag, 2/√kp = 50 ms at its default gains); its measured ẍ is low-passed over WAITER_FILTER_S.
WAITER_LOOKAHEAD_S = 0.05
WAITER_FILTER_S = 0.03
# Half the plan's change: the WIPM's predicted ẍ bends away from the robot's in a fast start
# (eq 14 ties it to the θ̈ controls), and the full change over-tilted the tray there.
WAITER_FEEDFORWARD_GAIN = 0.5


@dataclass(frozen=True, eq=False)
class HighLevelTargets:
    """What the MPC hands the low level (§IV): its prediction of θ, θ̇ (N+1) and its controls
    θ̈_ref, τ0 (N) from t_s on, steps of dt_s, as the rows of one (4, N+1) array (`rows`; the
    controls' last entry unused). `at(t)` samples them: θ, θ̇ linear between the predicted
    states, θ̈_ref and τ0 those of the step. Until the next solve is applied (every T_s = one
    step, or a few ticks later when a solve is spread over ticks) the low level keeps following
    this prediction."""

    t_s: float = -math.inf
    dt_s: float = 0.01
    rows: np.ndarray = field(default_factory=lambda: np.zeros((4, 2)))

    @classmethod
    def of(
        cls,
        t_s: float,
        dt_s: float,
        X_pred: np.ndarray,
        U: np.ndarray,
        theta_col: int,
        theta_dot_col: int,
    ) -> HighLevelTargets:
        """From an MPC result (X_pred (N+1, nx), U (N, nu); τ0 = U[:, 1] in 3D, else 0)."""
        rows = np.empty((4, X_pred.shape[0]))
        _prediction_rows(X_pred, U, theta_col, theta_dot_col, rows)
        return cls(t_s, dt_s, rows)

    def at(self, t_s: float) -> tuple[float, float, float, float]:
        """(θ, θ̇, θ̈_ref, τ0) at t_s (clamped to the prediction; zeros before any solve), as
        Python floats (`qp_kernel.sample_rows`, which the controller's QP tick calls itself)."""
        if self.t_s == -math.inf:
            return 0.0, 0.0, 0.0, 0.0
        return qp_kernel.sample_rows(self.rows, self.steps_after(t_s))

    def steps_after(self, t_s: float) -> float:
        """t_s in steps of dt_s after the prediction's start (`qp_kernel.sample_rows`' time)."""
        return (t_s - self.t_s) / self.dt_s


@dataclass
class AxleAcceleration:
    """ẍ of the axle from its speed at successive ticks, low-passed (first order, time
    constant WAITER_FILTER_S): the controller's one measured acceleration (the state holds
    positions and velocities)."""

    t_s: float = -math.inf
    v_mps: float = 0.0
    a_mps2: float = 0.0

    def update(self, t_s: float, v_mps: float) -> float:
        if self.t_s < t_s:
            if self.t_s > -math.inf:
                step = t_s - self.t_s
                a_raw = (v_mps - self.v_mps) / step
                self.a_mps2 += (a_raw - self.a_mps2) * min(1.0, step / WAITER_FILTER_S)
            self.t_s, self.v_mps = t_s, v_mps
        return self.a_mps2


@njit(cache=True)
def _planned_accel_change(X, steps, col, dt, lookahead) -> float:
    """The predicted ẍ (column `col` of X is ẋ) from the step after `steps` on: its mean over
    the next `lookahead` steps less its value at that step."""
    k = min(max(int(steps), 0) + 1, X.shape[0] - 2)
    j = min(k + lookahead, X.shape[0] - 1)
    return (X[j, col] - X[k, col]) / ((j - k) * dt) - (X[k + 1, col] - X[k, col]) / dt


@njit(cache=True)
def _prediction_rows(X, U, theta_col, theta_dot_col, rows) -> None:
    n = U.shape[0]
    for j in range(n + 1):
        rows[0, j] = X[j, theta_col]
        rows[1, j] = X[j, theta_dot_col]
    for j in range(n):
        rows[2, j] = U[j, 0]
        rows[3, j] = U[j, 1] if U.shape[1] > 1 else 0.0
    rows[2, n] = 0.0  # (no control at the last state)
    rows[3, n] = 0.0


class WipmHost(Protocol):
    """What the WIPM state, λ(q) and odometry views read: the hierarchical controller's, and
    the decoupled controller's, which borrows them (controllers/decoupled.py)."""

    robot: Robot
    wip: WipModel
    data: WipData
    spatial: bool
    psi_unwrapped: float
    x_path_offset_m: float

    def wheel_odometry_m(self) -> float: ...

    def _wipm_fields(self) -> tuple[float, ...]: ...


class HierarchicalController:
    """Controller protocol of controllers/interface.py for one robot."""

    kind = "hierarchical"
    x_path_offset_m = 0.0  # wheel odometry at reset (zero_odometry)

    def __init__(self, robot: Robot):
        self.robot = robot
        self.wip = WipModel.from_robot(robot)
        self.data: WipData = self.wip.create_data()
        self.spatial = not self.wip.planar
        self.tasks = self._make_tasks()
        self.task_params = {name: _task_defaults(robot, name) for name in self.tasks}
        self._task_names = tuple(self.tasks)  # (the task set is fixed: only params change)
        self._com_index = self._task_names.index("com_angle")
        self.limits = self._physical_limits()
        self.mpc_params = _mpc_params(robot, self.spatial)
        self.mpc_params.lean = self.limits.lean
        self.planner = dataclasses.replace(Planner.from_robot(robot), lean=self.limits.lean)
        self.mpc = mpc.Mpc(self.spatial, self.mpc_params)
        self.qp = WeightedTaskQp(self.wip, *self._coordinate_limits())
        self.plan: ddp.DdpResult | None = None
        self.plan_goal: Goal | None = None
        self.plan_t0 = 0.0
        self.replan_tried_s = -math.inf  # the last failed replan (`_plan`)
        self.hl = HighLevelTargets()
        self.t_last_mpc = -math.inf  # when the last MPC solve was started
        self.refs_now = (0.0, 0.0, 0.0, 0.0)  # this tick's θ^d, θ̇^d, θ̈^d and τ0 (`hl.at`)
        self._mpc_job: list | None = None  # [t_s, DdpJob, stage budget] of a spread solve
        # who runs a spread solve's stages (inline; a server may give it a thread): the plan
        # and the tick it is applied at are the same with any runner
        self.stage_runner: ddp.StageRunner = ddp.InlineStages()
        self.psi_unwrapped = 0.0
        self.counters = {"qp_failures": 0, "mpc_failures": 0, "plan_failures": 0, "replans": 0}
        self.last_mpc: mpc.MpcResult | None = None
        self.last_tau = np.zeros(self.wip.n_act)  # held when a tick fails
        self.axle_accel = AxleAcceleration()
        self.hold_anchor: np.ndarray | None = None  # WIPM state a zero drive holds (_held)
        self.slow_since_s: float | None = None  # since when the robot is slow (_off_plan)

    # --- setup ---------------------------------------------------------------------------
    def _make_tasks(self) -> dict:
        wip, frames = self.wip, self.robot.frames
        tasks = {"com_angle": ComAngleTask(), "com_radius": ComRadiusTask()}
        for key, site in frames.get("end_effectors", {}).items():
            tasks[f"ee_{key}_position"] = EePositionTask(wip, site, f"ee_{key}_position")
            tasks[f"ee_{key}_orientation"] = EeOrientationTask(wip, site, f"ee_{key}_orientation")
        if frames.get("gaze_site"):
            tasks["gaze"] = GazeTask(wip, frames["gaze_site"])
        tray_site = self._tray_site()
        if tray_site is not None:
            tasks["waiter"] = WaiterTask(wip, tray_site)
        tasks["posture"] = PostureTask(wip)
        tasks["regularization"] = RegularizationTask(wip)
        return tasks

    def _tray_site(self) -> str | None:
        """The end-effector site holding the tray (robot.toml [frames] tray_ee), if any."""
        frames = self.robot.frames
        key = frames.get("tray_ee")
        return None if key is None else frames["end_effectors"][key]

    def _physical_limits(self: WipmHost) -> PhysicalLimits:
        """The base-pitch and lean limits of this robot (controllers/limits.py), about its
        initial pose's q1 and θ."""
        robot = self.robot
        qpos = robot.initial_qpos()
        q, v = robot.mj_to_pin(qpos, np.zeros(robot.mj_model.nv))
        self.wip.compute(self.data, q, v)
        return physical_limits(robot, float(self.data.q_body[0]), float(self.data.theta))

    def _coordinate_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Position limits of the QP's coordinates: the base pitch q1, then the joints."""
        m, names = self.robot.mj_model, self.robot.body_joints
        lo, hi = np.full(len(names) + 1, -np.inf), np.full(len(names) + 1, np.inf)
        lo[0], hi[0] = self.limits.base_pitch_rad
        for i, name in enumerate(names, start=1):
            jid = self.robot._mj_joint_id(name)
            if m.jnt_limited[jid]:
                lo[i], hi[i] = m.jnt_range[jid]
        return lo, hi

    # --- protocol ------------------------------------------------------------------------
    def reset(self, state: RobotState, targets: Targets) -> None:
        """Hold the current pose (EE targets, posture) and plan to the goal from this state."""
        self.wip.compute(self.data, state.q, state.v)
        self.psi_unwrapped = self.data.psi
        self.zero_odometry()
        for task in self.tasks.values():
            if isinstance(task, EePositionTask | EeOrientationTask):
                position, rotation = task.pose_in_heading(self.wip, self.data)
                task.initial = (position, rotation)
                if isinstance(task, EePositionTask):
                    task.target_in_heading_m = position
                else:
                    task.target_rotation = rotation
        if "waiter" in self.tasks:
            self.tasks["waiter"].level_rotation = self.tasks["waiter"].target_rotation.copy()
        self.tasks["posture"].q_ref = self.data.q_body[1:].copy()
        X, _, Z = self.data.com_body_in_heading_m
        self.tasks["com_radius"].radius_ref_m = math.hypot(X, Z)
        self.qp.reset_warm_start()
        self.axle_accel = AxleAcceleration()
        self._mpc_job = None
        self.stage_runner.warm(self.mpc.nx, self.mpc.nu)
        self.mpc.reset()
        self.t_last_mpc = -math.inf
        self.hl = HighLevelTargets()
        self.plan, self.plan_goal, self.replan_tried_s = None, None, -math.inf
        self.hold_anchor = self.slow_since_s = None
        if targets.goal is not None and targets.drive is None:
            self._plan(state.t_s, targets.goal)

    def step(self, state: RobotState, targets: Targets) -> ControlOutput:
        """One tick. Never raises: a non-finite measurement or any failure holds the previous
        tick's torques (a WIP cannot just cut torque) and is counted in the diagnostics."""
        try:
            out = self._step(state, targets)  # (a non-finite q or v: compute raises)
            if not all_finite(out.tau):
                raise NonFiniteError("non-finite torques", tau=out.tau.tolist())
        except (ControllerError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self.counters["qp_failures"] += 1
            return ControlOutput(self.last_tau.copy(), {"error": str(exc), **self.counters})
        self.last_tau = out.tau
        return out

    # --- internals -----------------------------------------------------------------------
    def _step(self, state: RobotState, targets: Targets) -> ControlOutput:
        wip, data = self.wip, self.data
        wip.compute(data, state.q, state.v)
        self._unwrap_heading()
        self._apply_targets(targets)
        t_s = state.t_s
        if t_s - self.t_last_mpc >= MPC_PERIOD_S - 1e-9:
            self._run_mpc(t_s, targets)
        self._mpc_stage(t_s)
        self._follow_specific_force(t_s)
        problem, sol = self._low_level(t_s)
        if sol.fallback:
            self.counters["qp_failures"] += 1
        return ControlOutput(sol.tau, self._diagnostics(problem, sol))

    def _low_level(self, t_s: float):
        """The QP of this tick (eq 7, 8, 16) following the MPC's prediction at t_s. While the
        task stack holds the gains of the current params, one compiled call samples θ^d, θ̇^d,
        θ̈^d and τ0 and solves (`build_solve_following`); otherwise (the first tick, new
        params, a task writing its rows in Python) the sample is set first and `build_solve`
        prepares the stack. The same problem either way, to the last bit."""
        stack = self.qp.prepared_stack(tuple(map(self.task_params.__getitem__, self._task_names)))
        if stack is not None and self.hl.t_s > -math.inf:
            problem, sol, self.refs_now = self.qp.build_solve_following(
                self.data, stack, self.hl.rows, self.hl.steps_after(t_s), self._com_index
            )
            return problem, sol
        self._set_theta_reference(t_s)
        tasks = [(task, self.task_params[name]) for name, task in self.tasks.items()]
        return self.qp.build_solve(self.data, tasks, self.tau0_ref)

    def _follow_specific_force(self, t_s: float) -> None:
        """The waiter task's target from the tray's acceleration (heading frame): along the
        heading the axle's measured ẍ (`AxleAcceleration`) plus part of the change from the
        MPC's planned ẍ at its next step to its mean over the following WAITER_LOOKAHEAD_S
        (feed-forward: the tilt leads the acceleration it answers), across it the centripetal
        ẋ ψ̇ (3D). The EE position task holds the tray still in the heading frame, so the
        axle's acceleration is the tray's."""
        waiter = self.tasks.get("waiter")
        if waiter is None:
            return
        a_meas = self.axle_accel.update(t_s, float(self.data.qd_min[0]))
        res = self.last_mpc
        if res is None or self.hl.t_s == -math.inf or not self.task_params["waiter"].enabled:
            return
        xd = wipm.SP_X_DOT if self.spatial else wipm.PL_X_DOT
        lookahead = max(int(round(WAITER_LOOKAHEAD_S / self.hl.dt_s)), 1)
        change = _planned_accel_change(
            res.X_pred, self.hl.steps_after(t_s), xd, self.hl.dt_s, lookahead
        )
        a_y = float(self.data.qd_min[0] * self.data.qd_min[1]) if self.spatial else 0.0
        waiter.follow((a_meas + WAITER_FEEDFORWARD_GAIN * change, a_y))

    def _unwrap_heading(self: WipmHost) -> None:
        delta = (self.data.psi - self.psi_unwrapped + math.pi) % (2 * math.pi) - math.pi
        self.psi_unwrapped += delta

    def _apply_targets(self, targets: Targets) -> None:
        for key, pose in targets.ee.items():
            pos_task = self.tasks.get(f"ee_{key}_position")
            ori_task = self.tasks.get(f"ee_{key}_orientation")
            if pos_task is not None:
                pos_task.target_in_heading_m = np.asarray(pose.position_m, dtype=float)
            if ori_task is not None:
                ori_task.target_rotation = np.asarray(pose.rotation, dtype=float)
            waiter = self.tasks.get("waiter")
            if waiter is not None and waiter.site == self.robot.frames["end_effectors"][key]:
                waiter.level_rotation = np.ascontiguousarray(pose.rotation, dtype=float)
        gaze = self.tasks.get("gaze")
        if gaze is not None and targets.gaze_point_world_m is not None:
            gaze.target_in_heading_m = self.world_to_heading(targets.gaze_point_world_m)

    def world_to_heading(self, point_world_m: np.ndarray) -> np.ndarray:
        """A world point in the heading frame (origin on the axle midpoint)."""
        c, s = math.cos(self.data.psi), math.sin(self.data.psi)
        d = np.asarray(point_world_m, dtype=float) - [
            self.data.X0_m,
            self.data.Y0_m,
            self.wip.wheel_radius_m,
        ]
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])

    def wipm_state(self: WipmHost) -> np.ndarray:
        """The WIPM state of the current full state (λ(q)'s θ, θ̇; x, ẋ; ψ, X0, Y0)."""
        d = self.data
        if not self.spatial:
            return np.array([d.theta, d.theta_dot, d.X0_m, d.qd_min[0]])
        x_path = self.wheel_odometry_m() - self.x_path_offset_m
        return np.array(
            [
                x_path,
                self.psi_unwrapped,
                d.theta,
                d.qd_min[0],
                d.qd_min[1],
                d.theta_dot,
                d.X0_m,
                d.Y0_m,
            ]
        )

    def wheel_odometry_m(self: WipmHost) -> float:
        """Distance rolled along the heading: R × the mean absolute wheel angle (no slip)."""
        d, iq = self.data, self.wip.iq_wheels
        # the mean in Python floats (== np.mean of these few angles, without its ~5 µs)
        mean = sum([float(d.q_h[i]) for i in iq]) / len(iq)
        return self.wip.wheel_radius_m * (mean + d.q1)

    def zero_odometry(self: WipmHost) -> None:
        """Path length x of the 8-state WIPM counts from here (reset)."""
        self.x_path_offset_m = self.wheel_odometry_m()

    def wipm_params(self: WipmHost) -> wipm.WipmParams:
        """λ(q) of the current state on the WIPM (III-B-2)."""
        return wipm.WipmParams(*self._wipm_fields())

    def _wipm_fields(self: WipmHost) -> tuple[float, ...]:
        """`wipm_params()`'s fields, in WipmParams' order (an MPC re-solve packs them as they
        are: `wipm.packed_checked`): λ(q) of the last compute (`dynamics.lambda_values`), the
        body's yaw inertia the whole robot's a_ψψ less the wheels' and the body CoM's offset
        term (at least 1 kg m²)."""
        wip = self.wip
        x_com, z_com, inertia, inertia_yaw = lambda_values(wip, self.data)
        M = wip.mass_body_kg
        i_yaw = (
            max(inertia_yaw - wip.wheels_yaw_inertia - M * x_com**2, 1.0) if self.spatial else 0.0
        )
        return (
            wip.wheel_radius_m,
            wip.mass_wheels_kg,
            wip.wheel_axial_inertia,
            M,
            x_com,
            z_com,
            inertia,
            wipm.GRAVITY_MPS2,
            wip.wheel_damping_nm_s,
            wip.track_width_m,
            i_yaw,
        )

    def _plan(self, t_s: float, goal: Goal, recovering: bool = False) -> None:
        """Plan the goal from the current state. A failed replan (recovering) keeps the plan it
        was to replace and is tried again REPLAN_MIN_S later: tracking the old plan brings the
        robot back, a hold where it failed (the new goal's fallback) would not."""
        try:
            plan = self.planner.plan(self.wipm_params(), self.wipm_state(), goal, recovering)
        except ControllerError:
            self.counters["plan_failures"] += 1
            self.replan_tried_s = t_s
            if not recovering:
                self.plan, self.plan_goal = None, None
            return
        self.plan, self.plan_goal, self.plan_t0 = plan, goal, t_s

    def _reference(self, t_s: float, targets: Targets, x0: np.ndarray) -> np.ndarray:
        N = int(self.mpc_params.horizon_steps)
        if targets.drive is not None or targets.goal is None:
            drive = targets.drive or _HOLD
            moving = drive.v_mps != 0.0 or drive.omega_radps != 0.0
            anchor = self._held(x0) if not moving else x0
            if moving:
                self.hold_anchor = None
            return mpc.drive_reference(
                anchor, drive.v_mps, drive.omega_radps, N, self.mpc_params.dt
            )
        self.hold_anchor = None
        new_goal = self.plan is None or (
            targets.goal is not self.plan_goal and targets.goal != self.plan_goal
        )  # (by value)
        if new_goal or self._off_plan(t_s, x0):
            self.counters["replans"] += not new_goal
            self._plan(t_s, targets.goal, recovering=not new_goal)
        if self.plan is None:
            return mpc.drive_reference(x0, 0.0, 0.0, N, self.mpc_params.dt)
        start = int(round((t_s - self.plan_t0) / PLAN_DT_S))
        return mpc.plan_window(self.plan.X, start, N)

    def _off_plan(self, t_s: float, x0: np.ndarray) -> bool:
        """The robot is away from its plan (III-B-3's plan is one solve from the start) after
        a push it rolled with, or a yaw it took while the wheels were saturated: REPLAN_FAR_M
        or more off and no longer getting farther (the turnaround of a roll), or at rest
        REPLAN_OFF_M off. Tracking the old plan from there, the MPC runs back as fast as its
        horizon asks and brakes beyond the lean limits, and its 1 s horizon does not find the
        turn-drive-turn a lateral offset needs; so the goal is planned again from here."""
        if not self.spatial or self.plan is None:
            return False
        if t_s - max(self.plan_t0, self.replan_tried_s) < REPLAN_MIN_S:
            return False
        ref = self.plan_state_at(t_s)
        if ref is None:  # (never: self.plan is set)
            return False
        ex, ey = x0[wipm.SP_X0] - ref[wipm.SP_X0], x0[wipm.SP_Y0] - ref[wipm.SP_Y0]
        (vx, vy), (rx, ry) = _ground_velocity(x0), _ground_velocity(ref)
        off = math.hypot(ex, ey)
        if off >= REPLAN_FAR_M and ex * (vx - rx) + ey * (vy - ry) <= 0.0:
            return True
        if not self._slow(x0):
            self.slow_since_s = None
            return False
        if self.slow_since_s is None:
            self.slow_since_s = t_s
        return t_s - self.slow_since_s >= REPLAN_REST_S and off >= REPLAN_OFF_M

    def _held(self, x0: np.ndarray) -> np.ndarray:
        """The state a zero drive holds: fixed once the robot is slow (|ẋ|, |ψ̇| below
        HOLD_SLOW), so the reference stops following it (re-centred on the current position at
        every re-solve, the hold's small tracking errors add up: Krang crept ~5 mm/s); until
        then the current state, so a robot still braking is not pulled back to where the
        command found it."""
        if self.hold_anchor is None and self._slow(x0):
            self.hold_anchor = x0.copy()
        return x0 if self.hold_anchor is None else self.hold_anchor

    def _slow(self, x0: np.ndarray) -> bool:
        """|ẋ| and |ψ̇| below HOLD_SLOW."""
        xd = x0[wipm.SP_X_DOT if self.spatial else wipm.PL_X_DOT]
        psid = x0[wipm.SP_PSI_DOT] if self.spatial else 0.0
        return abs(xd) < HOLD_SLOW_MPS and abs(psid) < HOLD_SLOW_RADPS

    def _run_mpc(self, t_s: float, targets: Targets) -> None:
        """Start a re-solve from this tick's state (§IV). `mpc_params.stages_per_tick` = 0
        solves it now (the paper's timing). n > 0 spreads it: this tick builds the DDP problem
        (WIPM state, λ(q), reference window), the next ones run n stages of it each
        (`_advance_mpc`), and it is applied when it ends, ~4-6 ticks later, so that no tick
        carries a whole solve. The plan is the same either way."""
        if self._mpc_job is not None:  # not finished within a period: finish it first
            self._advance_mpc(all_stages=True)
        self.t_last_mpc = t_s
        x0 = self.wipm_state()
        ref = self._reference(t_s, targets, x0)
        try:
            self.stage_runner.drain()  # (a solve a reset abandoned may still use the workspace)
            job = self.mpc.start_packed(
                x0, wipm.packed_checked(self._wipm_fields(), self.spatial), ref
            )
            if int(self.mpc_params.stages_per_tick) > 0 and self.hl.t_s > -math.inf:
                self.stage_runner.submit(job)
                self._mpc_job = [t_s, job, 0]
                return
        except ControllerError:
            self._mpc_failed()
            return
        self._apply_finished(t_s, job.run())  # the paper's timing, or nothing to follow yet

    @property
    def mpc_pending(self) -> bool:
        """A spread MPC solve has been started and not applied yet."""
        return self._mpc_job is not None

    def _advance_mpc(self, all_stages: bool = False) -> None:
        """This tick's stages of a spread solve (`stages_per_tick` more of them); apply it
        when it has ended within the stages of the ticks so far."""
        pending = self._mpc_job
        if pending is None:  # (never: called while mpc_pending)
            return
        pending[2] = (
            ddp.ALL_STAGES if all_stages else (pending[2] + int(self.mpc_params.stages_per_tick))
        )
        if pending[2] < MIN_STAGES_ASKED:
            return
        try:
            ended = self.stage_runner.ended_within(pending[1], pending[2])
        except ControllerError:  # (StageRunnerError) the low level keeps the last prediction
            self._mpc_job = None
            self._mpc_failed()
            return
        if ended:
            self._mpc_job = None
            self._apply_finished(pending[0], pending[1])

    def _apply_finished(self, t_s: float, job) -> None:
        try:
            result = self.mpc.finish(job)
        except ControllerError:
            self._mpc_failed()
            return
        self.last_mpc = result
        th = wipm.SP_THETA if self.spatial else wipm.PL_THETA
        thd = wipm.SP_THETA_DOT if self.spatial else wipm.PL_THETA_DOT
        self.hl = HighLevelTargets.of(
            t_s, float(self.mpc_params.dt), result.X_pred, result.U, th, thd
        )

    def _mpc_failed(self) -> None:
        self.counters["mpc_failures"] += 1
        self.mpc.reset()

    def _mpc_stage(self, t_s: float) -> None:
        """This tick's part of a spread solve started at an earlier tick: advanced, and
        applied when it ends (before the low level samples the prediction)."""
        if self._mpc_job is not None and self._mpc_job[0] < t_s:
            self._advance_mpc()

    def _set_theta_reference(self, t_s: float) -> None:
        """θ^d, θ̇^d along the MPC prediction, θ̈^d and τ0 its control of the step, into the
        CoM-angle task (`build_solve_following` samples them in its compiled call instead)."""
        self.refs_now = theta, theta_dot, theta_ddot, _ = self.hl.at(t_s)
        self.tasks["com_angle"].set_reference(theta, theta_dot, theta_ddot)

    @property
    def tau0_ref(self) -> float:
        """The MPC's τ0 for this tick (eq 5)."""
        return self.refs_now[3]

    def _diagnostics(self, problem, sol) -> LazyDiagnostics:
        """This tick's diagnostics, built when read (`_diagnostics_dict`); the snapshot copies
        what the next tick overwrites (the task norms in the QP's buffers, the counters)."""
        theta_ref, _, theta_ddot_ref, tau0_mpc = self.refs_now  # (the references, as floats)
        return LazyDiagnostics(
            self._diagnostics_dict,
            sol,
            problem.tau0,
            task_norms(problem, sol),
            self.last_mpc,
            self.data.theta,
            theta_ref,
            theta_ddot_ref,
            dict(self.counters),
            self._bound_coordinates(problem, sol),
            abs(problem.tau0) < abs(tau0_mpc),
        )

    def _bound_coordinates(self, problem, sol) -> tuple[int, ...]:
        """The QP coordinates (0: base pitch, then the joints) whose position-limit
        acceleration bound is active in this tick's solution. The compiled fast path solves
        only problems where none is (0 iterations); PIQP's solutions are checked."""
        if sol.iterations == 0:
            return ()
        tol = 1e-6 * (1.0 + np.abs(sol.qdd))
        hit = (sol.qdd <= problem.x_lo + tol) | (sol.qdd >= problem.x_hi - tol)
        return tuple(np.flatnonzero(hit & (np.abs(problem.x_lo) < ACC_BOUND_BIG)).tolist())

    def limits_binding(self, res, bound_coordinates, yaw_clamped: bool = False) -> list[str]:
        """Which physical limits bind: "lean", "lean_rate", "lean_accel" where the MPC's
        prediction reaches them, "wheel_torque_yaw" where the wheel limits cut the MPC's τ0
        (balance first: `qp_kernel.yaw_cap`), "base_pitch" and joint names where the QP holds
        a coordinate at its position limit (controllers/limits.py)."""
        names = []
        if res is not None:
            names += _lean_binding(res, self.mpc_params.lean, self.spatial)
        if yaw_clamped:
            names.append("wheel_torque_yaw")
        labels = ["base_pitch", *self.robot.body_joints]
        return names + [labels[i] for i in bound_coordinates]

    def _diagnostics_dict(
        self,
        sol,
        tau0,
        norms,
        res,
        theta,
        theta_ref,
        theta_ddot_ref,
        counters,
        bound_coordinates,
        yaw_clamped,
    ) -> dict:
        return {
            "qp_status": sol.status,
            "qp_iter": sol.iterations,
            "qp_solve_us": sol.solve_us,
            "qp_fallback": sol.fallback,
            "active_limits": self.qp.active_limits(sol.tau, self.robot.actuator_names),
            "limits_binding": self.limits_binding(res, bound_coordinates, yaw_clamped),
            "task_residuals": norms.residual_dict(),
            "task_errors": norms.error_dict(),
            "mpc_cost": None if res is None else res.cost,
            "mpc_solve_ms": None if res is None else res.solve_ms,
            "mpc_iter": None if res is None else res.iterations,
            "mpc_status": None if res is None else res.status,
            "theta": theta,
            "theta_ref": theta_ref,
            "theta_ddot_ref": theta_ddot_ref,
            "tau0": tau0,
            **counters,
        }

    # --- views for UIs and runners -------------------------------------------------------
    def plan_xy(self) -> np.ndarray | None:
        """The DDP plan's ground path (world x, y), or None."""
        if self.plan is None:
            return None
        if self.spatial:
            return self.plan.X[:, [wipm.SP_X0, wipm.SP_Y0]]
        return np.c_[self.plan.X[:, wipm.PL_X], np.zeros(len(self.plan.X))]

    def plan_state_at(self, t_s: float) -> np.ndarray | None:
        if self.plan is None:
            return None
        i = min(max(int(round((t_s - self.plan_t0) / PLAN_DT_S)), 0), len(self.plan.X) - 1)
        return self.plan.X[i]


def _ground_velocity(x: np.ndarray) -> tuple[float, float]:
    """(Ẋ0, Ẏ0) of a 3D WIPM state [m/s]."""
    v, psi = x[wipm.SP_X_DOT], x[wipm.SP_PSI]
    return v * math.cos(psi), v * math.sin(psi)


_HOLD = type("Hold", (), {"v_mps": 0.0, "omega_radps": 0.0})()
HOLD_SLOW_MPS, HOLD_SLOW_RADPS = 0.02, 0.02  # slow enough to fix where a hold holds
# At rest this far from the plan's point of the moment, the goal is planned again (scenarios'
# goal criteria are 0.1 m; the MPC's own tracking error at rest is millimetres).
REPLAN_OFF_M = 0.05
REPLAN_MIN_S = 1.0  # a robot held back (an obstacle, a hand) re-plans at most this often
REPLAN_REST_S = 0.3  # slow for this long is at rest (a turnaround is slow for a few ticks)
REPLAN_FAR_M = 0.5  # (a goal run's tracking lag is centimetres)


def _lean_binding(res: mpc.MpcResult, lean: ddp.LeanLimits | None, spatial: bool) -> list[str]:
    """The lean limits that the MPC's prediction `res` reaches (their penalty is active)."""
    if lean is None:
        return []
    th = res.X_pred[:, wipm.SP_THETA if spatial else wipm.PL_THETA]
    thd = res.X_pred[:, wipm.SP_THETA_DOT if spatial else wipm.PL_THETA_DOT]
    m = lean.margin_rad
    out = []
    if th.min() < lean.theta_lo_rad + m or th.max() > lean.theta_hi_rad - m:
        out.append("lean")
    if np.abs(thd).max() > lean.theta_dot_max_radps:
        out.append("lean_rate")
    if np.abs(res.U[:, 0]).max() > lean.theta_ddot_max_radps2:
        out.append("lean_accel")
    return out


def _mpc_params(robot: Robot, spatial: bool) -> mpc.MpcParams:
    """robot.toml [controller.mpc] state_weights / terminal_weights (8-state order
    [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0]; planar robots use θ, θ̇, X0, ẋ) over the authors' MPC weights."""
    params = mpc.MpcParams.default(spatial)
    cfg = robot.config.get("controller", {}).get("mpc", {})
    for key, attr in (("state_weights", "Q"), ("terminal_weights", "Qf")):
        if key in cfg:
            w8 = [float(v) for v in cfg[key]]
            setattr(
                params, attr, np.array(w8 if spatial else [w8[i] for i in ddp.PLANAR_FROM_SPATIAL])
            )
    for key in ("horizon_steps", "stages_per_tick"):
        if key in cfg:
            setattr(params, key, int(cfg[key]))
    return params


def _task_defaults(robot: Robot, name: str) -> TaskParams:
    """robot.toml [controller.tasks.<name>] over the generic default of the task's kind."""
    kind = (
        "ee_position"
        if name.endswith("_position")
        else ("ee_orientation" if name.endswith("_orientation") else name)
    )
    base = DEFAULT_TASKS[kind]
    cfg = robot.config.get("controller", {}).get("tasks", {}).get(name, {})
    return TaskParams(
        weight=float(cfg.get("weight", base.weight)),
        kp=float(cfg.get("kp", base.kp)),
        kv=float(cfg.get("kv", base.kv)),
        enabled=bool(cfg.get("enabled", base.enabled)),
    )
