"""The bridge's 1 kHz loop parts in-process (no Zenoh): body metrics against a numpy reference,
the preallocated state encoder against encode_state, the overrun and controller-error policies,
and the balanced-stop targets built once per halt."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from controllers.hierarchical import HierarchicalController
from controllers.interface import ControlOutput, Drive, RobotState
from robots import load_robot, quat_wxyz_to_matrix
from server import protocol as proto
from server.backends import make_backend
from server.bridge import BodyMetrics, ControlLoop
from server.bridge_io import CommandRecord
from server.safety import SafetyParams, SafetySupervisor, apply_drive


def reference_metrics(robot, state: RobotState) -> dict[str, float]:
    """The definition with 3×3 matrices (docs/protocol.md status fields)."""
    q0, _ = robot.mj_to_pin(robot.initial_qpos(), np.zeros(robot.mj_model.nv))

    def rot(qxyzw):
        return quat_wxyz_to_matrix(np.array([qxyzw[3], *qxyzw[:3]]))

    R = rot(state.q[3:7])
    R_rel = R @ rot(q0[3:7]).T
    psi = math.atan2(R_rel[1, 0], R_rel[0, 0])
    heading = np.array([math.cos(psi), math.sin(psi), 0.0])
    up = R_rel[:, 2]
    return {
        "x": state.q[0],
        "y": state.q[1],
        "psi": psi,
        "v": heading @ (R @ state.v[:3]),
        "omega": (R @ state.v[3:6])[2],
        "pitch": math.atan2(heading @ up, up[2]),
    }


@pytest.fixture(scope="module")
def krang():
    return load_robot("krang", tray=False, cup=False)


def test_body_metrics_match_the_matrix_definition_on_random_states(krang):
    metrics = BodyMetrics(krang)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = pin.randomConfiguration(
            krang.pin_model, -np.ones(krang.pin_model.nq), np.ones(krang.pin_model.nq)
        )
        q[3:7] = pin.Quaternion(pin.exp3(rng.normal(scale=0.6, size=3))).coeffs()
        state = RobotState(0.0, q, rng.normal(size=krang.pin_model.nv))
        got, want = metrics(state), reference_metrics(krang, state)
        for name, value in want.items():
            assert got[name] == pytest.approx(value, abs=1e-12), name


def test_state_encoder_is_byte_identical_to_encode_state():
    rng = np.random.default_rng(0)
    encoder = proto.StateEncoder(9, 8, 6)
    for seq in range(3):
        frame = proto.StateFrame(
            seq,
            0.1 * seq,
            5.0 + seq,
            proto.MODES[seq],
            seq,
            rng.normal(size=9),
            rng.normal(size=8),
            rng.normal(size=6),
            rng.normal(size=3),
            rng.normal(size=len(proto.DIAG_NAMES)),
        )
        assert encoder.encode(frame) == proto.encode_state(frame)
    with pytest.raises(proto.ProtocolError):
        encoder.encode(
            proto.StateFrame(0, 0, 0, "idle", 0, np.zeros(3), np.zeros(8), np.zeros(6), np.zeros(3))
        )


def test_balanced_stop_targets_are_built_once_per_halt():
    sup = SafetySupervisor(SafetyParams())
    first = sup.effective_targets()
    assert sup.effective_targets() is first  # no allocation per tick while holding
    sup.on_liveliness("op", True, 0.0)
    assert sup.on_command("arm", "op", 1, 0.0, 0.0).accepted
    assert sup.on_command("drive", "op", 2, 0.01, 0.01, apply=apply_drive(0.4, 0.0)).accepted
    assert sup.effective_targets().drive == Drive(0.4, 0.0)
    sup.on_overrun(0.02)  # the overrun policy: balanced stop, latched
    assert sup.mode == "stopping" and sup.stop_reason == "overrun"
    held = sup.effective_targets()
    assert held is not first and held.drive == Drive(0.0, 0.0) and held.goal is None
    assert sup.effective_targets() is held


class FlakyController:
    """Works, then raises on every step: the loop must hold the last good torque, then give up."""

    def __init__(self, nu: int):
        self.nu, self.calls = nu, 0

    def reset(self, state, targets) -> None:
        pass

    def step(self, state, targets) -> ControlOutput:
        self.calls += 1
        if self.calls > 3:
            raise RuntimeError("solver exploded")
        return ControlOutput(np.full(self.nu, 0.5), {})


def test_controller_errors_hold_the_previous_torque_then_zero_it():
    robot = load_robot("wip7")
    backend = make_backend("sim", robot)
    loop = ControlLoop(
        robot,
        backend,
        FlakyController(robot.mj_model.nu),
        SafetySupervisor(),
        fall_pitch_rad=100.0,
        max_controller_errors=5,
    )
    loop._reset()
    for _ in range(3):
        loop.tick()
    for _ in range(4):
        loop.tick()
        assert np.allclose(loop.latest.tau_nm, 0.5)  # held, counted
    loop.tick()
    assert loop.stats.controller_errors == 5
    assert loop.safety.mode == "fallen" and loop.safety.stop_reason == "controller_failed"
    loop.tick()
    assert not loop.latest.tau_nm.any()
    summary = loop.profile.summary()
    assert set(summary) >= {"read", "io", "safety", "control", "step", "tick"}
    assert summary["tick"]["max"] >= summary["control"]["p50"] >= 0.0


def test_a_tasks_command_replaces_the_params_and_the_next_tick_uses_them():
    """TaskParams are immutable: the bridge puts a new object (NaN fields unchanged), and the
    QP's gains follow from the next tick on."""
    robot = load_robot("wip7")
    ctrl = HierarchicalController(robot)
    loop = ControlLoop(robot, make_backend("sim", robot), ctrl, SafetySupervisor())
    loop._reset()
    loop.tick()
    before = ctrl.task_params["posture"]
    nan = math.nan
    loop._apply_tasks(
        CommandRecord(
            "tasks",
            "op",
            1,
            0.0,
            0.0,
            floats=(nan, 12.0, nan, nan, nan, nan, nan, 0.0),
            names=("posture", "regularization"),
        )
    )
    after = ctrl.task_params["posture"]
    assert after is not before and after == replace(before, kp=12.0)
    assert not ctrl.task_params["regularization"].enabled
    loop.tick()
    stack = ctrl.qp._stack
    i, j = stack.names.index("posture"), stack.names.index("regularization")
    assert stack.gains[4 * i + 2] == 12.0 and not stack.gains[4 * j : 4 * j + 4].any()
    assert "regularization" not in loop.latest.diagnostics["task_residuals"]
