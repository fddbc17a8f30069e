"""The MPC's optimal-control problem on the project's DDP and on Crocoddyl's FDDP (C++).

`python -m bench.ocp_peers [--json] [--repeats N]`; `wheelie bench` reports the same figures
under `ocp_peers` (docs/performance.md).

The problem, one for both solvers: the MPC's size and weights (8 states, 2 controls, N = 100 ×
10 ms, `MpcParams.default(True)`'s Q, R, Q_f), on the WIPM of Krang's initial λ(q) linearized
upright at the heading of the start (`wipm.linearize_upright`, explicit Euler as the DDP's
WIPM: x' = A x + B u exactly, no drift: positions and heading do not enter the rates), tracking
the 1 s window of the controller's 20 s plan that starts at 2 s (the ramp's middle), from that
plan's state there pushed (θ + 0.05 rad, ẋ + 0.3 m/s). Cost Σ (x - x_ref)ᵀQ(x - x_ref) + uᵀRu
+ terminal: the DDP's own form; Crocoddyl's `ActionModelLQR` per node with Q' = 2Q, q = -2Q
x_ref (the same minimizer; its cost + Σ x_refᵀQ x_ref is the DDP's). Both start from zero
controls and their rollout (`is_feasible`), both to their default tolerances (DDP tol_rel
1e-6, FDDP th_stop 1e-9). The optimum of both is checked against the condensed least-squares
solution (U = -(ΓᵀQ̄Γ + R̄)⁻¹ΓᵀQ̄(Φx0 - X_ref), numpy).

Timing: `repeats` solves of each, alternating (which goes first alternates too), medians; the
DDP through `ddp.solve_ddp` with its workspace preallocated (validation and loading in the
Python wrapper included, as the MPC calls it) and its compiled kernel alone (`job.run()` after
`prepare_ddp`); Crocoddyl's `solver.solve` (problem built once; `problem.nthreads = 1`: the DDP
is one thread) and its C++ part alone (less a `solve` with maxiter 0: the conversion of the
start's 201 vectors). Per iteration = solve time / the solver's own iteration count (1 for
both on this LQ problem: the first step is the Riccati solution).

Also, for scale (no peer: Crocoddyl has no C++ model of this WIPM, and a Python action model
would time Python): the DDP on the nonlinear WIPM of the same start, reference and weights
(`ddp_nonlinear_*`).

Crocoddyl is an optional peer (the extra `peers`: `pip install -e '.[peers]'`): without it
the figures say `missing` and only the DDP's are measured.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from controllers import ddp, lqr, wipm
from controllers.mpc import MpcParams

WINDOW_START_S = 2.0  # the MPC's window of the plan starts here (moving, mid-ramp)
PUSH = {wipm.SP_THETA: 0.05, wipm.SP_X_DOT: 0.3}  # the start's offset from the plan


def crocoddyl_or_none():
    try:
        import crocoddyl
    except ImportError:
        return None
    return crocoddyl


def mpc_problem(ctrl, goal) -> dict:
    """The MPC-sized LQ problem (module docstring) from a controller at its initial state."""
    params = ctrl.wipm_params()
    plan = ctrl.planner.plan(params, ctrl.wipm_state(), goal)
    mp = MpcParams.default(True)
    k = int(round(WINDOW_START_S / plan.dt))
    X_ref = np.array(plan.X[k : k + int(mp.horizon_steps) + 1])
    x0 = X_ref[0].copy()
    for i, dx in PUSH.items():
        x0[i] += dx
    return lq_problem(params, X_ref, x0)


def lq_problem(params: wipm.WipmParams, X_ref: np.ndarray, x0: np.ndarray) -> dict:
    """The WIPM of `params` linearized upright at x0's heading (explicit Euler, the MPC's Δt),
    the MPC's weights, tracking X_ref (N + 1, 8) from x0."""
    mp = MpcParams.default(True)
    dt = float(mp.dt)
    A_c, B_c = wipm.linearize_upright(params, True, float(x0[wipm.SP_PSI]))
    A, B = lqr.discretize_euler(A_c, B_c, dt)
    Q, R, Qf = (
        ddp.weight_matrix(np.asarray(w, dtype=float), n, name)
        for w, n, name in ((mp.Q, 8, "Q"), (mp.R, 2, "R"), (mp.Qf, 8, "Q_f"))
    )
    return {
        "A": A,
        "B": B,
        "Q": Q,
        "R": R,
        "Qf": Qf,
        "x0": np.asarray(x0, dtype=float),
        "X_ref": np.asarray(X_ref, dtype=float),
        "N": len(X_ref) - 1,
        "params": params,
        "dt": dt,
    }


