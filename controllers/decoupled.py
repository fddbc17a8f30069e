"""The decoupled "traditional control" baseline (paper ref [37], §IV's comparison).

Upper body and wheels are controlled separately, as in the paper's baseline:

- Body joints q2..qn are held at the initial posture by a stiff joint PD (ω_n ≈ 20 rad/s,
  critically damped, through the body block of eq 7's inertia 𝒜) plus the Γ that the isolated
  manipulator dynamics (eq 7) need for q̈ = 0 — gravity, Coriolis and friction compensation
  from the model. Nothing coordinates the arms with the balance: a base-pitch change moves the
  end-effectors with it.
- Wheels: an LQR on the torque-input WIPM of the whole robot (eq 11-12, X = [θ, θ̇, x, ẋ],
  u = τ1), linearized upright with λ(q) from the full-body CoM at the current pose, discretized
  with Euler at the 1 ms tick, gains by `lqr.dlqr`, refreshed every 10 ms when λ moved. It tracks
  the same DDP reference as the hierarchical controller (`ddp.plan_trajectory` from the same
  WIPM state, eq 15 / 3D), with the plan's θ̈ turned into a τ1 feedforward through eq 12.
  Teleop: `mpc.drive_reference` from an anchor state.
- Spin (3D): τ0 = τ0_plan + I_ψ(θ) (k_p e_ψ + k_v e_ψ̇), I_ψ(θ) the WIPM yaw inertia.
- Wheel torques from (τ0, τ1) by eq 5 (`WipModel.wheels_from_tau01`), all clamped to limits.

`step` never raises: failures give zero torques and a counted diagnostic.
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass, replace

import numpy as np

from controllers import ddp, lqr, mpc, wipm
from controllers.dynamics import WipData, WipModel, isolated_manipulator
from controllers.errors import ControllerError
from controllers.hierarchical import HierarchicalController
from controllers.interface import ControlOutput, Goal, RobotState, Targets, TaskParams
from controllers.planning import PLAN_DT_S, Planner
from robots import Robot

TICK_DT_S = 0.001  # the LQR is discretized at the low-level rate
GAIN_PERIOD_S = 0.01  # λ(q) is re-read (and K recomputed if it moved) this often
# Relative change of L or I that triggers a new gain. The upright linearization depends on λ(q)
# through L and I only (not on X_com/Z_com, which move with the base pitch), and both are
# invariant to the pitch of a rigid body: with the posture held, K is rarely recomputed (a dlqr
# at Δt = 1 ms iterates the Riccati map for ~10 ms).
LAMBDA_REL_TOL = 0.01
FD_STEP = 1e-6

# LQR state weights on [θ, θ̇, x, ẋ] before the `wheel_lqr` scalings, and the τ1 weight.
LQR_Q_THETA = 1.0e4
LQR_Q_THETA_DOT = 1.0e2
LQR_R_TAU1 = 1.0e-2

DEFAULT_PARAMS = {
    # Acceleration gains [1/s², 1/s] of the body-joint PD (ω_n = 20 rad/s, ζ = 1).
    "joint_pd": TaskParams(weight=1.0, kp=400.0, kv=40.0),
    # weight: scales the whole LQR state cost; kp / kv: weights on x and ẋ errors.
    "wheel_lqr": TaskParams(weight=1.0, kp=100.0, kv=100.0),
    # Heading PD acceleration gains (ω_n = 3 rad/s, ζ = 1), times I_ψ(θ).
    "spin_pd": TaskParams(weight=1.0, kp=9.0, kv=6.0),
}


@dataclass
class WheelReference:
    """The WIPM reference at one instant: the LQR's z_ref = [θ, θ̇, x, ẋ], θ̈, spin."""

    z: np.ndarray
    theta_ddot: float = 0.0
    psi: float = 0.0
    psi_dot: float = 0.0
    tau0: float = 0.0


