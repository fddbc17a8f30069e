"""MPC re-solves spread over control ticks (`MpcParams.stages_per_tick`) vs the paper's timing.

A spread solve is the same plan (tests/controllers/test_ddp.py checks it bit for bit), applied
a few ticks later; the low level follows the previous prediction meanwhile. Closed loop on the
real MuJoCo Krang: the torques stay close to the one-tick solve, and the first solve after a
reset is not delayed (there is nothing to follow yet). Run by the product's worker thread
(server/mpc_thread.py) or inline, the spread solves are the same to the last bit.
"""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np
import pytest

from controllers import ddp, wipm
from controllers.hierarchical import HighLevelTargets
from controllers.interface import Drive, Targets
from server.mpc_thread import ThreadStages, runner_for_platform
from server.runner import prepare_scenario

TICKS = 300


def _run(
    stages: int,
    robot: str = "krang",
    scenario: str = "cup-tray",
    ticks: int = TICKS,
    inline: bool = False,
    com_radius: bool = False,
):
    """Torques and MPC apply ticks of a closed loop (the product's worker thread runs the
    spread solves, or `inline` stages)."""
    rig = prepare_scenario(robot, scenario)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    _level_tray(ctrl)
    if com_radius:  # Krang's own setting
        ctrl.task_params["com_radius"] = replace(ctrl.task_params["com_radius"], enabled=True)
    ctrl.mpc_params.stages_per_tick = stages
    if inline:
        ctrl.stage_runner = ddp.InlineStages()
    ctrl.reset(backend.read(), targets)
    taus, applied_at = [], []
    last = None
    for i in range(ticks):
        tau = ctrl.step(backend.read(), targets).tau
        if ctrl.last_mpc is not last:
            applied_at.append(i)
            last = ctrl.last_mpc
        taus.append(tau)
        backend.write(tau)
        mujoco.mj_step(backend.model, backend.data)
    return np.array(taus), applied_at, ctrl


def _level_tray(ctrl) -> None:
    """The paper's tasks: the level tray instead of the waiter task, and no com_radius. The
    waiter's tilt follows the measured acceleration and com_radius holds the CoM's distance
    stiffly; their own closed-loop sensitivity would add to the difference these tests bound
    (the timing of the MPC's solves). `test_spread_solves_stay_close_with_com_radius` bounds
    Krang's own."""
    params = ctrl.task_params
    for name, enabled in (("waiter", False), ("ee_left_orientation", True), ("com_radius", False)):
        if name in params:
            params[name] = replace(params[name], enabled=enabled)


@pytest.fixture(scope="module")
def at_once():
    return _run(0)


def test_one_tick_solves_apply_every_period(at_once):
    _, applied_at, _ = at_once
    assert applied_at == list(range(0, TICKS, 10))


def test_spread_solves_apply_later_and_stay_close(at_once):
    tau_once, _, _ = at_once
    tau_spread, applied_at, ctrl = _run(1)
    assert applied_at[0] == 0  # the first solve is not spread
    delays = [i % 10 for i in applied_at[1:]]
    assert min(delays) >= 1 and max(delays) <= 9, applied_at  # later, within the period
    assert ctrl.counters["mpc_failures"] == 0
    diff = np.abs(tau_once - tau_spread).max(axis=1)
    np.testing.assert_array_equal(diff[:10], 0.0)  # same until the second solve
    peak = np.abs(tau_once).max()
    assert diff.max() < 0.05 * peak, diff.max()
    assert np.median(diff) < 0.02 * peak, np.median(diff)  # ~1 %: the start of the plan


def test_spread_solves_stay_close_with_com_radius():
    """Krang's own tasks (the level tray with com_radius): the spread solves' torques differ
    more (measured: median 2.5 %, max 4.5 % of the peak, against 1.0 / 1.8 % without
    com_radius), still a small fraction of the one-tick solve's."""
    tau_once, _, _ = _run(0, com_radius=True)
    tau_spread, _, ctrl = _run(1, com_radius=True)
    assert ctrl.task_params["com_radius"].enabled
    diff = np.abs(tau_once - tau_spread).max(axis=1)
    peak = np.abs(tau_once).max()
    assert diff.max() < 0.08 * peak, diff.max()
    assert np.median(diff) < 0.04 * peak, np.median(diff)


