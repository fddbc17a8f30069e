"""Closed-loop figures: the hierarchical controller and MuJoCo at 1 kHz on a scenario.

One tick = read state → controller.step (dynamics, QP, MPC every 10 ms) → write → mj_step, the
loop of `wheelie run` without its recorder and metrics monitor. The bare `mj_step` of the same
model is timed in the same run, from snapshots of the closed-loop states (so contacts and
solver work match), the fields mj_step reads restored before each step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from controllers.hierarchical import HierarchicalController
from server.runner import _apply_pushes, prepare_scenario

SNAPSHOT_EVERY = 10  # ticks between the states the bare mj_step is timed from


@dataclass
class LoopRun:
    """What one closed-loop run measured (times in µs unless named otherwise)."""

    robot: str
    scenario: str
    sim_s: float
    wall_s: float
    tick_us: np.ndarray
    ctrl_us: np.ndarray
    mjstep_us: np.ndarray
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
            # the machine's own jitter: ticks that did no MPC work at all
            "tick_us_p50_no_mpc_work": _pct(self.tick_us[~self.mpc_work], 50),
            "tick_us_p99_no_mpc_work": _pct(self.tick_us[~self.mpc_work], 99),
            "ticks": int(len(self.tick_us)),
            "fell": self.fell,
        }


def run_loop(robot_name: str, scenario_name: str, duration_s: float,
             record_qp_every: int = 0, mpc_stages_per_tick: int | None = None) -> LoopRun:
    """Run the scenario for duration_s of sim time; optionally keep copies of the QPs.
    `mpc_stages_per_tick`: overrides the robot's `[controller.mpc] stages_per_tick`."""
    rig = prepare_scenario(robot_name, scenario_name)
    if mpc_stages_per_tick is not None:
        rig.controller.mpc_params.stages_per_tick = int(mpc_stages_per_tick)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    problems: list = []
    if record_qp_every:
        _record_qps(ctrl, problems, record_qp_every)
    ctrl.reset(backend.read(), targets)
    n = int(round(duration_s / backend.dt_s))
    tick, ctrl_us, mpc_ms = np.empty(n), np.empty(n), []
    mpc_work = np.zeros(n, dtype=bool)  # the tick started, advanced or applied an MPC solve
    snapshots = []
    last_mpc = None
    fell = False
    m, d = backend.model, backend.data
    snapshot_s = 0.0  # kept out of the wall time: not part of the loop
    wall0 = time.perf_counter()
    i = 0
    for i in range(n):
        t0 = time.perf_counter()
        _apply_pushes(backend, rig.scenario, backend.t_s)
        state = backend.read()
        pending = getattr(ctrl, "mpc_pending", False)
        t1 = time.perf_counter()
        out = ctrl.step(state, targets)
        t2 = time.perf_counter()
        backend.write(out.tau)
        mujoco.mj_step(m, d)
        t3 = time.perf_counter()
        tick[i], ctrl_us[i] = 1e6 * (t3 - t0), 1e6 * (t2 - t1)
        mpc_work[i] = pending or ctrl.t_last_mpc == state.t_s
        if ctrl.t_last_mpc != last_mpc and ctrl.last_mpc is not None:
            mpc_ms.append(ctrl.last_mpc.solve_ms)
            last_mpc = ctrl.t_last_mpc
        if i % SNAPSHOT_EVERY == 0:
            t_snap = time.perf_counter()
            snapshots.append(_snapshot(d))
            snapshot_s += time.perf_counter() - t_snap
        if abs(ctrl.data.theta) > 1.0 or not np.isfinite(d.qacc).all():
            fell = True
            break
    wall = time.perf_counter() - wall0 - snapshot_s
    k = i + 1
    return LoopRun(robot_name, scenario_name, float(d.time), wall, tick[:k], ctrl_us[:k],
                   bare_mjstep_us(m, snapshots), np.array(mpc_ms), fell, problems, mpc_work[:k])


def _pct(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


_SNAPSHOT_FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "xfrc_applied",
                    "qfrc_applied", "mocap_pos", "mocap_quat")


def _snapshot(d: mujoco.MjData) -> tuple:
    """What mj_step reads from the data (a full MjData copy costs ~0.5 ms: its arena)."""
    return (float(d.time), *(getattr(d, f).copy() for f in _SNAPSHOT_FIELDS))


def _restore(d: mujoco.MjData, snap: tuple) -> None:
    d.time = snap[0]
    for name, value in zip(_SNAPSHOT_FIELDS, snap[1:], strict=True):
        getattr(d, name)[:] = value


def bare_mjstep_us(m: mujoco.MjModel, snapshots: list) -> np.ndarray:
    """mj_step alone from each closed-loop snapshot (restored each time), µs."""
    work = mujoco.MjData(m)
    out = []
    for _ in range(3):  # 3 passes: enough samples for a median at any run length
        for snap in snapshots:
            _restore(work, snap)
            t0 = time.perf_counter()
            mujoco.mj_step(m, work)
            out.append(time.perf_counter() - t0)
    return 1e6 * np.array(out)


def _record_qps(ctrl: HierarchicalController, store: list, every: int) -> None:
    """Wrap the controller's QP tick to keep a copy of every `every`-th problem."""
    build_solve = ctrl.qp.build_solve
    count = [0]

    def recording_build_solve(data, tasks, tau0):
        problem, sol = build_solve(data, tasks, tau0)
        if count[0] % every == 0:
            store.append({k: np.array(getattr(problem, k), dtype=float)
                          for k in ("H", "c", "G", "g_lo", "g_hi", "x_lo", "x_hi")})
        count[0] += 1
        return problem, sol

    ctrl.qp.build_solve = recording_build_solve
