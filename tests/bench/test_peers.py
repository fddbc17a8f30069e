"""The benchmarks' peers (bench/qp_peers.py, bench/ocp_peers.py) solve the same problems as the
controller and agree with it: correctness of the comparison, never its timing.

The QPs are recorded ones (tests/bench/data/qp_<robot>.npz: Krang cup-tray-fast and wip7 goal,
limits binding in most of them; `bench.qp_peers.record` and `save_records` made them). A peer
whose package is not installed (the extra `peers`) is skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench import ocp_peers, qp_peers
from bench.qp_bench import problem_of, reference_solutions
from controllers import wipm
from server.runner import prepare_scenario

DATA = Path(__file__).parent / "data"
SCENARIOS = dict(qp_peers.RECORDINGS)
# max |x - x*| each reaches on these problems (x*: the verified exact optimum). The
# controller's PIQP stops on a duality gap relative to |cost| (~3e4 on Krang): its optima are
# ~1e-3 off where a limit binds (docs/performance.md); PIQP with an absolute gap test is not.
ACCURACY = {
    "daqp_warm": 1e-8,
    "daqp_cold": 1e-8,
    "fastpath_daqp": 1e-8,
    "proxqp_warm": 1e-6,
    "proxqp_cold": 1e-6,
    "piqp_warm_gap": 1e-6,
    "osqp_warm": 1e-3,
    "osqp_cold": 1e-3,
    "controller": 5e-3,
    "piqp_warm": 5e-3,
    "piqp_cold": 5e-3,
}


@pytest.fixture(scope="module", params=["krang", "wip7"])
def recorded(request):
    robot = request.param
    records = qp_peers.load_records(DATA / f"qp_{robot}.npz")
    qp = prepare_scenario(robot, SCENARIOS[robot]).controller.qp
    stats: dict = {}
    x_ref = reference_solutions(records, stats)
    assert stats["reference_unverified"] == 0  # every optimum's KKT conditions hold
    return robot, qp, records, x_ref


def _peers_or_skip(name: str) -> dict:
    module = qp_peers.PEER_PACKAGES[name]
    return {name: pytest.importorskip(module)}


def _solutions(solvers, records) -> dict[str, np.ndarray]:
    recs = [{**rec, "problem": problem_of(rec)} for rec in records]
    return {s.name: np.array([s.solve(rec) for rec in recs]) for s in solvers}


def test_fixture_has_binding_limits(recorded):
    _, _, records, _ = recorded
    assert sum(qp_peers.constrained(rec) for rec in records) >= 3


@pytest.mark.parametrize("peer", ["daqp", "proxqp", "osqp"])
def test_peer_optima_agree_with_the_controllers(recorded, peer):
    _, qp, records, x_ref = recorded
    peers = _peers_or_skip(peer)
    n, m = len(records[0]["c"]), len(records[0]["g_lo"])
    solvers = qp_peers.solvers_for(qp, n, m, peers)
    with qp_peers._quiet_stdout():
        xs = _solutions(solvers, records)
    assert set(xs) > {"controller", "piqp_warm", "piqp_cold", "piqp_warm_gap"}
    free = np.array([not qp_peers.constrained(rec) for rec in records])
    for name, x in xs.items():
        solved = np.all(np.isfinite(x), axis=1)
        # OSQP may stop "solved inaccurate" at its iteration limit (a failure in the bench's
        # figures); every other solver solves every problem
        assert solved.all() or (name.startswith("osqp") and solved.sum() >= len(x) // 2), name
        assert np.max(np.abs(x[solved] - x_ref[solved])) <= ACCURACY[name], name
        # where no limit binds, every optimum is the cost's minimizer
        both = solved & free
        assert np.max(np.abs(x[both] - x_ref[both]), initial=0.0) <= 1e-6, name


def test_exact_reference_matches_daqp(recorded):
    _, _, records, x_ref = recorded
    daqp = pytest.importorskip("daqp")
    exact = np.array([qp_peers.daqp_cold(daqp).solve(rec) for rec in records])
    np.testing.assert_allclose(exact, x_ref, rtol=0, atol=1e-9)


def test_missing_peers_are_reported_not_fatal(recorded):
    _, qp, records, _ = recorded
    out = qp_peers.compare(qp, records[:3], passes=1, peers={})
    assert sorted(out["missing"]) == ["daqp (daqp)", "osqp (osqp)", "proxqp (proxsuite)"]
    assert set(out["solvers"]) == {"controller", "piqp_warm", "piqp_cold", "piqp_warm_gap"}
    assert out["solvers"]["controller"]["failures"] == 0


def _lq_problem() -> dict:
    """The MPC's size and weights on a ramp of X0 (1 m in 1 s) from a leaning start."""
    params = wipm.WipmParams.krang_like()
    N = 100
    X_ref = np.zeros((N + 1, 8))
    X_ref[:, wipm.SP_X0] = np.linspace(0.0, 1.0, N + 1)
    X_ref[:, wipm.SP_X_DOT] = 1.0
    x0 = np.zeros(8)
    x0[wipm.SP_THETA] = 0.05
    return ocp_peers.lq_problem(params, X_ref, x0)


def test_ddp_reaches_the_lq_optimum():
    pb = _lq_problem()
    U_star, X_star = ocp_peers.condensed_optimum(pb)
    _, result = ocp_peers.DdpLinear(pb).solve()
    assert result.status == "converged"
    np.testing.assert_allclose(result.U, U_star, rtol=0, atol=1e-8)
    np.testing.assert_allclose(result.cost, ocp_peers.ddp_cost(pb, X_star, U_star), rtol=1e-10)


def test_crocoddyl_and_ddp_agree_on_the_mpc_problem():
    crocoddyl = pytest.importorskip("crocoddyl")
    pb = _lq_problem()
    U_star, X_star = ocp_peers.condensed_optimum(pb)
    peer = ocp_peers.CrocoddylLqr(crocoddyl, pb)
    _, iterations, converged = peer.solve()
    assert converged and iterations >= 1
    U_c, X_c, cost_c = peer.solution()
    np.testing.assert_allclose(U_c, U_star, rtol=0, atol=1e-8)
    np.testing.assert_allclose(X_c, X_star, rtol=0, atol=1e-8)
    # the LQR form's cost plus its dropped constant is the DDP's cost
    np.testing.assert_allclose(cost_c, ocp_peers.ddp_cost(pb, X_star, U_star), rtol=1e-10)
    out = ocp_peers.compare_problem(pb, repeats=1, crocoddyl=crocoddyl)
    assert out["missing"] == []
    assert out["ddp_vs_crocoddyl_u_max_abs_diff"] < 1e-8
    assert out["ddp_iterations"] == out["crocoddyl_iterations"] == 1


def test_ocp_peers_without_crocoddyl_reports_it_missing(monkeypatch):
    monkeypatch.setattr(ocp_peers, "crocoddyl_or_none", lambda: None)
    out = ocp_peers.compare_problem(_lq_problem(), repeats=1)
    assert out["missing"] == ["crocoddyl"]
    assert "crocoddyl_ms" not in out and out["ddp_u_max_abs_diff_to_optimum"] < 1e-8
