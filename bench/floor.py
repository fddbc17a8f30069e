"""The floor of one control tick: the compiled calls it cannot avoid, each timed alone.

From a closed-loop state (after `settle_s` of a scenario: Krang cup-tray, wip7 goal) this
times the calls one tick makes into compiled code: mj_step in a tight loop (median of many
calls from the last state, restored before each), and, inside the closed loop (median per
call), the compiled dynamics (`dynamics_kernel.compute`: minimal state, the rigid-body passes,
eq 3, CoM and θ), the low-level QP (`qp_kernel.low_level_tick_following`: the θ reference,
task rows, build, the cost's minimizer, residuals) and the MPC's numba solve amortized over
its 10 ms period. What a tick costs above their sum is Python and numpy glue. Outside the
sum: PIQP's update + solve of that tick's QP (it runs only on ticks where a limit binds; none
in cup-tray), and the Pinocchio calls that `dynamics_kernel.compute` replaces (crba, nle,
forward kinematics, joint Jacobians, frame placements, CoM, CoM Jacobian, the frame queries),
timed from Python.
"""

from __future__ import annotations

import dataclasses
import math
import time

import mujoco
import numpy as np
import pinocchio as pin
from numba import njit

from bench.loop_bench import STATE, bare_mjstep_us, run_loop, snapshot
from bench.timing import timed_calls
from controllers import ddp, dynamics_kernel, qp_kernel
from controllers.dynamics import WORLD_ALIGNED
from controllers.hierarchical import MPC_PERIOD_S


def _samples_us(fn, n: int) -> np.ndarray:
    """µs of each of n calls of fn (after one call out of the timing)."""
    fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return 1e6 * out


def _median_us(fn, n: int) -> float:
    return float(np.median(_samples_us(fn, n)))


def _spread(prefix: str, samples_us: np.ndarray) -> dict:
    p50, p99 = np.percentile(samples_us, [50, 99])
    return {
        f"{prefix}_us_p50": float(p50),
        f"{prefix}_us_p99": float(p99),
        f"{prefix}_p99_over_p50": float(p99 / p50),
    }


def tick_floor(robot_name: str, scenario_name: str, settle_s: float = 1.0, n: int = 2000) -> dict:
    kernels = [
        (ddp, "_solve_kernel"),
        (dynamics_kernel, "compute"),
        (qp_kernel, "low_level_tick_following"),
    ]
    with timed_calls(kernels) as calls:  # the controller calls them as module attributes
        run = run_loop(robot_name, scenario_name, settle_s, mpc_stages_per_tick=0)
    missing = [name for name, v in calls.items() if not v]
    if missing:  # a kernel the loop no longer calls through its module attribute
        raise RuntimeError(f"the closed loop made no timed call of {missing}")
    kernel_us = {name: 1e6 * float(np.median(v)) for name, v in calls.items()}
    rig = run.rig
    backend, ctrl = rig.backend, rig.controller
    wip, data = ctrl.wip, ctrl.data
    tasks = [(t, ctrl.task_params[name]) for name, t in ctrl.tasks.items()]
    problem = ctrl.qp.build(data, tasks, ctrl.tau0_ref)
    m, d = backend.model, backend.data
    pm, pd = wip.pin_model, data.pin_kin
    q, v_b, z = data.q_h, data.v_body_pin, data.zeros_nv

    def pinocchio_passes():  # what `dynamics_kernel.compute` replaces (compute_reference's)
        pin.crba(pm, data.pin_dyn, q)
        pin.nle(pm, data.pin_dyn, q, data.v_full)
        pin.forwardKinematics(pm, pd, q, v_b, z)
        pin.computeJointJacobians(pm, pd, q)
        pin.updateFramePlacements(pm, pd)
        pin.centerOfMass(pm, pd, q, v_b, z, False)
        pin.jacobianCenterOfMass(pm, pd, q, False)

    def frame_queries():
        for f in wip.frame_ids:
            pin.getFrameJacobian(pm, pd, f, WORLD_ALIGNED)
            pin.getFrameClassicalAcceleration(pm, pd, f, WORLD_ALIGNED)
            pin.getFrameVelocity(pm, pd, f, WORLD_ALIGNED)

    figures = {
        "mj_step": float(np.median(bare_mjstep_us(m, [snapshot(m, d)], passes=n))),
        "dynamics": kernel_us["compute"],
        "low_level_qp": kernel_us["low_level_tick_following"],
        # the MPC runs once per period (T_s = 10 ms)
        "mpc_kernel_amortized": kernel_us["_solve_kernel"] * backend.dt_s / MPC_PERIOD_S,
    }
    figures["sum"] = float(sum(figures.values()))
    # the loop's own core: the MPC's solves run on the worker thread (server/mpc_thread.py)
    figures["loop_thread"] = figures["sum"] - figures["mpc_kernel_amortized"]
    out = {f"floor_{k}_us": v for k, v in figures.items()}
    out["floor_over_mjstep"] = figures["sum"] / figures["mj_step"]
    out["floor_piqp_update_solve_us"] = _median_us(lambda: ctrl.qp._piqp(problem), n)
    out["floor_pinocchio_equivalent_us"] = _median_us(pinocchio_passes, n) + _median_us(
        frame_queries, n
    )
    return out


