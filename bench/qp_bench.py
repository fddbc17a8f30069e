"""The low-level QP (eq 8, 16) on PIQP vs scipy's SLSQP, on QPs recorded from a closed-loop run.

PIQP runs through the controller's own code path (`WeightedTaskQp._piqp`: one solver kept
between problems, `update` then `solve`, `controllers.qp.PIQP_SETTINGS`). SLSQP is the
algorithm the paper's authors used (through NLopt), warm-started from its previous optimum as
they did; its tolerance is tightened (ftol 1e-12) so that both optima can be compared at 1e-6,
and its cost is taken relative to the warm start (`_centered_cost`) so that ftol is not below
the cost's rounding. Each problem's exact optimum (`reference_solutions`: a 1e-12 PIQP solve,
then the KKT system of its active set solved and verified) says which optimum the difference
comes from (SLSQP's). bench/qp_peers.py compares the same path with DAQP, ProxQP and OSQP.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import piqp
from scipy.optimize import minimize

from controllers.qp import QpProblem, WeightedTaskQp

SLSQP_FTOL = 1e-12
SLSQP_FTOL_LOOSE = 1e-6  # a tolerance of the authors' order (NLopt xtol_rel 1e-3): timing only


# PIQP also stops on its duality gap, relative by default (1e-9 × |cost| ~3e4 here): absolute
REFERENCE_PIQP_SETTINGS = {
    "eps_abs": 1e-12,
    "eps_rel": 1e-13,
    "eps_duality_gap_abs": 1e-12,
    "eps_duality_gap_rel": 0.0,
    "max_iter": 500,
}


def piqp_solver(rec: dict, settings: dict) -> piqp.DenseSolver:
    """A dense PIQP solver with these settings, set up on a recorded QP."""
    s = piqp.DenseSolver()
    for key, value in settings.items():
        setattr(s.settings, key, value)
    s.setup(
        np.asfortranarray(rec["H"]),
        rec["c"],
        None,
        None,
        np.asfortranarray(rec["G"]),
        rec["g_lo"],
        rec["g_hi"],
        rec["x_lo"],
        rec["x_hi"],
    )
    return s


def problem_of(rec: dict) -> QpProblem:
    """A recorded QP as the controller's `QpProblem` (p = 0, τ0 = 0: Γ = G q̈)."""
    return QpProblem(
        rec["H"],
        rec["c"],
        rec["G"],
        rec["g_lo"],
        rec["g_hi"],
        rec["x_lo"],
        rec["x_hi"],
        np.zeros(len(rec["g_lo"])),
        0.0,
        [],
    )


