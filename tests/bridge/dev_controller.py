"""A test-local stand-in controller for bridge tests that do not need balancing.

It holds the body joints at the keyframe with a PD and leaves the wheels free, so the robot
tips over slowly; tests using it run the bridge with fall detection off. Tests that need a
balancing robot use controllers.hierarchical.HierarchicalController.
"""

from __future__ import annotations

import numpy as np

from controllers.interface import ControlOutput, RobotState, Targets, TaskParams
from robots import Robot


class HoldController:
    """Joint-space PD to the keyframe pose on every actuated body joint; wheels get zero."""

    def __init__(self, robot: Robot, kp: float = 200.0, kv: float = 20.0):
        self.task_params = {"posture": TaskParams(weight=1.0, kp=kp, kv=kv)}
        q0, _ = robot.mj_to_pin(robot.initial_qpos(), np.zeros(robot.mj_model.nv))
        wheels = set(robot.wheel_joints)
        self._idx_v = robot.actuator_idx_v_pin
        self._idx_q = np.array([robot.pin_joint_idx_q(n) for n in robot.actuator_names])
        self._is_body = np.array([n not in wheels for n in robot.actuator_names])
        self._q_ref = q0[self._idx_q]
        self._limits = robot.torque_limits_nm

    def reset(self, state: RobotState, targets: Targets) -> None:
        pass

    def step(self, state: RobotState, targets: Targets) -> ControlOutput:
        p = self.task_params["posture"]
        err = self._q_ref - state.q[self._idx_q]
        tau = (p.kp * err - p.kv * state.v[self._idx_v]) * self._is_body
        tau = np.clip(tau, -self._limits, self._limits)
        return ControlOutput(
            tau, {"qp_status": 0, "drive_v": (targets.drive or None) and targets.drive.v_mps}
        )
