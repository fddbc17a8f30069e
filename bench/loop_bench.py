"""Closed-loop figures: the hierarchical controller and MuJoCo at 1 kHz on a scenario.

One tick = read state → controller.step (dynamics, QP, MPC every 10 ms) → write → mj_step, the
loop of `wheelie run` without its recorder and metrics monitor (the MPC's spread solves on the
product's worker thread, server/mpc_thread.py, as there). The bare `mj_step` of the same
model is timed in the same run, from snapshots of the closed-loop states (so contacts and
solver work match), the fields mj_step reads restored before each step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from controllers import ddp
from controllers.errors import all_finite
from controllers.hierarchical import HierarchicalController
from server.runner import FALL_THETA_RAD, ScenarioRig, _apply_pushes, prepare_scenario

SNAPSHOT_EVERY = 10  # ticks between the states the bare mj_step is timed from
LOOPS = (("krang", "cup-tray"), ("wip7", "goal"))  # the benchmarked loops (robot, scenario)


@dataclass
class LoopRun:
    """What one closed-loop run measured (times in µs unless named otherwise)."""

    rig: ScenarioRig  # what ran (its controller and sim in their final state)
    sim_s: float
    wall_s: float
    tick_us: np.ndarray
    read_us: np.ndarray  # pushes + backend.read
    ctrl_us: np.ndarray  # controller.step
    write_us: np.ndarray  # backend.write
    step_us: np.ndarray  # mj_step inside the loop
    mjstep_us: np.ndarray  # bare mj_step from the loop's snapshots
    mpc_ms: np.ndarray
    fell: bool
    qp_problems: list = field(default_factory=list)
    mpc_work: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def figures(self) -> dict:
        p50 = float(np.percentile(self.tick_us, 50))
        mj50 = float(np.percentile(self.mjstep_us, 50))
        return {
            "realtime_factor": self.sim_s / self.wall_s,
            "tick_us_p50": p50,
            "tick_us_p99": float(np.percentile(self.tick_us, 99)),
            "controller_us_p50": float(np.percentile(self.ctrl_us, 50)),
            "mjstep_us_p50": mj50,
            "tick_over_mjstep": p50 / mj50,
            # the machine's jitter on a fixed workload: the bare mj_step's own spread
            "mjstep_p99_over_p50": float(np.percentile(self.mjstep_us, 99)) / mj50,
            # the machine's own jitter: ticks that did no MPC work at all
            "tick_us_p50_no_mpc_work": pct(self.tick_us[~self.mpc_work], 50),
            "tick_us_p99_no_mpc_work": pct(self.tick_us[~self.mpc_work], 99),
            "ticks": int(len(self.tick_us)),
            "fell": self.fell,
        }


def run_loop(
    robot_name: str,
    scenario_name: str,
    duration_s: float,
    record_qp_every: int = 0,
    mpc_stages_per_tick: int | None = None,
    inline_stages: bool = False,
) -> LoopRun:
    """Run the scenario for duration_s of sim time; optionally keep copies of the QPs.
    `mpc_stages_per_tick`: overrides the robot's `[controller.mpc] stages_per_tick`;
    `inline_stages`: the spread solves' stages in the ticks (`ddp.InlineStages`) instead of the
    product's worker thread (server/mpc_thread.py)."""
    rig = prepare_scenario(robot_name, scenario_name)
    if mpc_stages_per_tick is not None:
        rig.controller.mpc_params.stages_per_tick = int(mpc_stages_per_tick)
    if inline_stages:
        rig.controller.stage_runner = ddp.InlineStages()
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    problems: list = []
    if record_qp_every:
        _record_qps(ctrl, problems, record_qp_every)
    ctrl.reset(backend.read(), targets)
    n = int(round(duration_s / backend.dt_s))
    parts: list[tuple] = []  # per tick: (tick, read, controller, write, mj_step) [s]
    mpc_ms: list[float] = []
    mpc_work = np.zeros(n, dtype=bool)  # the tick started, advanced or applied an MPC solve
    snapshots = []
    last_mpc = None
    fell = False
    m, d = backend.model, backend.data
    snapshot_s = 0.0  # kept out of the wall time: not part of the loop
    wall0 = time.perf_counter()
    i = 0
    pending = False  # a spread solve was pending when this tick started
    for i in range(n):
        t0 = time.perf_counter()
        _apply_pushes(backend, rig.scenario, backend.t_s)
        state = backend.read()
        t1 = time.perf_counter()
        out = ctrl.step(state, targets)
        t2 = time.perf_counter()
        backend.write(out.tau)
        t3 = time.perf_counter()
        mujoco.mj_step(m, d)
        t4 = time.perf_counter()
        parts.append((t4 - t0, t1 - t0, t2 - t1, t3 - t2, t4 - t3))  # (a list: ~1 µs less)
        mpc_work[i] = pending or ctrl.t_last_mpc == state.t_s
        pending = getattr(ctrl, "mpc_pending", False)
        if ctrl.t_last_mpc != last_mpc and ctrl.last_mpc is not None:
            mpc_ms.append(ctrl.last_mpc.solve_ms)
            last_mpc = ctrl.t_last_mpc
        if i % SNAPSHOT_EVERY == 0:
            t_snap = time.perf_counter()
            snapshots.append(snapshot(m, d))
            snapshot_s += time.perf_counter() - t_snap
        if abs(ctrl.data.theta) > FALL_THETA_RAD or not all_finite(d.qacc):
            fell = True
            break
    wall = time.perf_counter() - wall0 - snapshot_s
    tick_us, read_us, ctrl_us, write_us, step_us = 1e6 * np.array(parts).reshape(-1, 5).T
    return LoopRun(
        rig,
        float(d.time),
        wall,
        tick_us,
        read_us,
        ctrl_us,
        write_us,
        step_us,
        bare_mjstep_us(m, snapshots),
        np.array(mpc_ms),
        fell,
        problems,
        mpc_work[: i + 1],
    )


