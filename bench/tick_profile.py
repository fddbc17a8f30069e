"""Where a closed-loop tick goes: the loop of bench/loop_bench.py with each of its stages timed.

The loop's own parts (`read`: pushes + `backend.read()`, `write`, `mj_step`) and the
controller's stages, each one call wrapped with a perf_counter pair (`bench.timing`, ~0.2 µs):

- `dynamics`: `WipModel.compute` (one compiled call: eq 2-3, the rigid-body passes, θ);
- `mpc_start`: `HierarchicalController._run_mpc` (every 10 ms: WIPM state, λ(q), the
  reference window, the DDP problem; the solve itself too on its first tick or in one-tick mode);
- `mpc_stages`: `HierarchicalController._mpc_stage` (the spread solve's stage of this tick,
  applying a finished one);
- `qp`: `WeightedTaskQp.build_solve_following` (one compiled call: the θ reference of this
  tick, task rows, eq 7/8/16, the solve; the first tick and those whose task params changed
  run `build_solve` instead, counted in `other`);
- `diagnostics`: `HierarchicalController._diagnostics`;
- `other`: the rest of the tick (the controller's other Python: targets, heading, the finite
  checks; the loop's own bookkeeping).

Means over the ticks (a stage that runs every 10th tick counts a tenth). The compiled parts
of these stages are `bench/floor.py`'s; what is left is Python.
"""

from __future__ import annotations

import numpy as np

from bench.loop_bench import LOOPS, run_loop
from bench.timing import timed_calls
from controllers.dynamics import WipModel
from controllers.hierarchical import HierarchicalController
from controllers.qp import WeightedTaskQp

CONTROLLER_STAGES = (
    ("dynamics", WipModel, "compute"),
    ("mpc_start", HierarchicalController, "_run_mpc"),
    ("mpc_stages", HierarchicalController, "_mpc_stage"),
    ("qp", WeightedTaskQp, "build_solve_following"),
    ("diagnostics", HierarchicalController, "_diagnostics"),
)
STAGES = ("read", *(stage for stage, _, _ in CONTROLLER_STAGES), "write", "mj_step")


def tick_profile(robot_name: str, scenario_name: str, duration_s: float = 2.0) -> dict:
    """Mean µs per tick of each stage (`profile_<stage>_us`) and of the whole tick."""
    run_loop(robot_name, scenario_name, 0.02)  # numba's cache loads (~0.5 s) out of the means
    with timed_calls([(owner, name) for _, owner, name in CONTROLLER_STAGES]) as calls:
        run = run_loop(robot_name, scenario_name, duration_s)
    n = len(run.tick_us)
    us = {
        "read": float(run.read_us.mean()),
        "write": float(run.write_us.mean()),
        "mj_step": float(run.step_us.mean()),
    }
    for stage, _, name in CONTROLLER_STAGES:
        us[stage] = 1e6 * float(np.sum(calls[name])) / n
    out = {f"profile_{stage}_us": us[stage] for stage in STAGES}
    out["profile_tick_us"] = 1e6 * run.wall_s / n
    out["profile_other_us"] = out["profile_tick_us"] - sum(us.values())
    return out


def main() -> None:
    """`python -m bench.tick_profile`: the Krang cup-tray and wip7 goal profiles (4 s each)."""
    for robot, scenario in LOOPS:
        prof = tick_profile(robot, scenario, 4.0)
        print(
            f"{robot} {scenario}: "
            + ", ".join(f"{k[len('profile_') : -3]} {v:.1f}" for k, v in prof.items())
            + " (µs per tick)"
        )


if __name__ == "__main__":
    main()
