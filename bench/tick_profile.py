"""Where a closed-loop tick goes: the loop of bench/loop_bench.py with each of its stages timed.

Each stage is one call the tick makes, wrapped with a perf_counter pair (~0.2 µs each):

- `read`: `backend.read()` (MuJoCo qpos/qvel → Pinocchio q, v);
- `dynamics`: `WipModel.compute` (one compiled call: eq 2-3, the rigid-body passes, θ);
- `mpc_start`: `HierarchicalController._run_mpc` (every 10 ms: WIPM state, λ(q), the
  reference window, the DDP problem; the solve itself too on its first tick or in one-tick mode);
- `mpc_stages`: `HierarchicalController._set_theta_reference` (the spread solve's stage of this
  tick, applying a finished one, the θ reference of this tick);
- `qp`: `WeightedTaskQp.build_solve` (one compiled call: task rows, eq 7/8/16, the solve);
- `diagnostics`: `HierarchicalController._diagnostics`;
- `write` + `mj_step`: the torques into MuJoCo and its step;
- `other`: the rest of the tick (the controller's other Python: targets, heading, the finite
  checks; the loop's own bookkeeping).

Means over the ticks (a stage that runs every 10th tick counts a tenth). The compiled parts
of these stages are `bench/floor.py`'s; what is left is Python.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from controllers.dynamics import WipModel
from controllers.hierarchical import HierarchicalController
from controllers.qp import WeightedTaskQp
from server.runner import _apply_pushes, prepare_scenario

STAGES = ("read", "dynamics", "mpc_start", "mpc_stages", "qp", "diagnostics", "write",
          "mj_step")


def tick_profile(robot_name: str, scenario_name: str, duration_s: float = 2.0) -> dict:
    """Mean µs per tick of each stage (`profile_<stage>_us`) and of the whole tick."""
    rig = prepare_scenario(robot_name, scenario_name)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    ctrl.reset(backend.read(), targets)
    spent = {name: 0.0 for name in STAGES}
    patches = [(WipModel, "compute", "dynamics"), (HierarchicalController, "_run_mpc",
                                                   "mpc_start"),
               (HierarchicalController, "_set_theta_reference", "mpc_stages"),
               (WeightedTaskQp, "build_solve", "qp"),
               (HierarchicalController, "_diagnostics", "diagnostics")]
    originals = [(cls, name, getattr(cls, name)) for cls, name, _ in patches]
    for cls, name, stage in patches:
        setattr(cls, name, _timed(getattr(cls, name), spent, stage))
    try:
        n = int(round(duration_s / backend.dt_s))
        m, d = backend.model, backend.data
        pc = time.perf_counter
        wall0 = pc()
        for _ in range(n):
            _apply_pushes(backend, rig.scenario, backend.t_s)
            t0 = pc()
            state = backend.read()
            t1 = pc()
            out = ctrl.step(state, targets)
            t2 = pc()
            backend.write(out.tau)
            t3 = pc()
            mujoco.mj_step(m, d)
            t4 = pc()
            spent["read"] += t1 - t0
            spent["write"] += t3 - t2
            spent["mj_step"] += t4 - t3
        wall = pc() - wall0
    finally:
        for cls, name, fn in originals:
            setattr(cls, name, fn)
    out = {f"profile_{k}_us": 1e6 * v / n for k, v in spent.items()}
    out["profile_tick_us"] = 1e6 * wall / n
    out["profile_other_us"] = out["profile_tick_us"] - sum(1e6 * v / n for v in spent.values())
    return out


def _timed(fn, spent: dict, stage: str):
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[stage] += time.perf_counter() - t0

    return wrapper


def main() -> None:
    """`python -m bench.tick_profile`: the Krang cup-tray and wip7 goal profiles (4 s each)."""
    for robot, scenario in (("krang", "cup-tray"), ("wip7", "goal")):
        prof = tick_profile(robot, scenario, 4.0)
        print(f"{robot} {scenario}: " + ", ".join(
            f"{k[len('profile_'):-3]} {v:.1f}" for k, v in prof.items()) + " (µs per tick)")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
