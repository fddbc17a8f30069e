"""bench/tick_profile.py on a real closed loop: every stage is seen, the stages add up to no
more than the tick, and the timing wrappers are gone afterwards (no timing assertions)."""

from __future__ import annotations

import pytest

from bench.tick_profile import STAGES, tick_profile
from controllers.dynamics import WipModel
from controllers.hierarchical import HierarchicalController
from controllers.qp import WeightedTaskQp

pytestmark = pytest.mark.e2e


def test_profile_covers_every_stage_and_restores_the_methods():
    before = (
        WipModel.compute,
        HierarchicalController._run_mpc,
        HierarchicalController._mpc_stage,
        WeightedTaskQp.build_solve_following,
        HierarchicalController._diagnostics,
    )
    prof = tick_profile("wip7", "goal", 0.2)
    for stage in STAGES:
        assert prof[f"profile_{stage}_us"] > 0.0, stage  # 200 ticks: 20 MPC starts among them
    stages = sum(prof[f"profile_{s}_us"] for s in STAGES)
    assert stages <= prof["profile_tick_us"]
    assert abs(stages + prof["profile_other_us"] - prof["profile_tick_us"]) < 1e-6
    after = (
        WipModel.compute,
        HierarchicalController._run_mpc,
        HierarchicalController._mpc_stage,
        WeightedTaskQp.build_solve_following,
        HierarchicalController._diagnostics,
    )
    assert after == before