def condensed_optimum(pb: dict) -> tuple[np.ndarray, np.ndarray]:
    """(U, X) of the LQ problem by its condensed normal equations (numpy, dense)."""
    A, B, N = pb["A"], pb["B"], pb["N"]
    nx, nu = B.shape
    Phi = np.zeros(((N + 1) * nx, nx))
    Gam = np.zeros(((N + 1) * nx, N * nu))
    Phi[:nx] = np.eye(nx)
    for i in range(N):
        Phi[(i + 1) * nx : (i + 2) * nx] = A @ Phi[i * nx : (i + 1) * nx]
        Gam[(i + 1) * nx : (i + 2) * nx] = A @ Gam[i * nx : (i + 1) * nx]
        Gam[(i + 1) * nx : (i + 2) * nx, i * nu : (i + 1) * nu] = B
    Qbar = np.kron(np.eye(N + 1), pb["Q"])
    Qbar[N * nx :, N * nx :] = pb["Qf"]
    Rbar = np.kron(np.eye(N), pb["R"])
    e0 = Phi @ pb["x0"] - pb["X_ref"].ravel()
    U = -np.linalg.solve(Gam.T @ Qbar @ Gam + Rbar, Gam.T @ Qbar @ e0)
    return U.reshape(N, nu), (Phi @ pb["x0"] + Gam @ U).reshape(N + 1, nx)


def ddp_cost(pb: dict, X: np.ndarray, U: np.ndarray) -> float:
    dX = X - pb["X_ref"]
    return float(
        np.einsum("ij,jk,ik->", dX[:-1], pb["Q"], dX[:-1])
        + np.einsum("ij,jk,ik->", U, pb["R"], U)
        + dX[-1] @ pb["Qf"] @ dX[-1]
    )


class DdpLinear:
    """The project's DDP on the LQ problem (`ddp.Dynamics.linear`), workspace preallocated."""

    def __init__(self, pb: dict):
        self.pb = pb
        self.dyn = ddp.Dynamics.linear(pb["A"], pb["B"])
        self.ws = ddp.DdpWorkspace(pb["N"], 8, 2)
        self.U0 = np.zeros((pb["N"], 2))

    def _args(self):
        pb = self.pb
        return (self.dyn, pb["x0"], self.U0, pb["X_ref"], pb["Q"], pb["R"], pb["Qf"])

    def solve(self) -> tuple[float, ddp.DdpResult]:
        t0 = time.perf_counter()
        result = ddp.solve_ddp(*self._args(), workspace=self.ws)
        return time.perf_counter() - t0, result

    def kernel(self) -> float:
        job = ddp.prepare_ddp(*self._args(), workspace=self.ws)
        t0 = time.perf_counter()
        job.run()
        return time.perf_counter() - t0


class CrocoddylLqr:
    """Crocoddyl FDDP on the same problem: one `ActionModelLQR` per node (its own q)."""

    def __init__(self, crocoddyl, pb: dict):
        A, B, Q, R, Qf, X_ref, N = (pb[k] for k in ("A", "B", "Q", "R", "Qf", "X_ref", "N"))
        nx, nu = B.shape
        zeros_xu, f0, r0 = np.zeros((nx, nu)), np.zeros(nx), np.zeros(nu)

        def node(W, x_ref):
            return crocoddyl.ActionModelLQR(
                A, B, 2.0 * W, 2.0 * R, zeros_xu, f0, -2.0 * W @ x_ref, r0
            )

        self.running = [node(Q, X_ref[i]) for i in range(N)]
        self.terminal = node(Qf, X_ref[N])
        self.problem = crocoddyl.ShootingProblem(pb["x0"], self.running, self.terminal)
        self.problem.nthreads = 1
        self.solver = crocoddyl.SolverFDDP(self.problem)
        self.us0 = [np.zeros(nu)] * N
        self.xs0 = list(self.problem.rollout(self.us0))
        # the constant the LQR form drops: Σ x_refᵀ Q x_ref (terminal: Q_f)
        self.offset = float(
            np.einsum("ij,jk,ik->", X_ref[:-1], Q, X_ref[:-1]) + X_ref[-1] @ Qf @ X_ref[-1]
        )

    def solve(self) -> tuple[float, int, bool]:
        t0 = time.perf_counter()
        ok = self.solver.solve(self.xs0, self.us0, 100, True)
        return time.perf_counter() - t0, int(self.solver.iter), bool(ok)

    def convert_only(self) -> float:
        """`solve` with maxiter 0: the Python → C++ conversion of the start and
        `setCandidate`, which `solve`'s time includes."""
        t0 = time.perf_counter()
        self.solver.solve(self.xs0, self.us0, 0, True)
        return time.perf_counter() - t0

    def solution(self) -> tuple[np.ndarray, np.ndarray, float]:
        return (
            np.array(self.solver.us),
            np.array(self.solver.xs),
            float(self.solver.cost) + self.offset,
        )


def ddp_nonlinear(pb: dict, repeats: int) -> dict:
    """The DDP on the nonlinear WIPM of the same problem (no peer: for scale)."""
    dyn = ddp.Dynamics.wipm(pb["params"], True, pb["dt"])
    ws = ddp.DdpWorkspace(pb["N"], 8, 2)
    U0 = np.zeros((pb["N"], 2))
    args = (dyn, pb["x0"], U0, pb["X_ref"], pb["Q"], pb["R"], pb["Qf"])
    ddp.solve_ddp(*args, workspace=ws)  # numba's cache load / JIT out of the timing
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = ddp.solve_ddp(*args, workspace=ws)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * float(np.median(times))
    return {
        "ddp_nonlinear_ms": ms,
        "ddp_nonlinear_iterations": result.iterations,
        "ddp_nonlinear_ms_per_iteration": ms / max(result.iterations, 1),
        "ddp_nonlinear_status": result.status,
    }


