"""Fixtures of the server tests: a real robot (wip7, planar: fast) and a real SimLoop."""

from __future__ import annotations

import pytest
from serverkit import hold_factory

from robots import Robot, load_robot
from server.loop import SimLoop


@pytest.fixture(scope="session")
def robot() -> Robot:
    return load_robot("wip7")


@pytest.fixture
def loop(robot):
    sim = SimLoop(robot, hold_factory)
    sim.start()
    yield sim
    sim.stop()
