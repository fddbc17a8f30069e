"""Standing still means still: after a drive, a zero drive holds the robot where it stopped
(the bridge's balanced stop is exactly this command)."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.interface import Drive, Targets
from robots import load_robot
from server.backends import SimBackend
from server.loop import make_controller

pytestmark = pytest.mark.e2e
HOLD_S, SETTLE_S = 15.0, 3.0
DRIFT_MAX_M = 0.01  # the figure: within 1 cm (over 60 s; 15 s here, measured ~0.5 mm)


def _run(backend, ctrl, targets: Targets, duration_s: float) -> list[tuple[float, float, float]]:
    samples = []
    for i in range(int(round(duration_s / backend.dt_s))):
        out = ctrl.step(backend.read(), targets)
        backend.write(out.tau)
        backend.step()
        if i % 100 == 0:
            samples.append((backend.t_s, *backend.data.qpos[:2]))
    return samples


@pytest.mark.parametrize("robot_name", ["krang", "wip7"])
def test_a_zero_drive_holds_the_robot_where_it_stopped(robot_name):
    robot = load_robot(robot_name)
    backend = SimBackend(robot)
    ctrl = make_controller(robot, "hierarchical")
    ctrl.reset(backend.read(), Targets())
    _run(backend, ctrl, Targets(drive=Drive(0.3, 0.0)), 2.0)
    hold = np.array(_run(backend, ctrl, Targets(drive=Drive(0.0, 0.0)), HOLD_S))
    settled = hold[hold[:, 0] >= hold[0, 0] + SETTLE_S]
    drift_m = np.hypot(*(settled[:, 1:] - settled[0, 1:]).T)
    assert drift_m.max() < DRIFT_MAX_M, drift_m.max()
    assert np.hypot(*(hold[-1, 1:] - hold[0, 1:])) < 0.5  # braked from 0.3 m/s, not pulled back
