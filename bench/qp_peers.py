"""The low-level QP (eq 8, 16) against the QP solvers made for small dense problems.

`python -m bench.qp_peers [--json] [--passes N]`; `wheelie bench` reports the same figures under
`qp_peers` (docs/performance.md).

Problems: every 10th tick of a 3 s closed-loop run of Krang `cup-tray-fast` (n = 18: 18 torque
rows, 18 acceleration bounds; a limit binds in ~1/5 of them) and of wip7 `goal` (n = 6; ~1/8),
recorded as the controller built them (`loop_bench.run_loop(record_qp_every=10)`).

Solvers, each through its Python package, each keeping its own state between problems:
- `controller`: the controller's own path, `WeightedTaskQp.solve` (the compiled fast path:
  Cholesky of the cost's minimizer, checked against every bound; PIQP warm, `update` + `solve`
  with `controllers.qp.PIQP_SETTINGS`, only when a limit binds). It also computes Γ and the
  torques, which the peers do not.
- `piqp_warm` / `piqp_cold`: PIQP with the same settings on every problem, one solver updated
  per problem / a new solver set up per problem; `piqp_warm_gap`: `piqp_warm` stopping on an
  absolute duality gap (PIQP_GAP_SETTINGS; PIQP's default gap test is relative, 1e-9 × |cost|,
  and the cost is ~-3e4 on Krang: that is where the production optima's error comes from).
- `daqp_warm` / `daqp_cold`: DAQP (dual active set): one `daqp.Model` updated per problem (the
  previous active set is its warm start) / `daqp.solve` per problem.
- `proxqp_warm` / `proxqp_cold`: ProxQP (proxsuite, dense backend, box constraints): `update`
  with WARM_START_WITH_PREVIOUS_RESULT / `init` per problem. eps_abs 1e-9.
- `osqp_warm` / `osqp_cold`: OSQP (ADMM, sparse CSC of the dense matrices, fixed pattern so
  that `update(Px, Ax)` applies) with solution polishing, eps_abs 1e-9: `update` + warm start /
  `setup` per problem.
- `fastpath_daqp`: what switching would take: the controller's `WeightedTaskQp.solve` with
  its PIQP call (`_piqp`) replaced by a warm `daqp.Model` (same interface: status, iterations,
  x). A bench-only variant; production keeps PIQP.

Timing: passes over the problems in blocks of 10 consecutive problems, each solver's turn on a
block in an order rotated every block (`_timed_passes`), each call timed with `perf_counter`
(its Python-side conversions included: what a tick would pay). Figures per solver: p50/p99 µs
over all problems and over those where a limit binds (`constrained_*`), max |x - x*| over all
problems against the exact optimum x* (`qp_bench.reference_solutions`: the KKT system of the
active set solved and verified; `reference_check_max_abs`: DAQP against it), failures. The
verdict: the controller's p50 against the fastest peer whose optimum matches (max diff <= 1e-6,
no failure), over all problems and over the constrained ones (`*speedup_vs_fastest_peer`).
A peer package that is not installed is listed in `missing` (the extra `peers`:
`pip install -e '.[peers]'`); the others run.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import piqp

from bench import loop_bench
from bench.qp_bench import piqp_solver, problem_of, reference_solutions
from controllers.qp import PIQP_SETTINGS, QpProblem, WeightedTaskQp

# the QPs' runs (robot, scenario): a limit binds in some of their ticks
RECORDINGS = (("krang", "cup-tray-fast"), ("wip7", "goal"))
RECORD_S, RECORD_EVERY = 3.0, 10
PEER_PACKAGES = {"daqp": "daqp", "proxqp": "proxsuite", "osqp": "osqp"}  # peer → module
PEER_EPS_ABS = 1e-9  # ProxQP, OSQP: their optima within ~1e-7 of the reference here
MATCH_TOL = 1e-6  # "at equal optimum": max |x - x_ref|
# `piqp_warm_gap`: the controller's settings with PIQP's duality-gap test made absolute
PIQP_GAP_SETTINGS = {**PIQP_SETTINGS, "eps_duality_gap_abs": 1e-7, "eps_duality_gap_rel": 0.0}


def available_peers() -> tuple[dict, list[str]]:
    """({peer: module} importable, [peer (pip name) missing])."""
    found, missing = {}, []
    for peer, module in PEER_PACKAGES.items():
        try:
            found[peer] = importlib.import_module(module)
        except ImportError:
            missing.append(f"{peer} ({module})")
    return found, missing


@dataclass
class Solver:
    name: str
    solve: Callable[[dict], np.ndarray]  # a record → x (NaN where it failed)


def constrained(rec: dict) -> bool:
    """A limit binds: the cost's minimizer leaves some bound (the fast path hands it to PIQP)."""
    x = np.linalg.solve(rec["H"], -rec["c"])
    g = rec["G"] @ x
    inside = (
        np.all(g >= rec["g_lo"])
        and np.all(g <= rec["g_hi"])
        and np.all(x >= rec["x_lo"])
        and np.all(x <= rec["x_hi"])
    )
    return not inside


