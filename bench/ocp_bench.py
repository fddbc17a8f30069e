"""The WIPM optimal-control problem (§III-B3): the controller's DDP vs CasADi + IPOPT.

Both solve the same problem: 8-state WIPM with explicit Euler (Δt = the plan's), λ(q) of the
robot's initial state, the controller planner's reference and weights, cost
Σ (X_i - Xref_i)ᵀQ(X_i - Xref_i) + u_iᵀR u_i + terminal. IPOPT gets a multiple-shooting
transcription (states and controls as variables, dynamics as equality constraints, the same
|θ| < π/2 bound the DDP enforces) with exact Hessians, started from the same LQR rollout the DDP
starts from. The symbolic dynamics are checked against the numba kernel before use.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from controllers import ddp, wipm
from controllers.interface import Goal
from controllers.planning import PLAN_DT_S, PLAN_HORIZON_S


def controller_ocp(ctrl, goal: Goal, t_f: float) -> ddp.PlanProblem:
    """The OCP the controller's planner solves from its current state (8-state WIPM), over
    t_f instead of the planner's horizon."""
    return ctrl.planner.problem(ctrl.wipm_params(), ctrl.wipm_state(), goal, t_f)


def solve_with_ddp(ocp: ddp.PlanProblem) -> tuple[ddp.DdpResult, float]:
    """(the plan, ms of `ddp.solve_plan`: its LQR start included)."""
    t0 = time.perf_counter()
    result = ddp.solve_plan(ocp)
    return result, 1e3 * (time.perf_counter() - t0)


def casadi_step(p: np.ndarray, dt: float) -> ca.Function:
    """wipm.spatial_step in CasADi symbols (same formulas, packed parameters p)."""
    x = ca.SX.sym("x", 8)
    u = ca.SX.sym("u", 2)
    theta, theta_dot, psi_dot = x[2], x[5], x[4]
    s, c = ca.sin(theta), ca.cos(theta)
    r = p[wipm.P_R]
    xdd = (
        p[wipm.P_G] * s
        + r * s * theta_dot**2
        + (r + p[wipm.P_L] * c) * s * psi_dot**2
        - (p[wipm.P_BETA] + r * c) * u[0]
    ) / (p[wipm.P_ALPHA] + c)
    ml2 = p[wipm.P_ML2]
    inertia = p[wipm.P_IPSI0] + ml2 * s * s
    pdd = (
        u[1] - p[wipm.P_SPIN_DAMP] * psi_dot - ml2 * ca.sin(2.0 * theta) * theta_dot * psi_dot
    ) / inertia
    psi = x[1]
    xn = ca.vertcat(
        x[0] + dt * x[3],
        x[1] + dt * x[4],
        x[2] + dt * x[5],
        x[3] + dt * xdd,
        x[4] + dt * pdd,
        x[5] + dt * u[0],
        x[6] + dt * x[3] * ca.cos(psi),
        x[7] + dt * x[3] * ca.sin(psi),
    )
    return ca.Function("wipm_step", [x, u], [xn])


def model_check(ocp: ddp.PlanProblem, F: ca.Function, n: int = 50) -> float:
    """max |CasADi step - numba step| over random states and controls."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(n):
        x = rng.normal(scale=0.3, size=8)
        u = rng.normal(scale=2.0, size=2)
        ref = wipm.step(ocp.params, x, u, ocp.dynamics.dt)
        worst = max(worst, float(np.max(np.abs(np.array(F(x, u)).ravel() - ref))))
    return worst


def solve_with_ipopt(ocp: ddp.PlanProblem, U0: np.ndarray, X0: np.ndarray) -> dict:
    """IPOPT on the multiple-shooting transcription (8-state model), started from (U0, X0)."""
    p = ocp.params.packed_for(True)
    F = casadi_step(p, ocp.dynamics.dt)
    N, nx, nu = ocp.N, 8, 2
    t_build = time.perf_counter()
    w = ca.SX.sym("w", nx * (N + 1) + nu * N)
    X = ca.reshape(w[: nx * (N + 1)], nx, N + 1)
    U = ca.reshape(w[nx * (N + 1) :], nu, N)
    Xn = F.map(N)(X[:, :N], U)
    g = ca.vertcat(X[:, 0] - ocp.x0, ca.reshape(Xn - X[:, 1:], -1, 1))
    dX = X - ca.DM(ocp.X_ref.T)
    f = (
        ca.sum1(ca.sum2(dX[:, :N] * ca.mtimes(ca.DM(ocp.Q), dX[:, :N])))
        + ca.sum1(ca.sum2(U * ca.mtimes(ca.DM(ocp.R), U)))
        + ca.dot(dX[:, N], ca.mtimes(ca.DM(ocp.Q_f), dX[:, N]))
    )
    solver = ca.nlpsol(
        "wipm",
        "ipopt",
        {"x": w, "f": f, "g": g},
        {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.tol": 1e-10,
            "ipopt.max_iter": 500,
        },
    )
    lbx = np.full(w.shape[0], -np.inf)
    ubx = np.full(w.shape[0], np.inf)
    theta_idx = np.arange(N + 1) * nx + wipm.SP_THETA
    lbx[theta_idx], ubx[theta_idx] = -wipm.THETA_FALLEN_RAD, wipm.THETA_FALLEN_RAD
    w0 = np.concatenate([X0.ravel(), U0.ravel()])
    build_s = time.perf_counter() - t_build
    t0 = time.perf_counter()
    sol = solver(x0=w0, lbg=0.0, ubg=0.0, lbx=lbx, ubx=ubx)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    stats = solver.stats()
    return {
        "cost": float(sol["f"]),
        "solve_ms": solve_ms,
        "build_s": build_s,
        "status": stats.get("return_status"),
        "iterations": stats.get("iter_count"),
        "model_check_max_abs": model_check(ocp, F),
    }


def compare(ocp: ddp.PlanProblem) -> dict:
    solve_with_ddp(ocp)  # first call: JIT/cache load out of the timing
    result, ddp_ms = solve_with_ddp(ocp)
    ip = solve_with_ipopt(ocp, *ddp.initial_guess(ocp))  # the DDP's own start
    rel = abs(result.cost - ip["cost"]) / max(abs(ip["cost"]), 1e-300)
    return {
        "ocp_steps": ocp.N,
        "ocp_ddp_ms": ddp_ms,
        "ocp_ddp_cost": result.cost,
        "ocp_ddp_iterations": result.iterations,
        "ocp_ddp_status": result.status,
        "ocp_ipopt_ms": ip["solve_ms"],
        "ocp_ipopt_cost": ip["cost"],
        "ocp_ipopt_iterations": ip["iterations"],
        "ocp_ipopt_status": ip["status"],
        "ocp_ipopt_build_s": ip["build_s"],
        "ocp_casadi_model_check_max_abs": ip["model_check_max_abs"],
        "ddp_speedup_vs_ipopt": ip["solve_ms"] / ddp_ms,
        "ddp_cost_rel_diff": rel if math.isfinite(rel) else None,
    }


def time_full_plan(ctrl, goal: Goal, repeats: int) -> list[float]:
    """ms of the controller's own plan call (`Planner.plan`) from its current state."""
    out = []
    for _ in range(repeats):
        params, x0 = ctrl.wipm_params(), ctrl.wipm_state()
        t0 = time.perf_counter()
        plan = ctrl.planner.plan(params, x0, goal)
        out.append(1e3 * (time.perf_counter() - t0))
        assert plan.X.shape[0] == int(round(PLAN_HORIZON_S / PLAN_DT_S)) + 1, plan.X.shape
    return out
