"""MPC re-solves on the server's worker thread (server/mpc_worker.py) vs inline.

The pipelined solve is started at tick k and applied at tick k+1, which waits for it, so the
torques must not depend on the thread's timing: a real thread and an executor that runs the
solve synchronously at submit give the same torques to the last bit.
"""

from __future__ import annotations

from concurrent.futures import Future

import mujoco
import numpy as np
import pytest

from server import mpc_worker
from server.runner import prepare_scenario


class SynchronousExecutor:
    """Runs the job at submit: the result is ready long before the next tick asks for it."""

    def __init__(self):
        self.jobs = 0

    def submit(self, fn, *args):
        self.jobs += 1
        future: Future = Future()
        try:
            future.set_result(fn(*args))
        except Exception as exc:  # noqa: BLE001 - the future carries it, as a thread's would
            future.set_exception(exc)
        return future


def _torques(executor, ticks: int, mode: str = "thread") -> np.ndarray:
    rig = prepare_scenario("krang", "cup-tray", mpc=mode)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    if executor is not None:
        ctrl.attach_mpc_executor(executor)
    ctrl.reset(backend.read(), targets)
    out = []
    for _ in range(ticks):
        tau = ctrl.step(backend.read(), targets).tau
        out.append(tau)
        backend.write(tau)
        mujoco.mj_step(backend.model, backend.data)
    return np.array(out)


def test_thread_results_do_not_depend_on_timing():
    sync = SynchronousExecutor()
    tau_sync = _torques(sync, 300)
    tau_thread = _torques(None, 300)  # the shared worker thread (default mode)
    assert sync.jobs == 29  # the first solve after the reset runs inline
    np.testing.assert_array_equal(tau_thread, tau_sync)


def test_pipelined_mpc_is_one_tick_behind_inline_and_close():
    tau_inline = _torques(None, 300, mode="inline")
    tau_thread = _torques(None, 300)
    diff = np.abs(tau_inline - tau_thread).max(axis=1)
    assert diff[0] == 0.0  # the first solve runs inline in both modes
    assert diff[10] > 0.0  # tick 10 tracks the previous prediction instead of the new solve
    # the same controller a tick later: an MPC tick differs by ~3 % of the peak torque (7 N·m
    # at the wheels for 1 ms), the others by less than 0.5 %
    peak = np.abs(tau_inline).max()
    assert diff.max() < 0.05 * peak, diff.max()
    assert np.median(diff) < 0.005 * peak, np.median(diff)


def test_modes():
    rig = prepare_scenario("wip7", "goal", controller="decoupled")
    assert mpc_worker.configure(rig.controller, "thread") is rig.controller  # no MPC: unchanged
    with pytest.raises(ValueError, match="unknown MPC mode"):
        mpc_worker.configure(rig.controller, "gpu")