def piqp_solutions(qp: WeightedTaskQp, records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(x per problem, µs per update+solve) through the controller's PIQP path."""
    qp.solver = None
    xs, us = [], []
    for rec in records:
        pb = problem_of(rec)
        t0 = time.perf_counter()
        status, _, x = qp._piqp(pb)
        us.append(1e6 * (time.perf_counter() - t0))
        xs.append(x if status == "solved" else np.full(len(x), np.nan))
    return np.array(xs), np.array(us)


def slsqp_solutions(records: list[dict], ftol: float = SLSQP_FTOL) -> tuple[np.ndarray, np.ndarray]:
    """(x per problem, µs per solve) with SLSQP, analytic gradients, warm-started."""
    xs, us = [], []
    x_prev = np.zeros(len(records[0]["c"]))
    for rec in records:
        H, c, G = rec["H"], rec["c"], rec["G"]
        lo, hi = rec["g_lo"], rec["g_hi"]
        cons = [
            {"type": "ineq", "fun": lambda x, G=G, lo=lo: G @ x - lo, "jac": lambda x, G=G: G},
            {"type": "ineq", "fun": lambda x, G=G, hi=hi: hi - G @ x, "jac": lambda x, G=G: -G},
        ]
        x0 = np.clip(x_prev, rec["x_lo"], rec["x_hi"])
        g0 = H @ x0 + c
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(
                lambda x, H=H, g0=g0, x0=x0: _centered_cost(H, g0, x - x0),
                x0,
                jac=lambda x, H=H, c=c: H @ x + c,
                method="SLSQP",
                bounds=list(zip(rec["x_lo"], rec["x_hi"], strict=True)),
                constraints=cons,
                options={"ftol": ftol, "maxiter": 500},
            )
        us.append(1e6 * (time.perf_counter() - t0))
        xs.append(res.x)
        x_prev = res.x
    return np.array(xs), np.array(us)


def _centered_cost(H: np.ndarray, g0: np.ndarray, dx: np.ndarray) -> float:
    """The QP's cost minus its value at the warm start x0 (dx = x - x0, g0 = H x0 + c): the
    same minimizer, but evaluated without cancellation. SLSQP stops on |Δf| < ftol; the plain
    ½xᵀHx + cᵀx is ~-2e3 here, whose rounding (~5e-13) is as large as ftol, so the test
    compared noise (optima up to 1.1e-6 off instead of 7e-7, same iterations and time)."""
    return 0.5 * dx @ H @ dx + g0 @ dx


def reference_solutions(
    records: list[dict], stats: dict | None = None, candidates: list | None = None
) -> np.ndarray:
    """Each optimum to rounding: a fresh PIQP at eps_abs 1e-12, then the KKT system of the
    constraints active there solved exactly and verified (`kkt_polish`). An interior point's
    1e-12 is on its scaled residuals: on these problems its x was up to 4e-5 from the exact
    optimum (an active bound left at a slack of 4e-7, an unconstrained minimizer missed with a
    cost 2e-9 higher). Where that active set does not verify, each of `candidates` (other
    solvers' x per problem) is tried. `stats["reference_unverified"]`: the problems none
    verified (the PIQP solve stands there)."""
    xs, unverified = [], 0
    for i, rec in enumerate(records):
        solver = piqp_solver(rec, REFERENCE_PIQP_SETTINGS)
        solver.solve()
        r = solver.result
        x = np.array(r.x)
        duals = (np.array(r.z_bl), np.array(r.z_bu), np.array(r.z_l), np.array(r.z_u))
        exact = kkt_polish(rec, x, duals)
        for other in candidates or []:
            if exact is None and np.all(np.isfinite(other[i])):
                exact = kkt_polish(rec, other[i])
        unverified += exact is None
        xs.append(x if exact is None else exact)
    if stats is not None:
        stats["reference_unverified"] = unverified
    return np.array(xs)


ACTIVE_SLACK = 1e-8  # a constraint within this slack (relative to its bound) is active
KKT_TOL = 1e-9  # feasibility and multiplier-sign tolerance of a polished optimum (relative)


def kkt_polish(rec: dict, x: np.ndarray, duals: tuple | None = None) -> np.ndarray | None:
    """The exact minimizer on the constraints active at x: [H Aᵀ; A 0][x; λ] = [-c; b] with
    A, b the active rows (bounds of x, rows of G) at their bound. Active: a slack within
    ACTIVE_SLACK, or (`duals` = PIQP's z_bl, z_bu, z_l, z_u) a multiplier above the slack
    (an interior point leaves z·s ~1e-7 > 0 on both sides: the larger of the two says which).
    None unless the result is feasible and every multiplier has an optimum's sign: then it is
    the QP's optimum (strictly convex: the only one) to rounding, whoever found the set."""
    H, c, G = rec["H"], rec["c"], rec["G"]
    n = len(c)
    rows, rhs, sign = [], [], []
    z_lo_x, z_hi_x, z_lo_g, z_hi_g = duals if duals is not None else (None,) * 4
    g = G @ x
    for a, value, lo, hi, z_lo, z_hi in (
        (np.eye(n), x, rec["x_lo"], rec["x_hi"], z_lo_x, z_hi_x),
        (G, g, rec["g_lo"], rec["g_hi"], z_lo_g, z_hi_g),
    ):
        for i in range(len(value)):
            for bound, s, z in ((lo[i], -1.0, z_lo), (hi[i], 1.0, z_hi)):
                slack = abs(value[i] - bound)
                if slack <= ACTIVE_SLACK * (1.0 + abs(bound)) or (z is not None and z[i] > slack):
                    rows.append(a[i])
                    rhs.append(bound)
                    sign.append(s)
    k = len(rows)
    A = np.array(rows).reshape(k, n)
    K = np.block([[H, A.T], [A, np.zeros((k, k))]])
    try:
        sol = np.linalg.solve(K, np.concatenate([-c, rhs]))
    except np.linalg.LinAlgError:
        return None
    x_new, lam = sol[:n], sol[n:]
    # H x + c = -Aᵀλ: an upper bound's λ >= 0, a lower bound's <= 0
    scale = 1.0 + float(np.max(np.abs(H @ x_new + c), initial=0.0))
    if not np.all(np.isfinite(sol)) or np.any(np.asarray(sign) * lam < -KKT_TOL * scale):
        return None
    g_new = G @ x_new
    for value, lo, hi in ((x_new, rec["x_lo"], rec["x_hi"]), (g_new, rec["g_lo"], rec["g_hi"])):
        if np.any(value < lo - KKT_TOL * (1.0 + np.abs(lo))) or np.any(
            value > hi + KKT_TOL * (1.0 + np.abs(hi))
        ):
            return None
    return x_new


def compare(qp: WeightedTaskQp, records: list[dict]) -> dict:
    x_piqp, us_piqp = piqp_solutions(qp, records)
    x_slsqp, us_slsqp = slsqp_solutions(records)
    x_ref = reference_solutions(records)
    x_loose, us_loose = slsqp_solutions(records, SLSQP_FTOL_LOOSE)
    p50_piqp = float(np.percentile(us_piqp, 50))
    p50_slsqp = float(np.percentile(us_slsqp, 50))
    return {
        "qp_us_p50": p50_piqp,
        "qp_us_p99": float(np.percentile(us_piqp, 99)),
        "qp_slsqp_us_p50": p50_slsqp,
        "qp_speedup_vs_slsqp": p50_slsqp / p50_piqp,
        "qp_max_abs_diff": float(np.nanmax(np.abs(x_piqp - x_slsqp))),
        "qp_piqp_vs_reference_max_abs": float(np.nanmax(np.abs(x_piqp - x_ref))),
        "qp_slsqp_vs_reference_max_abs": float(np.nanmax(np.abs(x_slsqp - x_ref))),
        "qp_slsqp_loose_us_p50": float(np.percentile(us_loose, 50)),
        "qp_speedup_vs_slsqp_loose": float(np.percentile(us_loose, 50)) / p50_piqp,
        "qp_slsqp_loose_max_abs_diff": float(np.nanmax(np.abs(x_piqp - x_loose))),
        "qp_problems": len(records),
        "qp_n": int(len(records[0]["c"])),
    }