def tick_jitter(robot_name: str, scenario_name: str, settle_s: float = 1.0, n: int = 5000) -> dict:
    """The floor of the tick's p99/p50 on this machine: after `settle_s` of the scenario, one
    tick (read, controller.step, write, mj_step) repeated `n` times on the same inputs (the
    MuJoCo state restored before each, the clock advanced by 0.1 µs so that no MPC solve
    starts): the same work every time, so all its spread is the machine's and the runtime's
    (interrupts, the hypervisor, caches, the allocator). Beside it, a compiled workload of
    the same length (`fixed_work_*`: a few instructions in a loop, no memory traffic)."""
    run = run_loop(robot_name, scenario_name, settle_s)
    backend, ctrl, targets = run.rig.backend, run.rig.controller, run.rig.targets
    m, d = backend.model, backend.data
    snap, state = snapshot(m, d), backend.read()
    clock = iter((state.t_s + 1e-7 * np.arange(1, n + 51)).tolist())
    for _ in range(50):  # the open MPC solve ends and is applied (a stage per tick) first
        ctrl.step(dataclasses.replace(state, t_s=next(clock)), targets)
    out = np.empty(n)
    for i in range(n):
        mujoco.mj_setState(m, d, snap, STATE)
        t0 = time.perf_counter()
        backend.read()
        tau = ctrl.step(dataclasses.replace(state, t_s=next(clock)), targets).tau
        backend.write(tau)
        mujoco.mj_step(m, d)
        out[i] = time.perf_counter() - t0
    same = _spread("same_tick", 1e6 * out)
    return {**same, **fixed_work_jitter(same["same_tick_us_p50"], n)}


@njit(cache=True)
def _fixed_work(x: np.ndarray, reps: int) -> float:
    total = 0.0
    for r in range(reps):
        for i in range(x.shape[0]):
            total += math.sqrt(x[i] * r + 1.0)
    return total


def fixed_work_jitter(target_us: float, n: int = 5000) -> dict:
    """One compiled, allocation-free workload of ~`target_us` (the same instructions every
    call, no Python inside) timed `n` times back to back: the jitter of the machine alone."""
    x = np.linspace(0.0, 1.0, 256)
    reps = 1
    while _median_us(lambda r=reps: _fixed_work(x, r), 50) < target_us / 2:  # calibrate
        reps *= 2
    reps = max(1, int(reps * target_us / _median_us(lambda r=reps: _fixed_work(x, r), 200)))
    return _spread("fixed_work", _samples_us(lambda: _fixed_work(x, reps), n))