def pct(values: np.ndarray, q: float) -> float | None:
    """The q-th percentile, None of no values."""
    return float(np.percentile(values, q)) if len(values) else None


STATE = mujoco.mjtState.mjSTATE_INTEGRATION  # all mj_step reads (warm start included)


def snapshot(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """What mj_step reads from the data (a full MjData copy costs ~0.5 ms: its arena)."""
    state = np.empty(mujoco.mj_stateSize(m, STATE))
    mujoco.mj_getState(m, d, state, STATE)
    return state


def bare_mjstep_us(m: mujoco.MjModel, snapshots: list, passes: int = 3) -> np.ndarray:
    """mj_step alone from each snapshot (restored each time, outside the timing), µs; `passes`
    over them (3: enough samples for a median at any run length)."""
    work = mujoco.MjData(m)
    out = []
    for _ in range(passes):
        for snap in snapshots:
            mujoco.mj_setState(m, work, snap, STATE)
            t0 = time.perf_counter()
            mujoco.mj_step(m, work)
            out.append(time.perf_counter() - t0)
    return 1e6 * np.array(out)


def _record_qps(ctrl: HierarchicalController, store: list, every: int) -> None:
    """Wrap the controller's QP tick (both entry points: `build_solve_following`, and
    `build_solve` on the ticks that prepare the task stack) to keep a copy of every `every`-th
    problem."""
    count = [0]

    def recording(build):
        def recorded(*args):
            result = build(*args)
            if count[0] % every == 0:
                store.append(
                    {
                        k: np.array(getattr(result[0], k), dtype=float)
                        for k in ("H", "c", "G", "g_lo", "g_hi", "x_lo", "x_hi")
                    }
                )
            count[0] += 1
            return result

        return recorded

    ctrl.qp.build_solve = recording(ctrl.qp.build_solve)
    ctrl.qp.build_solve_following = recording(ctrl.qp.build_solve_following)
