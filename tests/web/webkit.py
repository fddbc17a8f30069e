"""Helpers of the UI tests: a small test-local controller, a viser wire client, polling.

The controller here is deliberately simple (PD on the body joints to the initial pose, zero
wheel torque: the robot tips over once the sim runs): the UI tests check the view and the
command path, not control quality. It exposes `task_params` and `mpc_params` like the real
controllers (controllers/interface.py), so the UI's Tasks and MPC folders are exercised for real.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import msgspec.msgpack
import numpy as np
import viser
from websockets.sync.client import connect

from controllers.interface import ControlOutput, RobotState, Targets, TaskParams
from robots import Robot


@dataclass
class HoldMpcParams:
    horizon_steps: int = 10
    weights: dict[str, float] = field(default_factory=lambda: {"theta": 1.0, "x": 0.1})


class PoseHoldController:
    """Test-local: holds the initial body pose (PD), zero wheel torque."""

    def __init__(self, robot: Robot, kind: str = "hierarchical"):
        self.robot, self.kind = robot, kind
        self.task_params = {
            "balance": TaskParams(weight=10.0, kp=50.0, kv=100.0),
            "posture": TaskParams(weight=1.0, kp=10.0, kv=20.0),
        }
        self.mpc_params = HoldMpcParams()
        self._q0 = robot.mj_to_pin(robot.initial_qpos(), np.zeros(robot.mj_model.nv))[0]
        self._act_q = [robot.pin_joint_idx_q(n) for n in robot.actuator_names]
        self._act_v = list(robot.actuator_idx_v_pin)
        self._wheel = [i for i, n in enumerate(robot.actuator_names) if n in robot.wheel_joints]
        self._pitch_q = 2 if robot.planar else None  # planar q = [x, z, pitch, ...]

    def reset(self, state: RobotState, targets: Targets) -> None:
        pass

    def step(self, state: RobotState, targets: Targets) -> ControlOutput:
        posture = self.task_params["posture"]
        q = state.q[self._act_q]
        v = state.v[self._act_v]
        tau = posture.kp * 10.0 * (self._q0[self._act_q] - q) - posture.kv * v
        theta = float(state.q[self._pitch_q]) if self._pitch_q is not None else 0.0
        tau[self._wheel] = 0.0
        tau = np.clip(tau, -self.robot.torque_limits_nm, self.robot.torque_limits_nm)
        x = float(state.q[0])
        plan = [[x + 0.05 * k, 0.0] for k in range(50)]
        return ControlOutput(
            tau,
            {
                "qp_status": "solved",
                "qp_iter": 3,
                "qp_solve_us": 42.0,
                "active_limits": [],
                "task_residuals": {"balance": 0.01, "posture": 0.02},
                "mpc_cost": 1.5,
                "mpc_solve_ms": 0.3,
                "theta": theta,
                "theta_ref": 0.0,
                "x": x,
                "x_plan": x,
                "xdot": float(state.v[0]),
                "tau": tau.tolist(),
                "ddp_plan_xy": plan,
                "mpc_pred_xy": plan[:10],
            },
        )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate, timeout_s: float = 10.0, period_s: float = 0.02):
    """Poll until predicate() is truthy; returns its value (or the last falsy one)."""
    deadline = time.monotonic() + timeout_s
    value = predicate()
    while not value and time.monotonic() < deadline:
        time.sleep(period_s)
        value = predicate()
    return value


# --- a viser client speaking the browser's wire format ------------------------------------------
# The browser (viser/client/src/WebsocketClientWorker.ts) sends each message as
# `msgpack.encode({type: "<MessageClass>", ...fields})` over a websocket whose subprotocol is
# `viser-v<version>` (other versions are rejected). Incoming frames are drained and dropped.


class WireClient:
    def __init__(self, url: str):
        ws_url = url.replace("http://", "ws://")
        self.ws = connect(
            ws_url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=10
        )
        self.received_bytes = 0
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        # viser counts a client as connected once its first camera message arrives.
        self.send(
            "ViewerCameraMessage",
            wxyz=[1.0, 0.0, 0.0, 0.0],
            position=[3.0, -3.0, 1.5],
            fov=1.0,
            near=0.01,
            far=1000.0,
            image_height=720,
            image_width=1280,
            look_at=[0.0, 0.0, 0.5],
            up_direction=[0.0, 0.0, 1.0],
        )

    def _drain(self) -> None:
        try:
            for frame in self.ws:
                self.received_bytes += len(frame)
        except Exception:  # noqa: BLE001 — the connection went away: nothing more to read
            return

    def send(self, message_type: str, **fields) -> None:
        self.ws.send(msgspec.msgpack.encode({"type": message_type, **fields}))

    def drag_gizmo(self, name: str, position, wxyz=(1.0, 0.0, 0.0, 0.0), end: bool = True):
        """What PivotControls' onDragStart / onDrag / onDragEnd send."""
        self.send("TransformControlsDragStartMessage", name=name, owner="")
        self.send(
            "TransformControlsUpdateMessage",
            name=name,
            wxyz=[float(c) for c in wxyz],
            position=[float(c) for c in position],
            owner="",
        )
        if end:
            self.send("TransformControlsDragEndMessage", name=name, owner="")

    def set_gui_value(self, uuid: str, value) -> None:
        """What a GUI input sends when the user changes it (a button: value True)."""
        self.send("GuiUpdateMessage", uuid=uuid, updates={"value": value})

    def close(self) -> None:
        self.ws.close()

    def drop(self) -> None:
        """Vanish without a close handshake (a browser tab killed mid-drag)."""
        try:
            self.ws.socket.shutdown(socket.SHUT_RDWR)
        finally:
            self.ws.socket.close()
