"""The low-level weighted-task QP (paper III-A-2, eq 8 and 16) on the isolated manipulator
dynamics (eq 7), solved with PIQP.

Decision variables X = q̈ (body: q1..qn). Cost ½‖P X - b‖² with P, b stacked from the tasks
scaled by their weights (eq 8), plus a tiny Tikhonov term so the Hessian is always definite.
Torques are linear in q̈ through eq 7, Γ = 𝒜 q̈ + p (Γ = [τ1, τ2..τn]); wheel torques follow
from (τ0, τ1) by eq 5. So torque limits are linear inequalities on q̈ and joint position limits
become acceleration bounds. Building the problem (`build`) is separate from solving it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import piqp

from controllers.dynamics import WipData, WipModel, isolated_manipulator
from controllers.interface import TaskParams
from controllers.tasks import Task

TIKHONOV = 1e-6
LIMIT_LOOKAHEAD_S = 0.1  # joint limits: stop within this horizon (acceleration bounds)
ACTIVE_TOL = 1e-3  # a torque within 0.1 % of its limit counts as active


@dataclass
class QpProblem:
    H: np.ndarray
    c: np.ndarray
    G: np.ndarray  # rows: Γ = 𝒜 q̈ + p
    g_lo: np.ndarray
    g_hi: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    p: np.ndarray
    tau0: float
    task_rows: list  # (name, weight, P, b, terms) for residuals


@dataclass
class QpSolution:
    qdd: np.ndarray
    gamma: np.ndarray  # [τ1, τ2..τn]
    tau: np.ndarray  # actuator order
    status: str
    iterations: int
    solve_us: float
    fallback: bool


class WeightedTaskQp:
    """Builds and solves the QP; keeps the PIQP solver between ticks (update, warm start)."""

    def __init__(self, wip: WipModel, joint_lo: np.ndarray, joint_hi: np.ndarray):
        self.wip = wip
        self.joint_lo, self.joint_hi = joint_lo, joint_hi  # body joints q2..qn (±inf if none)
        self.solver: piqp.DenseSolver | None = None
        self.prev_qdd = np.zeros(wip.n_body)
        limits = wip.torque_limits_nm
        self.tau_body_lim = limits[list(wip.act_body)]
        self.tau_wheel_lim = limits[list(wip.act_wheels)]

    # --- build ---------------------------------------------------------------------------
    def build(self, data: WipData, tasks: list[tuple[Task, TaskParams]], tau0: float) -> QpProblem:
        wip = self.wip
        tau0 = self.clamp_tau0(tau0)
        calA, p = isolated_manipulator(wip, data.A, data.h, tau0)
        H = TIKHONOV * np.eye(wip.n_body)
        c = np.zeros(wip.n_body)
        rows = []
        for task, params in tasks:
            if not params.enabled or params.weight <= 0.0:
                continue
            P, b, terms = task.rows(wip, data, params)
            w2 = params.weight**2  # eq 8 scales the rows by w
            H += w2 * P.T @ P
            c -= w2 * P.T @ b
            rows.append((task.name, params.weight, P, b, terms))
        tau1_lim = self.tau1_limit(tau0)
        g_hi = np.concatenate([[tau1_lim], self.tau_body_lim]) - p
        g_lo = -np.concatenate([[tau1_lim], self.tau_body_lim]) - p
        x_lo, x_hi = self.acceleration_bounds(data)
        return QpProblem(H, c, calA, g_lo, g_hi, x_lo, x_hi, p, tau0, rows)

    def clamp_tau0(self, tau0: float) -> float:
        """|τ0| must leave room for τ1 within the wheel limits (eq 5)."""
        if self.wip.planar:
            return 0.0
        k = self.wip.wheel_radius_m / self.wip.track_width_m
        cap = 0.5 * float(self.tau_wheel_lim.min()) / k
        return float(np.clip(tau0, -cap, cap))

    def tau1_limit(self, tau0: float) -> float:
        """Largest |τ1| with both wheel torques -τ1/2 ∓ (R/L)τ0 within their limits (eq 5)."""
        lim = float(self.tau_wheel_lim.min())
        if self.wip.planar:
            return lim
        k = self.wip.wheel_radius_m / self.wip.track_width_m
        return 2.0 * (lim - abs(k * tau0))

    def acceleration_bounds(self, data: WipData) -> tuple[np.ndarray, np.ndarray]:
        """q̈ that stops each limited joint before its range ends within LIMIT_LOOKAHEAD_S."""
        n, k = self.wip.n_body, self.wip.n_wheel_coords
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        q, qd = data.q_body[1:], data.qd_min[k + 1 :]
        T = LIMIT_LOOKAHEAD_S
        lo[1:] = 2.0 * (self.joint_lo - q - qd * T) / T**2
        hi[1:] = 2.0 * (self.joint_hi - q - qd * T) / T**2
        # Already past a limit (or nearly): allow at least braking, never an empty box.
        lo[1:], hi[1:] = np.minimum(lo[1:], np.maximum(hi[1:], 0.0)), np.maximum(hi[1:], lo[1:])
        big = 1e4
        return np.clip(lo, -big, big), np.clip(hi, -big, big)

    # --- solve ---------------------------------------------------------------------------
    def solve(self, problem: QpProblem) -> QpSolution:
        t0 = time.perf_counter()
        status, iterations, qdd = self._piqp(problem)
        fallback = status != "solved" or not np.all(np.isfinite(qdd))
        if fallback:
            qdd = 0.5 * self.prev_qdd  # the previous solution, damped
        gamma = problem.G @ qdd + problem.p
        tau = self.actuator_torques(gamma, problem.tau0)
        self.prev_qdd = qdd
        return QpSolution(
            qdd, gamma, tau, status, iterations, 1e6 * (time.perf_counter() - t0), fallback
        )

    def _piqp(self, pb: QpProblem) -> tuple[str, int, np.ndarray]:
        H, G = np.asfortranarray(pb.H), np.asfortranarray(pb.G)
        try:
            if self.solver is None:
                self.solver = piqp.DenseSolver()
                self.solver.settings.eps_abs = 1e-8
                self.solver.settings.eps_rel = 1e-9
                self.solver.setup(H, pb.c, None, None, G, pb.g_lo, pb.g_hi, pb.x_lo, pb.x_hi)
            else:
                self.solver.update(
                    P=H, c=pb.c, G=G, h_l=pb.g_lo, h_u=pb.g_hi, x_l=pb.x_lo, x_u=pb.x_hi
                )
            status = self.solver.solve()
        except (RuntimeError, ValueError) as exc:  # PIQP rejects malformed data
            self.solver = None
            return f"error: {exc}", 0, self.prev_qdd
        result = self.solver.result
        name = str(status).split(".")[-1].lower().replace("piqp_", "")
        return name, int(result.info.iter), np.array(result.x)

    def actuator_torques(self, gamma: np.ndarray, tau0: float) -> np.ndarray:
        """Γ and τ0 → actuator torques: body joints from Γ[1:], wheels from eq 5, clamped."""
        wip = self.wip
        tau = np.zeros(wip.n_act)
        tau[list(wip.act_body)] = gamma[1:]
        tau[list(wip.act_wheels)] = wip.wheels_from_tau01(tau0, gamma[0])
        return np.clip(tau, -wip.torque_limits_nm, wip.torque_limits_nm)

    def active_limits(self, tau: np.ndarray, names: list[str]) -> list[str]:
        lim = self.wip.torque_limits_nm
        return [
            n for n, t, m in zip(names, tau, lim, strict=True) if abs(t) >= m * (1 - ACTIVE_TOL)
        ]


def task_residuals(problem: QpProblem, qdd: np.ndarray) -> dict[str, float]:
    """‖J q̈ - b‖ per task: how far each task is from its reference acceleration."""
    return {name: float(np.linalg.norm(P @ qdd - b)) for name, _, P, b, _ in problem.task_rows}


def task_errors(problem: QpProblem) -> dict[str, float]:
    return {name: float(np.linalg.norm(terms.error)) for name, _, _, _, terms in problem.task_rows}


def finite_or(value: float, default: float = 0.0) -> float:
    return value if math.isfinite(value) else default
