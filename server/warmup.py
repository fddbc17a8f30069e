"""`wheelie warmup`: compile every numba kernel the controllers use, once, into numba's on-disk
cache (controllers/__pycache__), so that the first `wheelie serve` / `run` / `bridge` after an
install starts in ~1 s instead of compiling for a minute or more.

`make setup` runs it after installing (so the Dockerfile's image ships the warm cache; numba
compiles again on a CPU with other features, e.g. when an image moves hosts). It drives
each robot's first scenario for a few ticks with each controller: a goal (the DDP plan, the MPC
on the plan) and a drive command (the MPC on a teleop reference), which reaches every kernel
signature of the tick. Already compiled kernels load from the cache in well under a second.
"""

from __future__ import annotations

import sys
import time

from controllers.interface import Drive, Targets
from robots import list_robots, list_scenarios
from server.loop import CONTROLLER_KINDS
from server.runner import prepare_scenario

TICKS = 30  # three MPC periods: a re-solve started, spread over ticks and applied


def add_arguments(parser) -> None:
    parser.add_argument("--robot", action="append", help="only these robots (default: all)")


def main(args) -> int:
    robots = args.robot or list_robots()
    unknown = sorted(set(robots) - set(list_robots()))
    if unknown:
        print(
            f"wheelie warmup: unknown robot(s) {unknown}; known: {list_robots()}", file=sys.stderr
        )
        return 2
    for robot in robots:
        for kind in CONTROLLER_KINDS:
            seconds = warm(robot, kind)
            print(f"warmup: {robot} / {kind}: {seconds:.1f} s", file=sys.stderr)
    from server.foxglove_messages import warm_kernels  # the recorder's kernels, once

    t0 = time.perf_counter()
    warm_kernels()
    print(f"warmup: recording kernels: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def warm(robot_name: str, kind: str) -> float:
    """Reset and tick the robot's first scenario under `kind`, then under a drive command."""
    t0 = time.perf_counter()
    rig = prepare_scenario(robot_name, list_scenarios(robot_name)[0], kind)
    backend, ctrl = rig.backend, rig.controller
    for targets in (rig.targets, Targets(drive=Drive(v_mps=0.2, omega_radps=0.1))):
        ctrl.reset(backend.read(), targets)
        for _ in range(TICKS):
            out = ctrl.step(backend.read(), targets)
            if "error" in out.diagnostics:
                raise RuntimeError(f"{robot_name} / {kind}: {out.diagnostics['error']}")
            backend.write(out.tau)
            backend.step()
    return time.perf_counter() - t0
