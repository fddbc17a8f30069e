"""The MPC's spread solves on a worker thread (server/mpc_thread.py) vs inline stages.

`ThreadStages` must be invisible in the results: `ended_within` answers what the inline stages
would (the same tick), and the plan is the same to the last bit, on the real MuJoCo loop of
both robots (8-state and 4-state WIPM kernels). And the worker must come and go: it leaves its
compiled loop when idle, comes back for the next job, takes new buffers when the horizon
changes, and ends with its runner.
"""

from __future__ import annotations

import gc
import os
import threading
import time

import mujoco
import numpy as np
import pytest

from controllers import ddp, mpc, wipm
from controllers.errors import StageRunnerError
from server import mpc_thread
from server.bridge import load_controller
from server.loop import make_controller
from server.mpc_thread import POSTED, RUNNING, SLEEPING, ThreadStages, runner_for_platform
from server.runner import prepare_scenario

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(
        not isinstance(runner_for_platform(), ThreadStages),
        reason="the worker runs on Linux (x86-64, arm64)",
    ),
]

PARAMS = wipm.WipmParams.krang_like()


def _problem(N: int = 100, goal_x: float = 1.0):
    x0 = np.array([0.0, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    ref = np.zeros(8)
    ref[wipm.SP_X0], ref[wipm.SP_Y0] = goal_x, 0.3
    weights = ddp.PlanWeights.default(spatial=True)
    Q, R, Qf = (np.diag(w) for w in (weights.state, weights.control, weights.terminal))
    return (
        ddp.Dynamics.wipm(PARAMS, True, 0.01),
        x0,
        np.zeros((N, 2)),
        np.tile(ref, (N + 1, 1)),
        Q,
        R,
        Qf,
    )


def _stages_needed(problem) -> int:
    return ddp.prepare_ddp(*problem).run().stages


def _solve_on(runner: ThreadStages, problem, workspace=None) -> ddp.DdpResult:
    job = ddp.prepare_ddp(*problem, workspace=workspace)
    runner.submit(job)
    assert runner.ended_within(job, ddp.ALL_STAGES)
    return ddp.finish_ddp(job)


def _assert_same_plan(a: ddp.DdpResult, b: ddp.DdpResult) -> None:
    for name in ("X", "U", "K", "k", "cost_log"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert (a.cost, a.iterations, a.status) == (b.cost, b.iterations, b.status)


def test_answers_as_the_inline_stages_and_gives_their_plan():
    problem = _problem()
    needed = _stages_needed(problem)
    assert needed >= 4
    runner = ThreadStages()
    runner.warm(8, 2)  # loads the kernel: no thread, no job yet
    assert runner._thread is None and runner._mail[POSTED] == 0
    job = ddp.prepare_ddp(*problem)
    runner.submit(job)
    answers = [runner.ended_within(job, budget) for budget in range(1, needed + 2)]
    assert answers == [False] * (needed - 1) + [True, True]
    busy_s = job.busy_s
    for budget in (1, needed, ddp.ALL_STAGES):  # asked again, once the solve has ended
        runner.ended_within(job, budget)
    assert job.busy_s == busy_s  # the worker's time counted once
    threaded = ddp.finish_ddp(job)
    _assert_same_plan(threaded, ddp.solve_ddp(*problem))
    # the solve time: preparing, the worker's solve, finishing (not the waits between)
    inline = ddp.prepare_ddp(*problem).run()
    assert 0.0 < threaded.solve_ms < 1e3 * (20 * inline.busy_s + 0.05)
    runner.close()


def test_leaves_its_kernel_when_idle_and_comes_back():
    runner = ThreadStages(idle_s=0.005)
    first = _solve_on(runner, _problem())
    deadline = time.monotonic() + 5.0
    while runner._mail[RUNNING] and time.monotonic() < deadline:
        time.sleep(0.005)
    assert runner._mail[RUNNING] == 0 and runner._thread.is_alive()  # asleep, not spinning
    _assert_same_plan(_solve_on(runner, _problem()), first)
    runner.close()


def test_a_worker_asleep_on_its_mailbox_is_woken_by_the_next_post():
    runner = ThreadStages(idle_s=30.0)  # it would sleep that long if the post did not wake it
    first = _solve_on(runner, _problem())
    deadline = time.monotonic() + 5.0
    while not runner._mail[SLEEPING] and time.monotonic() < deadline:  # past its polling
        time.sleep(0.005)
    assert runner._mail[SLEEPING] == 1 and runner._mail[RUNNING] == 1
    t0 = time.monotonic()
    _assert_same_plan(_solve_on(runner, _problem()), first)
    assert time.monotonic() - t0 < 2.0
    runner.close()
    runner._thread.join(timeout=5.0)  # closing wakes it too
    assert not runner._thread.is_alive()


def test_new_horizon_or_workspace_gets_new_buffers():
    runner = ThreadStages()
    for N, goal_x in ((100, 1.0), (60, 0.5), (100, 2.0)):
        problem = _problem(N, goal_x)
        _assert_same_plan(_solve_on(runner, problem), ddp.solve_ddp(*problem))
    workspace = ddp.DdpWorkspace(100, 8, 2)  # a job of another workspace, same shapes
    problem = _problem(100, 1.5)
    _assert_same_plan(_solve_on(runner, problem, workspace), ddp.solve_ddp(*problem))
    runner.close()


def test_a_closed_or_dropped_runner_ends_its_thread():
    closed = ThreadStages()
    _solve_on(closed, _problem())
    closed.close()
    closed._thread.join(timeout=5.0)
    assert not closed._thread.is_alive()
    with pytest.raises(RuntimeError, match="after close"):
        closed.submit(ddp.prepare_ddp(*_problem()))
    dropped = ThreadStages()
    _solve_on(dropped, _problem())
    thread = dropped._thread
    del dropped
    gc.collect()
    thread.join(timeout=5.0)
    assert not thread.is_alive()


def _broken_worker(monkeypatch) -> ThreadStages:
    """A runner whose worker thread dies at its first job (its kernel raises)."""
    runner = ThreadStages()
    runner.warm(8, 2)

    def failing_kernel(*args):
        raise RuntimeError("worker broke")

    monkeypatch.setattr(mpc_thread, "serve_kernel", lambda nx, nu: failing_kernel)
    return runner


def test_a_stopped_worker_fails_its_job_and_the_next_ones_run_inline(monkeypatch):
    runner = _broken_worker(monkeypatch)
    lost = ddp.prepare_ddp(*_problem())
    runner.submit(lost)
    with pytest.raises(StageRunnerError, match="stopped") as info:
        runner.ended_within(lost, ddp.ALL_STAGES)
    assert "worker broke" in info.value.evidence["error"]
    assert isinstance(runner.fallback, ddp.InlineStages)
    problem = _problem(goal_x=2.0)
    _assert_same_plan(_solve_on(runner, problem), ddp.solve_ddp(*problem))


def test_the_controller_rides_out_a_stopped_worker(monkeypatch):
    rig = prepare_scenario("krang", "cup-tray")
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    ctrl.reset(backend.read(), targets)
    ctrl.stage_runner = _broken_worker(monkeypatch)
    applied = []
    for _ in range(300):
        out = ctrl.step(backend.read(), targets)
        assert "error" not in out.diagnostics, out.diagnostics["error"]
        assert np.all(np.isfinite(out.tau))
        applied.append(ctrl.last_mpc)
        backend.write(out.tau)
        mujoco.mj_step(backend.model, backend.data)
    assert ctrl.counters["mpc_failures"] == 1 and ctrl.counters["qp_failures"] == 0
    assert len({id(r) for r in applied[100:]}) >= 19  # solved (inline) every period since
    assert abs(ctrl.data.theta) < 0.3


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_the_worker_leaves_a_pinned_loop_its_core():
    cpus = sorted(os.sched_getaffinity(0))
    runner = ThreadStages()  # made before the loop thread pins itself (as the bridge does)
    seen: list = []

    def pinned_loop():
        os.sched_setaffinity(0, {cpus[0]})
        _solve_on(runner, _problem())
        seen.append(os.sched_getaffinity(runner._thread.native_id))

    loop = threading.Thread(target=pinned_loop)
    loop.start()
    loop.join(timeout=30.0)
    assert seen == [set(cpus[1:])]
    runner.close()


def test_another_job_than_the_last_submitted_is_refused():
    runner = ThreadStages()
    runner.submit(ddp.prepare_ddp(*_problem()))
    with pytest.raises(ValueError, match="not the job"):
        runner.ended_within(ddp.prepare_ddp(*_problem()), 1)
    runner.close()


def test_the_product_factories_give_the_hierarchical_controller_the_worker(robot):
    assert isinstance(make_controller(robot, "hierarchical").stage_runner, ThreadStages)
    bridge_ctrl = load_controller("controllers.hierarchical:HierarchicalController", robot)
    assert isinstance(bridge_ctrl.stage_runner, ThreadStages)
    assert not hasattr(make_controller(robot, "decoupled"), "stage_runner")


def test_an_mpcs_resolves_are_posted_without_a_handover_and_match_inline():
    """Re-solves of one Mpc share their kernel arguments (inputs loaded in place): the worker
    stays bound to them, a post copies nothing, and every plan is the inline plan; new weights
    are new arguments, and the worker is bound to those."""
    threaded_mpc, inline_mpc = mpc.Mpc(True), mpc.Mpc(True)
    runner = ThreadStages()
    x = np.zeros(8)
    x[wipm.SP_THETA] = 0.05
    bound = None
    for i in range(4):
        if i == 3:  # live-tuned weights: both MPCs
            for m in (threaded_mpc, inline_mpc):
                m.params.Q = m.params.Q * 2.0
        ref = mpc.drive_reference(x, 0.3, 0.2, threaded_mpc.params.horizon_steps, 0.01)
        job = threaded_mpc.start(x, PARAMS, ref)
        runner.submit(job)
        assert runner.ended_within(job, ddp.ALL_STAGES)
        threaded = threaded_mpc.finish(job)
        inline = inline_mpc.finish(inline_mpc.start(x, PARAMS, ref).run())
        np.testing.assert_array_equal(threaded.U, inline.U)
        assert threaded.cost == inline.cost
        assert (runner._box[0] is bound) == (0 < i < 3)  # rebound only for new arguments
        bound = runner._box[0]
        x = wipm.step(PARAMS, x, threaded.u0, 0.01)
    runner.close()