@pytest.mark.skipif(
    not isinstance(runner_for_platform(), ThreadStages),
    reason="the worker runs on Linux (x86-64, arm64)",
)
@pytest.mark.parametrize("robot, scenario", [("krang", "cup-tray"), ("wip7", "goal")])
def test_worker_thread_solves_are_bit_identical_to_inline_stages(robot, scenario):
    """server/mpc_thread.py's worker: the same plans applied at the same ticks."""
    threaded, applied_threaded, ctrl = _run(1, robot, scenario, 400)
    assert isinstance(ctrl.stage_runner, ThreadStages)
    inline, applied_inline, _ = _run(1, robot, scenario, 400, inline=True)
    assert applied_threaded == applied_inline and len(applied_inline) >= 39
    assert any(i % 10 for i in applied_inline)  # spread: applied ticks after their start
    np.testing.assert_array_equal(threaded, inline)
    assert ctrl.counters["mpc_failures"] == 0


@pytest.mark.skipif(
    not isinstance(runner_for_platform(), ThreadStages),
    reason="the worker runs on Linux (x86-64, arm64)",
)
def test_a_reset_while_the_worker_solves_changes_nothing():
    """A reset right after a spread solve starts abandons it while the worker still runs it;
    the next solve, started at once, must not load the workspace under it."""
    runs = []
    for inline in (False, True):
        rig = prepare_scenario("krang", "cup-tray")
        backend, ctrl, targets = rig.backend, rig.controller, rig.targets
        if inline:
            ctrl.stage_runner = ddp.InlineStages()
        ctrl.mpc_params.horizon_steps = 1000  # a solve of ~3 ms: still running after the reset
        ctrl.reset(backend.read(), targets)
        drive = Targets(drive=Drive(v_mps=0.3, omega_radps=0.2))
        taus = []
        for i in range(80):
            if i in (11, 41):  # the tick after a solve started
                ctrl.reset(backend.read(), drive)
            tau = ctrl.step(backend.read(), drive if i >= 11 else targets).tau
            taus.append(tau)
            backend.write(tau)
            mujoco.mj_step(backend.model, backend.data)
        runs.append((np.array(taus), dict(ctrl.counters)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]


def test_high_level_targets_sample_the_prediction_as_the_formula_says():
    """θ, θ̇ linear between the predicted states, θ̈_ref and τ0 those of the step, clamped to
    the prediction (the compiled sampler against the formula in Python floats)."""
    rng = np.random.default_rng(3)
    N, t0, dt = 100, 2.5, 0.01
    X, U = rng.normal(size=(N + 1, 8)), rng.normal(size=(N, 2))
    th, thd = wipm.SP_THETA, wipm.SP_THETA_DOT
    hl = HighLevelTargets.of(t0, dt, X, U, th, thd)
    for t in [t0 - 1.0, t0, t0 + 0.0031, t0 + 0.01, t0 + 0.4999, t0 + 0.995, t0 + 1.0, t0 + 7.0]:
        s = max((t - t0) / dt, 0.0)
        j = min(int(s), N - 1)
        frac = min(s - j, 1.0)
        assert hl.at(t) == (
            X[j, th] + frac * (X[j + 1, th] - X[j, th]),
            X[j, thd] + frac * (X[j + 1, thd] - X[j, thd]),
            U[j, 0],
            U[j, 1],
        )
    planar = HighLevelTargets.of(t0, dt, X[:, :4], U[:, :1], wipm.PL_THETA, wipm.PL_THETA_DOT)
    assert planar.at(t0 + 0.02)[2:] == (U[2, 0], 0.0)  # no τ0 in the plane
    assert HighLevelTargets().at(1.0) == (0.0, 0.0, 0.0, 0.0)  # before any solve
    with pytest.raises(ValueError, match="not finite"):
        hl.at(float("nan"))
