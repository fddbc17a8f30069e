"""`wheelie bench --quick --json` end to end: the harness runs and reports every figure.

A smoke test of the harness only (real MuJoCo, Pinocchio, PIQP, SLSQP, numba DDP, IPOPT):
no timing assertions — the figures live in docs/performance.md.
"""

from __future__ import annotations

import json
import math

import pytest

from server.cli import main as cli_main

pytestmark = pytest.mark.e2e

PER_ROBOT = {"realtime_factor", "tick_us_p50", "tick_us_p99", "mjstep_us_p50", "tick_over_mjstep"}
TOP = {
    "qp_us_p50",
    "qp_speedup_vs_slsqp",
    "qp_max_abs_diff",
    "mpc_resolve_ms_p50",
    "mpc_resolve_ms_p99",
    "ddp_full_ms",
    "ddp_speedup_vs_ipopt",
    "ddp_cost_rel_diff",
    "startup_s",
}


def test_quick_bench_reports_every_figure(capsys):
    assert cli_main(["bench", "--quick", "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    for robot in ("krang", "wip7"):
        assert set(results[robot]) >= PER_ROBOT | {"profile_tick_us", "profile_qp_us"}
        assert not results[robot]["fell"]
        for key in PER_ROBOT:
            assert math.isfinite(results[robot][key]) and results[robot][key] > 0.0
    assert set(results) >= TOP
    for key in TOP:
        assert results[key] is not None and math.isfinite(results[key]), key
    # the peers solved the same problems: optima agree (correctness, not speed)
    assert results["qp_max_abs_diff"] < 1e-4
    # every 10th tick of the quick run's 0.2 s of cup-tray (all of the controller's QP ticks)
    assert results["qp_problems"] == 20
    assert results["ddp_cost_rel_diff"] < 1e-2
    assert results["ocp_casadi_model_check_max_abs"] < 1e-12
    assert set(results["targets"]) >= {"krang.realtime_factor", "ddp_full_ms"}
    # the strongest peers (issue 23): reported, a missing peer package listed, not fatal
    for robot in ("krang", "wip7"):
        peers = results["qp_peers"][robot]
        assert peers["problems"] == 20 and peers["reference_unverified"] == 0
        assert {"controller", "piqp_warm", "piqp_cold"} <= set(peers["solvers"])
        assert peers["solvers"]["controller"]["failures"] == 0
    assert results["ocp_peers"]["ddp_u_max_abs_diff_to_optimum"] < 1e-8
    assert "ocp_peers.ddp_speedup_vs_crocoddyl_per_iteration" in results["targets"]
    # the product's loops against the bench loop (issue 23 item 1): run and serve measured,
    # the bridge soak left out of --quick with its reason
    for key in ("run_rtf_over_bench_rtf", "serve_tick_over_bench_tick"):
        assert math.isfinite(results[key]) and results[key] > 0.0, key
        assert key in results["targets"]
    real = results["real_loops"]
    assert not real["run"]["fell"] and real["serve"]["clients_connected"] == 3
    assert results["bridge_late_tick_fraction"] is None and real["bridge"]["skipped"]
    assert results["targets"]["bridge_late_tick_fraction"]["met"] is None