def _nan(n: int) -> np.ndarray:
    return np.full(n, np.nan)


# --- the controller and PIQP -------------------------------------------------------------------
def controller_solver(qp: WeightedTaskQp, name: str = "controller") -> Solver:
    qp.solver = None  # its PIQP is set up on the first problem that needs it, as in a run

    def solve(rec):
        sol = qp.solve(rec["problem"])
        return _nan(len(sol.qdd)) if sol.fallback else sol.qdd

    return Solver(name, solve)


def _piqp_x(s: piqp.DenseSolver, n: int) -> np.ndarray:
    ok = s.solve() == piqp.PIQP_SOLVED
    return np.array(s.result.x) if ok else _nan(n)


def piqp_warm(name: str = "piqp_warm", settings: dict = PIQP_SETTINGS) -> Solver:
    state: list = []

    def solve(rec):
        if not state:
            state.append(piqp_solver(rec, settings))
        else:
            state[0].update(
                P=np.asfortranarray(rec["H"]),
                c=rec["c"],
                G=np.asfortranarray(rec["G"]),
                h_l=rec["g_lo"],
                h_u=rec["g_hi"],
                x_l=rec["x_lo"],
                x_u=rec["x_hi"],
            )
        return _piqp_x(state[0], len(rec["c"]))

    return Solver(name, solve)


def piqp_cold() -> Solver:
    return Solver("piqp_cold", lambda rec: _piqp_x(piqp_solver(rec, PIQP_SETTINGS), len(rec["c"])))


# --- DAQP ----------------------------------------------------------------------------------
def _daqp_bounds(rec: dict) -> tuple[np.ndarray, np.ndarray]:
    """DAQP's bounds: the first n are simple bounds on x, then the rows of A = G."""
    return np.concatenate((rec["x_hi"], rec["g_hi"])), np.concatenate((rec["x_lo"], rec["g_lo"]))


def daqp_warm(daqp) -> Solver:
    state: list = []

    def solve(rec):
        hi, lo = _daqp_bounds(rec)
        if not state:
            state.append(daqp.Model())
            state[0].setup(rec["H"], rec["c"], rec["G"], hi, lo)
        else:
            state[0].update(H=rec["H"], f=rec["c"], A=rec["G"], bupper=hi, blower=lo)
        x, _, flag, _ = state[0].solve()
        return np.asarray(x) if flag > 0 else _nan(len(rec["c"]))

    return Solver("daqp_warm", solve)


def daqp_cold(daqp) -> Solver:
    def solve(rec):
        hi, lo = _daqp_bounds(rec)
        x, _, flag, _ = daqp.solve(rec["H"], rec["c"], rec["G"], hi, lo)
        return np.asarray(x) if flag > 0 else _nan(len(rec["c"]))

    return Solver("daqp_cold", solve)


def daqp_as_piqp(daqp) -> Callable[[QpProblem], tuple[str, int, np.ndarray]]:
    """`WeightedTaskQp._piqp`'s interface on a warm DAQP model: (status, iterations, x)."""
    state: list = []

    def solve(pb: QpProblem):
        hi, lo = np.concatenate((pb.x_hi, pb.g_hi)), np.concatenate((pb.x_lo, pb.g_lo))
        if not state:
            state.append(daqp.Model())
            state[0].setup(pb.H, pb.c, pb.G, hi, lo)
        else:
            state[0].update(H=pb.H, f=pb.c, A=pb.G, bupper=hi, blower=lo)
        x, _, flag, info = state[0].solve()
        return ("solved" if flag > 0 else f"daqp {flag}"), int(info["iterations"]), np.asarray(x)

    return solve


def fastpath_daqp(qp: WeightedTaskQp, daqp) -> Solver:
    """The controller's path with DAQP where it calls PIQP (on its own `WeightedTaskQp`)."""
    variant = WeightedTaskQp(qp.wip, qp.joint_lo.copy(), qp.joint_hi.copy())
    variant._piqp = daqp_as_piqp(daqp)  # the one call a switch would replace
    return controller_solver(variant, "fastpath_daqp")


