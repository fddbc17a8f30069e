"""Fixtures of the UI tests: a real SimLoop (MuJoCo, 1 kHz) on wip7 with the test-local
controller of webkit.py, and the viser UI on a free loopback port."""

from __future__ import annotations

import pytest
from webkit import PoseHoldController, free_port

from robots import Robot, load_robot


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("wip7")


@pytest.fixture
def sim_loop(robot):
    from server import commands as cmds
    from server.loop import SimLoop

    loop = SimLoop(robot, PoseHoldController, scenario="goal")
    loop.submit(cmds.Pause())  # start paused: the robot stands in its initial pose
    loop.start()
    yield loop
    loop.stop()


@pytest.fixture
def ui(sim_loop, tmp_path):
    from web.ui import start_ui

    handle = start_ui(sim_loop, host="127.0.0.1", port=free_port(), presets_dir=tmp_path)
    yield handle
    handle.stop()
