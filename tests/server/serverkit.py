"""Helpers of the server tests: a test-local controller, a live uvicorn, polling.

The controller here is test-local on purpose (the product's controllers live in controllers/):
a joint PD that holds the initial posture with zero wheel torque. The robot tips over slowly,
which is fine for exercising the loop, the command path and the API.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import uvicorn

from controllers.interface import ControlOutput, RobotState, Targets, TaskParams
from robots import Robot
from server.loop import ControllerUnavailableError


@dataclass
class HoldMpcParams:
    horizon_steps: int = 10
    w_x: float = 1.0
    w_theta: float = 10.0
    Q: np.ndarray = field(default_factory=lambda: np.array([10.0, 1.0]))
    R: np.ndarray = field(default_factory=lambda: np.array([0.01]))


class HoldPostureController:
    """Joint PD on the body joints towards the initial keyframe; wheels get zero torque."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.task_params = {"posture": TaskParams(1.0, 200.0, 20.0), "balance": TaskParams(10.0)}
        self.mpc_params = HoldMpcParams()
        q0, _ = robot.mj_to_pin(robot.initial_qpos(), np.zeros(robot.mj_model.nv))
        names = robot.actuator_names
        self._body = [i for i, n in enumerate(names) if n in robot.body_joints]
        self._iq = [robot.pin_joint_idx_q(names[i]) for i in self._body]
        self._iv = [robot.pin_joint_idx_v(names[i]) for i in self._body]
        self._q0 = q0[self._iq]
        self.resets = 0

    def reset(self, state: RobotState, targets: Targets) -> None:
        self.resets += 1

    def step(self, state: RobotState, targets: Targets) -> ControlOutput:
        p = self.task_params["posture"]
        tau = np.zeros(self.robot.mj_model.nu)
        if p.enabled:
            err = self._q0 - state.q[self._iq]
            tau[self._body] = p.kp * err - p.kv * state.v[self._iv]
        tau = np.clip(tau, -self.robot.torque_limits_nm, self.robot.torque_limits_nm)
        return ControlOutput(
            tau,
            {
                "qp_status": "ok",
                "posture_err": float(np.abs(err).max()) if p.enabled else 0.0,
                "theta": float(state.q[2]),
            },
        )


def hold_factory(robot: Robot, kind: str):
    if kind not in ("hierarchical", "decoupled"):
        raise ControllerUnavailableError(kind, "test factory")
    return HoldPostureController(robot)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """uvicorn serving an app in a thread on a free loopback port."""

    def __init__(self, app):
        self.port = free_port()
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start in 10 s")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(5)


def wait_for(predicate, timeout_s: float = 5.0, interval_s: float = 0.01):
    """Poll until predicate() is truthy; returns its value (fails the test on timeout)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"condition not met within {timeout_s} s")


class FakeRemote:
    """Just enough of server.remote.RemoteLoop: a real SimLoop's snapshots, and the lease."""

    def __init__(self, loop):
        self.loop, self.robot, self.estops, self.alive = loop, loop.robot, 0, False

    def snapshot(self):
        return self.loop.snapshot()

    def submit(self, cmd):
        self.loop.submit(cmd)

    def estop(self):
        self.estops += 1

    def arm(self):
        return None if self.alive else "bridge 'x' is not reachable"

    def release(self):
        pass

    def teleop_status(self):
        return {"bridge_alive": self.alive, "estops": self.estops}