# --- ProxQP --------------------------------------------------------------------------------
def _proxqp_new(proxsuite, rec: dict, warm: bool):
    n = len(rec["c"])
    qp = proxsuite.proxqp.dense.QP(n, 0, len(rec["g_lo"]), True)
    qp.settings.eps_abs, qp.settings.eps_rel = PEER_EPS_ABS, 0.0
    qp.settings.verbose = False
    if warm:
        qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
    qp.init(
        rec["H"],
        rec["c"],
        None,
        None,
        rec["G"],
        rec["g_lo"],
        rec["g_hi"],
        rec["x_lo"],
        rec["x_hi"],
    )
    return qp


def _proxqp_x(proxsuite, qp, n: int) -> np.ndarray:
    qp.solve()
    ok = qp.results.info.status == proxsuite.proxqp.PROXQP_SOLVED
    return np.array(qp.results.x) if ok else _nan(n)


def proxqp_warm(proxsuite) -> Solver:
    state: list = []

    def solve(rec):
        if not state:
            state.append(_proxqp_new(proxsuite, rec, True))
        else:
            state[0].update(
                rec["H"],
                rec["c"],
                None,
                None,
                rec["G"],
                rec["g_lo"],
                rec["g_hi"],
                rec["x_lo"],
                rec["x_hi"],
            )
        return _proxqp_x(proxsuite, state[0], len(rec["c"]))

    return Solver("proxqp_warm", solve)


def proxqp_cold(proxsuite) -> Solver:
    return Solver(
        "proxqp_cold",
        lambda rec: _proxqp_x(proxsuite, _proxqp_new(proxsuite, rec, False), len(rec["c"])),
    )


# --- OSQP ----------------------------------------------------------------------------------
class _OsqpLayout:
    """Fixed CSC patterns: P's dense upper triangle, A = [G; I] (the bounds as rows), so that
    `update(Px=..., Ax=...)` applies to every problem; entries taken by fancy indexing."""

    def __init__(self, n: int, m: int):
        import scipy.sparse as sp

        rows, cols = np.triu_indices(n)
        order = np.lexsort((rows, cols))  # column-major: CSC's order
        self.p_rows, self.p_cols = rows[order], cols[order]
        self.p_indptr = np.concatenate(([0], np.cumsum(np.bincount(self.p_cols, minlength=n))))
        # A column j: G[0:m, j] then the identity's row m + j
        a_rows = np.concatenate([np.r_[np.arange(m), m + j] for j in range(n)])
        self.a_indptr = np.arange(0, (m + 1) * n + 1, m + 1)
        self.a_indices = a_rows
        self.g_flat = np.concatenate([np.arange(m) * n + j for j in range(n)])  # G.ravel() index
        self.a_identity = np.arange(m, (m + 1) * n, m + 1)  # the 1s' places in A's data
        self.n, self.m, self.sp = n, m, sp

    def p_data(self, H: np.ndarray) -> np.ndarray:
        return H[self.p_rows, self.p_cols]

    def a_data(self, G: np.ndarray) -> np.ndarray:
        data = np.ones((self.m + 1) * self.n)
        mask = np.ones(len(data), dtype=bool)
        mask[self.a_identity] = False
        data[mask] = G.ravel()[self.g_flat]
        return data

    def matrices(self, rec: dict):
        n, m, sp = self.n, self.m, self.sp
        P = sp.csc_matrix((self.p_data(rec["H"]), self.p_rows, self.p_indptr), shape=(n, n))
        A = sp.csc_matrix((self.a_data(rec["G"]), self.a_indices, self.a_indptr), shape=(m + n, n))
        return P, A