class DecoupledController:
    """Controller protocol of controllers/interface.py: joint PD + wheel LQR (paper ref [37])."""

    kind = "decoupled"

    # The WIPM state, λ(q) and plan views are the hierarchical controller's, so both controllers
    # plan from the same state with the same parameters (a fair comparison).
    wipm_state = HierarchicalController.wipm_state
    wheel_odometry_m = HierarchicalController.wheel_odometry_m
    zero_odometry = HierarchicalController.zero_odometry
    x_path_offset_m = 0.0
    wipm_params = HierarchicalController.wipm_params
    _wipm_fields = HierarchicalController._wipm_fields
    world_to_heading = HierarchicalController.world_to_heading
    plan_xy = HierarchicalController.plan_xy
    plan_state_at = HierarchicalController.plan_state_at
    _unwrap_heading = HierarchicalController._unwrap_heading
    _physical_limits = HierarchicalController._physical_limits

    def __init__(self, robot: Robot):
        self.robot = robot
        self.wip = WipModel.from_robot(robot)
        self.data: WipData = self.wip.create_data()
        self.spatial = not self.wip.planar
        # the hierarchical controller's plan settings, its lean limits included: both
        # controllers track the same plan
        self.planner = replace(Planner.from_robot(robot), lean=self._physical_limits().lean)
        self.task_params = {name: _params_default(robot, name) for name in DEFAULT_PARAMS}
        if not self.spatial:
            del self.task_params["spin_pd"]
        self.limits_nm = self.wip.torque_limits_nm
        self.q_body_ref = np.zeros(len(self.wip.iv_body))
        self.plan: ddp.DdpResult | None = None
        self.plan_goal: Goal | None = None
        self.plan_t0 = 0.0
        self.last_mpc = None  # no MPC here (runners look for it)
        self.t_last_mpc = -math.inf
        self.psi_unwrapped = 0.0
        self.K = np.zeros((1, 4))
        self._gain_key: tuple | None = None
        self._t_last_gain = -math.inf
        self._drive_anchor: tuple[tuple[float, float], float, np.ndarray] | None = None
        self.counters = {
            "qp_failures": 0,
            "mpc_failures": 0,
            "plan_failures": 0,
            "lqr_failures": 0,
            "lqr_updates": 0,
        }

    # --- protocol ------------------------------------------------------------------------
    def reset(self, state: RobotState, targets: Targets) -> None:
        """Hold the current body posture and plan to the goal from this state."""
        self.wip.compute(self.data, state.q, state.v)
        self.psi_unwrapped = self.data.psi
        self.zero_odometry()
        self.q_body_ref = self.data.q_body[1:].copy()
        self.plan, self.plan_goal, self._drive_anchor = None, None, None
        self._gain_key, self._t_last_gain = None, -math.inf
        if targets.goal is not None and targets.drive is None:
            self._plan(state.t_s, targets.goal)

    def step(self, state: RobotState, targets: Targets) -> ControlOutput:
        try:
            return self._step(state, targets)
        except (ControllerError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self.counters["lqr_failures"] += 1
            return ControlOutput(np.zeros(self.wip.n_act), {"error": str(exc), **self.counters})

    # --- internals -----------------------------------------------------------------------
    def _step(self, state: RobotState, targets: Targets) -> ControlOutput:
        self.wip.compute(self.data, state.q, state.v)
        self._unwrap_heading()
        if state.t_s - self._t_last_gain >= GAIN_PERIOD_S - 1e-9:
            self._update_gain(state.t_s)
        x_now, params = self.wipm_state(), self.wipm_params()
        ref = self._reference(state.t_s, targets, x_now)
        tau1, tau1_ff = self._wheel_tau1(x_now, ref, params)
        tau0 = self._spin_tau0(x_now, ref, params) if self.spatial else 0.0
        tau = np.zeros(self.wip.n_act)
        tau[list(self.wip.act_body)] = self._body_torques(tau0)
        tau[list(self.wip.act_wheels)] = self.wip.wheels_from_tau01(tau0, tau1)
        tau_clamped = np.clip(tau, -self.limits_nm, self.limits_nm)
        return ControlOutput(
            tau_clamped, self._diagnostics(ref, tau, tau_clamped, tau0, tau1, tau1_ff)
        )

    def _plan(self, t_s: float, goal: Goal) -> None:
        try:
            self.plan = self.planner.plan(self.wipm_params(), self.wipm_state(), goal)
            self.plan_goal, self.plan_t0 = goal, t_s
        except ControllerError:
            self.counters["plan_failures"] += 1
            self.plan, self.plan_goal = None, None

    # --- wheels: LQR on the torque-input WIPM (eq 11-12) ---------------------------------
    def _update_gain(self, t_s: float) -> None:
        """K of the LQR on the WIPM of the current λ(q); kept while λ and the weights hold."""
        self._t_last_gain = t_s
        params = self.wipm_params()
        weights = self.task_params["wheel_lqr"]
        key = (params.L, params.I, astuple(weights))
        if self._gain_key is not None and not _lambda_moved(self._gain_key, key):
            return
        try:
            self.K = wheel_lqr_gain(params, weights, len(self.wip.iv_wheels))
            self._gain_key = key
            self.counters["lqr_updates"] += 1
        except ControllerError:
            self.counters["lqr_failures"] += 1  # keep the previous gain

    def _wheel_tau1(
        self, x_now: np.ndarray, ref: WheelReference, params: wipm.WipmParams
    ) -> tuple[float, float]:
        """τ1 = τ1_ff(θ̈_ref) - K (z - z_ref)."""
        z = _lqr_state(x_now)
        tau1_ff = tau1_for_theta_ddot(params, ref.z, ref.theta_ddot, len(self.wip.iv_wheels))
        if not self.task_params["wheel_lqr"].enabled:
            return tau1_ff, tau1_ff
        return tau1_ff - float(self.K[0] @ (z - ref.z)), tau1_ff

    def _spin_tau0(self, x_now: np.ndarray, ref: WheelReference, params: wipm.WipmParams) -> float:
        """τ0 = τ0_plan + I_ψ(θ) (k_p e_ψ + k_v e_ψ̇) (the ψ row of the 3D WIPM)."""
        gains = self.task_params.get("spin_pd")
        if gains is None or not gains.enabled:
            return ref.tau0
        inertia = params.yaw_inertia(self.data.theta)
        e_psi = ref.psi - x_now[wipm.SP_PSI]
        e_psi_dot = ref.psi_dot - x_now[wipm.SP_PSI_DOT]
        return ref.tau0 + inertia * (gains.kp * e_psi + gains.kv * e_psi_dot)

    def _reference(self, t_s: float, targets: Targets, x_now: np.ndarray) -> WheelReference:
        if targets.drive is not None or targets.goal is None:
            return self._drive_ref(t_s, targets, x_now)
        self._drive_anchor = None
        if self.plan is None or targets.goal != self.plan_goal:
            self._plan(t_s, targets.goal)
        if self.plan is None:
            return self._drive_ref(t_s, Targets(), x_now)
        return self._plan_ref(t_s)

    def _plan_ref(self, t_s: float) -> WheelReference:
        """The DDP plan at t (linear between its 10 ms knots; its last state past the end)."""
        plan = self.plan
        assert plan is not None  # (_reference's call: with a plan)
        X, U = plan.X, plan.U
        s = max((t_s - self.plan_t0) / PLAN_DT_S, 0.0)
        i = min(int(s), len(X) - 1)
        j = min(i + 1, len(X) - 1)
        frac = s - i if j > i else 0.0
        x_ref = (1.0 - frac) * X[i] + frac * X[j]
        u_ref = U[i] if i < len(U) else np.zeros(U.shape[1])
        return self._as_reference(x_ref, u_ref)

    def _drive_ref(self, t_s: float, targets: Targets, x_now: np.ndarray) -> WheelReference:
        """mpc.drive_reference from the state where the current drive command started."""
        drive = targets.drive
        command = (0.0, 0.0) if drive is None else (drive.v_mps, drive.omega_radps)
        if self._drive_anchor is None or self._drive_anchor[0] != command:
            anchor = x_now.copy()
            # start upright and at rest in θ: the reference is a balanced motion
            if self.spatial:
                anchor[[wipm.SP_THETA, wipm.SP_THETA_DOT]] = 0.0
            else:
                anchor[[wipm.PL_THETA, wipm.PL_THETA_DOT]] = 0.0
            self._drive_anchor = (command, t_s, anchor)
        _, t0, anchor = self._drive_anchor
        elapsed = max(t_s - t0, 0.0)
        x_ref = mpc.drive_reference(anchor, command[0], command[1], 1, elapsed)[-1]
        return self._as_reference(x_ref, np.zeros(2 if self.spatial else 1))

    def _as_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> WheelReference:
        if not self.spatial:
            return WheelReference(z=np.asarray(x_ref, dtype=float), theta_ddot=float(u_ref[0]))
        return WheelReference(
            z=_lqr_state(x_ref),
            theta_ddot=float(u_ref[0]),
            psi=float(x_ref[wipm.SP_PSI]),
            psi_dot=float(x_ref[wipm.SP_PSI_DOT]),
            tau0=float(u_ref[1]),
        )

    # --- upper body: joint PD + isolated-manipulator compensation (eq 7) -----------------
    def _body_torques(self, tau0: float) -> np.ndarray:
        """Γ_b = p_b + 𝒜_bb (k_p e + k_v ė): eq 7 with q̈1 = 0 and q̈_b the PD's, b = q2..qn.

        The inertia is the body-joint block of the isolated manipulator's 𝒜, not the diagonal
        a_jj: at ω_n = 20 rad/s the diagonal PD chattered with period 2 ticks on wip7 (the
        diagonal overstates the coupled effective inertia, so k_v Δt crossed the Euler bound).
        """
        d, k = self.data, self.wip.n_wheel_coords
        calA, p = isolated_manipulator(self.wip, d.A, d.h, tau0)
        gains = self.task_params["joint_pd"]
        if not gains.enabled:
            return p[1:].copy()
        e = self.q_body_ref - d.q_body[1:]
        e_dot = -d.qd_min[k + 1 :]
        return p[1:] + calA[1:, 1:] @ (gains.kp * e + gains.kv * e_dot)

    def _diagnostics(
        self,
        ref: WheelReference,
        tau: np.ndarray,
        tau_clamped: np.ndarray,
        tau0: float,
        tau1: float,
        tau1_ff: float,
    ) -> dict:
        names = self.robot.actuator_names
        active = [names[i] for i in np.flatnonzero(np.abs(tau) > self.limits_nm)]
        return {
            "qp_status": "n/a",
            "qp_iter": 0,
            "qp_solve_us": None,
            "qp_fallback": False,
            "active_limits": active,
            "mpc_cost": None,
            "mpc_solve_ms": None,
            "theta": self.data.theta,
            "theta_ref": float(ref.z[0]),
            "theta_ddot_ref": ref.theta_ddot,
            "x_ref": float(ref.z[2]),
            "x_dot_ref": float(ref.z[3]),
            "tau0": tau0,
            "tau1": tau1,
            "tau1_ff": tau1_ff,
            "lqr_gain": [float(v) for v in self.K[0]],
            "posture_err_max_rad": float(
                np.max(np.abs(self.q_body_ref - self.data.q_body[1:]), initial=0.0)
            ),
            **self.counters,
        }


# --- the torque-input WIPM (eq 11-12) --------------------------------------------------------
def torque_input_linearization(
    params: wipm.WipmParams, wheel_count: int
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of eq 11-12 at upright rest, X = [θ, θ̇, x, ẋ], u = τ1.

    Central differences of `wipm.planar_forward_dynamics` (exact up to O(h²) on this smooth
    model; the tests compare with the analytic upright solution of the 2×2 mass matrix).
    """

    def f(X: np.ndarray, tau1: float) -> np.ndarray:
        x_ddot, theta_ddot = wipm.planar_forward_dynamics(params, X, tau1, wheel_count)
        return np.array([X[1], theta_ddot, X[3], x_ddot])

    A = np.zeros((4, 4))
    for i in range(4):
        dX = np.zeros(4)
        dX[i] = FD_STEP
        A[:, i] = (f(dX, 0.0) - f(-dX, 0.0)) / (2 * FD_STEP)
    zero = np.zeros(4)
    B = ((f(zero, FD_STEP) - f(zero, -FD_STEP)) / (2 * FD_STEP)).reshape(4, 1)
    return A, B


def wheel_lqr_gain(
    params: wipm.WipmParams, weights: TaskParams, wheel_count: int, dt: float = TICK_DT_S
) -> np.ndarray:
    """Discrete LQR gain K (1×4) of the Euler-discretized torque-input WIPM (u = -K z)."""
    A_c, B_c = torque_input_linearization(params, wheel_count)
    A_d, B_d = lqr.discretize_euler(A_c, B_c, dt)
    scale = max(weights.weight, 1e-9)
    Q = np.diag([LQR_Q_THETA, LQR_Q_THETA_DOT, max(weights.kp, 0.0), max(weights.kv, 0.0)])
    K, _ = lqr.dlqr(A_d, B_d, scale * Q * dt, np.array([[LQR_R_TAU1 * dt]]))
    return K


def tau1_for_theta_ddot(
    params: wipm.WipmParams, X: np.ndarray, theta_ddot: float, wheel_count: int
) -> float:
    """The τ1 that gives θ̈ at state X in eq 11-12 (θ̈ is affine in τ1)."""
    _, th0 = wipm.planar_forward_dynamics(params, X, 0.0, wheel_count)
    _, th1 = wipm.planar_forward_dynamics(params, X, 1.0, wheel_count)
    return (theta_ddot - th0) / (th1 - th0)


def _lqr_state(x_wipm: np.ndarray) -> np.ndarray:
    """[θ, θ̇, x, ẋ] of a planar (4) or 3D (8) WIPM state."""
    if x_wipm.shape[0] == wipm.PLANAR_NX:
        return np.asarray(x_wipm, dtype=float)
    return np.array(
        [x_wipm[wipm.SP_THETA], x_wipm[wipm.SP_THETA_DOT], x_wipm[wipm.SP_X], x_wipm[wipm.SP_X_DOT]]
    )


def _lambda_moved(old: tuple, new: tuple) -> bool:
    """(L, I, weights) keys: weights changed, or L or I moved by more than LAMBDA_REL_TOL."""
    if old[2] != new[2]:
        return True
    return any(abs(a - b) > LAMBDA_REL_TOL * abs(a) for a, b in zip(old[:2], new[:2], strict=True))


def _params_default(robot: Robot, name: str) -> TaskParams:
    """robot.toml [controller.decoupled.<name>] over DEFAULT_PARAMS."""
    base = DEFAULT_PARAMS[name]
    cfg = robot.config.get("controller", {}).get("decoupled", {}).get(name, {})
    return TaskParams(
        weight=float(cfg.get("weight", base.weight)),
        kp=float(cfg.get("kp", base.kp)),
        kv=float(cfg.get("kv", base.kv)),
        enabled=bool(cfg.get("enabled", base.enabled)),
    )
