"""The floor of one control tick: the compiled calls it cannot avoid, each timed alone.

From a closed-loop state (after `settle_s` of a scenario: Krang cup-tray, wip7 goal) this
times the calls one tick makes into compiled code: mj_step in a tight loop (median of many
calls, warm caches), and, inside the closed loop (median per call), the compiled dynamics
(`dynamics_kernel.compute`: minimal state, the rigid-body passes, eq 3, CoM and θ), the
low-level QP (`qp_kernel.low_level_tick`: task rows, build, the cost's minimizer, residuals)
and the MPC's numba solve amortized over its 10 ms period. What a
tick costs above their sum is Python and numpy glue. Outside the sum: PIQP's update + solve of
that tick's QP (it runs only on ticks where a limit binds; none in cup-tray), and the
Pinocchio calls that `dynamics_kernel.compute` replaces (crba, nle, forward kinematics, joint
Jacobians, frame placements, CoM, CoM Jacobian, the frame queries), timed from Python.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pinocchio as pin

from controllers import ddp, dynamics_kernel, qp_kernel
from controllers.dynamics import WORLD_ALIGNED
from server.runner import prepare_scenario


def _median_us(fn, n: int) -> float:
    fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return 1e6 * float(np.median(out))


def tick_floor(robot_name: str, scenario_name: str, settle_s: float = 1.0,
               n: int = 2000) -> dict:
    rig = prepare_scenario(robot_name, scenario_name)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    ctrl.reset(backend.read(), targets)
    ctrl.mpc_params.stages_per_tick = 0  # one kernel call per MPC solve
    timed = {(ddp, "_solve_kernel"): [], (dynamics_kernel, "compute"): [],
             (qp_kernel, "low_level_tick"): []}
    originals = {key: getattr(*key) for key in timed}
    for key, store in timed.items():  # the controller calls them as module attributes
        setattr(*key, _timed(originals[key], store))
    problem = None
    try:
        for _ in range(int(round(settle_s / backend.dt_s))):
            state = backend.read()
            out = ctrl.step(state, targets)
            backend.write(out.tau)
            backend.step()
        wip, data = ctrl.wip, ctrl.data
        tasks = [(t, ctrl.task_params[name]) for name, t in ctrl.tasks.items()]
        problem = ctrl.qp.build(data, tasks, ctrl.tau0_ref)
    finally:
        for key, fn in originals.items():
            setattr(*key, fn)
    kernel_us = {key[1]: 1e6 * float(np.median(v)) if v else 0.0 for key, v in timed.items()}
    m, d = backend.model, backend.data
    snap = mujoco.MjData(m)
    mujoco.mj_copyData(snap, m, d)
    work = mujoco.MjData(m)

    def mj():
        mujoco.mj_copyData(work, m, snap)
        mujoco.mj_step(m, work)

    pm, pd = wip.pin_model, data.pin_kin
    q, v, z = data.q_h, data.v_body_pin, data.zeros_nv
    frames = sorted({t.frame_id for t in ctrl.tasks.values() if hasattr(t, "frame_id")})

    def pinocchio_passes():
        pin.crba(pm, data.pin_dyn, q)
        pin.nle(pm, data.pin_dyn, q, v)
        pin.forwardKinematics(pm, pd, q, v, z)
        pin.computeJointJacobians(pm, pd, q)
        pin.updateFramePlacements(pm, pd)
        pin.centerOfMass(pm, pd, q, v, z, False)
        pin.jacobianCenterOfMass(pm, pd, q, False)

    def frame_queries():
        for f in frames:
            pin.getFrameJacobian(pm, pd, f, WORLD_ALIGNED)
            pin.getFrameClassicalAcceleration(pm, pd, f, WORLD_ALIGNED)
            pin.getFrameVelocity(pm, pd, f, WORLD_ALIGNED)

    copy_mj = _median_us(lambda: mujoco.mj_copyData(work, m, snap), n)
    figures = {
        "mj_step": _median_us(mj, n) - copy_mj,
        "dynamics": kernel_us["compute"],
        "low_level_qp": kernel_us["low_level_tick"],
        # the MPC runs every 10th tick (T_s = 10 ms)
        "mpc_kernel_amortized": kernel_us["_solve_kernel"] / 10.0,
    }
    figures["sum"] = float(sum(figures.values()))
    out = {f"floor_{k}_us": v for k, v in figures.items()}
    out["floor_over_mjstep"] = figures["sum"] / figures["mj_step"]
    out["floor_piqp_update_solve_us"] = _median_us(lambda: ctrl.qp._piqp(problem), n)
    out["floor_pinocchio_equivalent_us"] = (_median_us(pinocchio_passes, n)
                                            + _median_us(frame_queries, n))
    return out


def _timed(fn, store: list):
    def wrapper(*args):
        t0 = time.perf_counter()
        result = fn(*args)
        store.append(time.perf_counter() - t0)
        return result

    return wrapper