def compare(ctrl, goal, repeats: int = 200, crocoddyl=None) -> dict:
    """Both solvers on the MPC's problem from a controller's initial state (`mpc_problem`)."""
    return compare_problem(mpc_problem(ctrl, goal), repeats, crocoddyl)


def compare_problem(pb: dict, repeats: int = 200, crocoddyl=None) -> dict:
    """The figures of the module docstring on one LQ problem (`lq_problem`); Crocoddyl's
    module or None: imported when installed."""
    if crocoddyl is None:
        crocoddyl = crocoddyl_or_none()
    U_star, X_star = condensed_optimum(pb)
    cost_star = ddp_cost(pb, X_star, U_star)
    mine = DdpLinear(pb)
    mine.solve()  # numba's cache load / JIT out of the timing
    peer = CrocoddylLqr(crocoddyl, pb) if crocoddyl is not None else None
    if peer is not None:
        peer.solve()
    t_ddp, t_kernel, t_croc, t_conv = [], [], [], []
    ddp_iters, croc_iters, croc_ok = set(), set(), True
    for r in range(repeats):
        for who in ("ddp", "croc") if r % 2 == 0 else ("croc", "ddp"):
            if who == "ddp":
                dt, result = mine.solve()
                t_ddp.append(dt)
                ddp_iters.add(result.iterations)
                t_kernel.append(mine.kernel())
            elif peer is not None:
                dt, it, ok = peer.solve()
                t_croc.append(dt)
                croc_iters.add(it)
                croc_ok &= ok
                t_conv.append(peer.convert_only())
    _, result = mine.solve()
    ms = 1e3 * float(np.median(t_ddp))
    out = {
        "N": pb["N"],
        "nx": 8,
        "nu": 2,
        "repeats": repeats,
        "missing": [] if peer is not None else ["crocoddyl"],
        "ddp_ms": ms,
        "ddp_kernel_ms": 1e3 * float(np.median(t_kernel)),
        "ddp_iterations": _one(ddp_iters),
        "ddp_status": result.status,
        "ddp_ms_per_iteration": ms / max(result.iterations, 1),
        "ddp_kernel_ms_per_iteration": 1e3 * float(np.median(t_kernel)) / max(result.iterations, 1),
        "ddp_u_max_abs_diff_to_optimum": float(np.max(np.abs(result.U - U_star))),
        "ddp_cost_rel_diff_to_optimum": abs(result.cost - cost_star) / cost_star,
    }
    if peer is not None:
        peer.solve()  # (the last call was `convert_only`)
        U_c, X_c, cost_c = peer.solution()
        c_ms = 1e3 * float(np.median(t_croc))
        it = _one(croc_iters)
        out.update(
            {
                "crocoddyl_version": crocoddyl.__version__,
                "crocoddyl_ms": c_ms,
                "crocoddyl_iterations": it,
                "crocoddyl_converged": croc_ok,
                "crocoddyl_ms_per_iteration": c_ms / max(it, 1),
                # less the conversion of the start (`convert_only`): the C++ solve alone
                "crocoddyl_core_ms_per_iteration": (c_ms - 1e3 * float(np.median(t_conv)))
                / max(it, 1),
                "crocoddyl_u_max_abs_diff_to_optimum": float(np.max(np.abs(U_c - U_star))),
                "crocoddyl_cost_rel_diff_to_optimum": abs(cost_c - cost_star) / cost_star,
                "ddp_vs_crocoddyl_u_max_abs_diff": float(np.max(np.abs(result.U - U_c))),
                # per iteration, the peer's time over ours: >= 1 is the target
                "ddp_speedup_vs_crocoddyl_per_iteration": (c_ms / max(it, 1))
                / out["ddp_ms_per_iteration"],
                "ddp_speedup_vs_crocoddyl": c_ms / ms,
                # the compiled parts alone: the DDP's kernel, Crocoddyl's C++ solve
                "ddp_kernel_speedup_vs_crocoddyl_core_per_iteration": (
                    (c_ms - 1e3 * float(np.median(t_conv))) / max(it, 1)
                )
                / out["ddp_kernel_ms_per_iteration"],
            }
        )
    out.update(ddp_nonlinear(pb, max(repeats // 10, 3)))
    return out


def _one(values: set) -> int:
    """The iteration count (the same every repeat; the largest if not)."""
    return int(max(values))


def main(argv: list[str] | None = None) -> int:
    from bench.harness import _krang_controller

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args(argv)
    load0 = os.getloadavg()[0]
    ctrl, goal = _krang_controller()
    out = compare(ctrl, goal, args.repeats)
    out["load_avg_1m"] = [load0, os.getloadavg()[0]]
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for key, value in out.items():
            print(f"{key:44s} {value:.4g}" if isinstance(value, float) else f"{key:44s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