def _osqp_bounds(rec: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate((rec["g_lo"], rec["x_lo"])), np.concatenate((rec["g_hi"], rec["x_hi"]))


def _osqp_new(osqp, layout: _OsqpLayout, rec: dict, warm: bool):
    s = osqp.OSQP()
    P, A = layout.matrices(rec)
    lo, hi = _osqp_bounds(rec)
    s.setup(
        P,
        rec["c"],
        A,
        lo,
        hi,
        verbose=False,
        eps_abs=PEER_EPS_ABS,
        eps_rel=0.0,
        polishing=True,
        max_iter=20000,
        warm_starting=warm,
    )
    return s


def _osqp_x(s, n: int) -> np.ndarray:
    res = s.solve(raise_error=False)  # a failure is counted, not raised
    return np.array(res.x) if res.info.status_val == 1 else _nan(n)  # 1: solved


def osqp_warm(osqp, n: int, m: int) -> Solver:
    layout = _OsqpLayout(n, m)
    state: list = []

    def solve(rec):
        if not state:
            state.append(_osqp_new(osqp, layout, rec, True))
        else:
            lo, hi = _osqp_bounds(rec)
            state[0].update(
                Px=layout.p_data(rec["H"]), Ax=layout.a_data(rec["G"]), q=rec["c"], l=lo, u=hi
            )
        return _osqp_x(state[0], n)

    return Solver("osqp_warm", solve)


def osqp_cold(osqp, n: int, m: int) -> Solver:
    layout = _OsqpLayout(n, m)
    return Solver("osqp_cold", lambda rec: _osqp_x(_osqp_new(osqp, layout, rec, False), n))


# --- the comparison ------------------------------------------------------------------------
def solvers_for(qp: WeightedTaskQp, n: int, m: int, peers: dict) -> list[Solver]:
    out = [controller_solver(qp), piqp_warm(), piqp_cold()]
    out.append(piqp_warm("piqp_warm_gap", PIQP_GAP_SETTINGS))
    if "daqp" in peers:
        out += [daqp_warm(peers["daqp"]), daqp_cold(peers["daqp"])]
        out.append(fastpath_daqp(qp, peers["daqp"]))
    if "proxqp" in peers:
        out += [proxqp_warm(peers["proxqp"]), proxqp_cold(peers["proxqp"])]
    if "osqp" in peers:
        out += [osqp_warm(peers["osqp"], n, m), osqp_cold(peers["osqp"], n, m)]
    return out


def compare(qp: WeightedTaskQp, records: list[dict], passes: int = 3, peers=None) -> dict:
    """Every solver on every problem, `passes` times, interleaved; the figures of each."""
    if peers is None:
        peers, missing = available_peers()
    else:
        missing = [f"{p} ({m})" for p, m in PEER_PACKAGES.items() if p not in peers]
    recs = [{**rec, "problem": problem_of(rec)} for rec in records]
    n, m = len(recs[0]["c"]), len(recs[0]["g_lo"])
    solvers = solvers_for(qp, n, m, peers)
    ref_stats: dict = {}
    x_ref = reference_solutions(records, ref_stats)
    bound = np.array([constrained(rec) for rec in recs])
    us = {s.name: np.empty((passes, len(recs))) for s in solvers}
    xs = {s.name: np.empty((passes, len(recs), n)) for s in solvers}
    with _quiet_stdout():  # OSQP's C code prints about its polishing whatever `verbose` says
        _timed_passes(solvers, recs, passes, us, xs)
    out: dict = {
        "problems": len(recs),
        "n": n,
        "constraint_rows": m,
        "constrained": int(bound.sum()),
        "passes": passes,
        "missing": missing,
        **ref_stats,
        "solvers": {},
    }
    for name in us:
        err = np.abs(xs[name] - x_ref[None]).max(axis=2)  # (passes, problems)
        failed = ~np.isfinite(err)
        out["solvers"][name] = {
            "us_p50": float(np.percentile(us[name], 50)),
            "us_p99": float(np.percentile(us[name], 99)),
            "constrained_us_p50": _pct(us[name][:, bound], 50),
            "constrained_us_p99": _pct(us[name][:, bound], 99),
            "max_abs_diff": float(np.max(err[~failed])) if (~failed).any() else None,
            "failures": int(failed.sum()),
        }
    if "daqp" in peers:
        exact = np.array([daqp_cold(peers["daqp"]).solve(rec) for rec in recs])
        out["reference_check_max_abs"] = float(np.nanmax(np.abs(exact - x_ref)))
    out["controller_max_abs_diff"] = out["solvers"]["controller"]["max_abs_diff"]
    out.update(_verdict(out["solvers"]))
    return out


BLOCK = 10  # problems a solver solves in a row before the next solver's turn


def _timed_passes(solvers: list[Solver], recs: list[dict], passes: int, us: dict, xs: dict):
    """Each solver on each problem, `passes` times: blocks of BLOCK consecutive problems, every
    solver's turn on a block in an order rotated every block (the host's drifts, seconds long,
    fall on all alike; one problem each in turn would have each solver run on caches the others
    evicted: OSQP's cold setups slowed the controller's next call ×2-3)."""
    k = len(solvers)
    for p in range(passes):
        for b, start in enumerate(range(0, len(recs), BLOCK)):
            shift = (b + p) % k
            for s in solvers[shift:] + solvers[:shift]:
                for i in range(start, min(start + BLOCK, len(recs))):
                    t0 = time.perf_counter()
                    x = s.solve(recs[i])
                    us[s.name][p, i] = 1e6 * (time.perf_counter() - t0)
                    xs[s.name][p, i] = x


@contextlib.contextmanager
def _quiet_stdout():
    """Standard output to /dev/null for the block, Python's `sys.stdout` (OSQP's binding
    prints through it) and file descriptor 1 (C's printf; C's stdio buffers flushed before it
    ends, else what they hold reaches the restored descriptor)."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
            os.dup2(null.fileno(), 1)
            yield
    finally:
        libc.fflush(None)
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _pct(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def _verdict(solvers: dict) -> dict:
    """The controller against the fastest peer whose optimum matches (<= MATCH_TOL, no
    failure), by p50, over all problems and over the constrained ones. Peers: every solver
    but the controller and the bench-only `fastpath_daqp`."""
    out = {}
    for key, label in (("us_p50", ""), ("constrained_us_p50", "constrained_")):
        peers = {
            name: f[key]
            for name, f in solvers.items()
            if name not in ("controller", "fastpath_daqp")
            and f[key] is not None
            and f["failures"] == 0
            and f["max_abs_diff"] is not None
            and f["max_abs_diff"] <= MATCH_TOL
        }
        mine = solvers["controller"][key]
        if not peers or mine is None:
            out[f"{label}fastest_peer"], out[f"{label}speedup_vs_fastest_peer"] = None, None
            continue
        best = min(peers, key=peers.get)
        out[f"{label}fastest_peer"] = best
        out[f"{label}speedup_vs_fastest_peer"] = peers[best] / mine
    return out


FIELDS = ("H", "c", "G", "g_lo", "g_hi", "x_lo", "x_hi")


def save_records(path, records: list[dict]) -> None:
    """Recorded QPs to one .npz (the unit test's fixture, tests/bench/data/)."""
    arrays = {f"{i}_{k}": rec[k] for i, rec in enumerate(records) for k in FIELDS}
    np.savez_compressed(path, **arrays)


def load_records(path) -> list[dict]:
    with np.load(path) as data:
        count = len(data.files) // len(FIELDS)
        return [{k: data[f"{i}_{k}"] for k in FIELDS} for i in range(count)]


def record(robot: str, scenario: str, duration_s: float = RECORD_S, every: int = RECORD_EVERY):
    """(the run's QP object, its recorded problems)."""
    run = loop_bench.run_loop(robot, scenario, duration_s, record_qp_every=every)
    return run.rig.controller.qp, run.qp_problems


def run(passes: int = 3, record_s: float = RECORD_S, peers=None) -> dict:
    out = {}
    for robot, scenario in RECORDINGS:
        qp, records = record(robot, scenario, record_s)
        out[robot] = {"scenario": scenario, **compare(qp, records, passes, peers)}
    return out


def table(results: dict) -> str:
    rows = []
    for robot, r in results.items():
        rows.append(
            f"{robot} {r['scenario']}: {r['problems']} QPs (n = {r['n']}, {r['constraint_rows']}"
            f" rows), a limit binds in {r['constrained']}; {r['passes']} passes"
        )
        if r["missing"]:
            rows.append(f"  missing peers (pip install -e '.[peers]'): {', '.join(r['missing'])}")
        rows.append(
            f"  {'solver':14s} {'p50 µs':>8s} {'p99 µs':>8s} {'bound p50':>10s} "
            f"{'bound p99':>10s} {'max |x-x*|':>11s} fail"
        )
        for name, f in r["solvers"].items():
            rows.append(
                f"  {name:14s} {f['us_p50']:8.1f} {f['us_p99']:8.1f} "
                f"{_f(f['constrained_us_p50']):>10s} {_f(f['constrained_us_p99']):>10s} "
                f"{_e(f['max_abs_diff']):>11s} {f['failures']:4d}"
            )
        rows.append(
            f"  exact optima: {r['problems'] - r['reference_unverified']} of {r['problems']}"
            f" verified; DAQP within {_e(r.get('reference_check_max_abs'))} of them"
        )
        rows.append(
            f"  controller vs fastest matching peer: all {_f(r['speedup_vs_fastest_peer'], 2)}x"
            f" ({r['fastest_peer']}), limits binding "
            f"{_f(r['constrained_speedup_vs_fastest_peer'], 2)}x "
            f"({r['constrained_fastest_peer']})"
        )
    return "\n".join(rows)


def _f(v, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _e(v) -> str:
    return "-" if v is None else f"{v:.1e}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--passes", type=int, default=3)
    args = parser.parse_args(argv)
    load0 = os.getloadavg()[0]
    results = run(args.passes)
    results["load_avg_1m"] = [load0, os.getloadavg()[0]]
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(table({k: v for k, v in results.items() if k != "load_avg_1m"}))
        print(f"load average (1 min): {load0:.2f} → {results['load_avg_1m'][1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
