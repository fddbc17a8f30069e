"""Hardware backends: one interface for the MuJoCo twin and for real drivers (Upkie-style).

Controller code never branches on the backend; the server picks one by a config string
(`make_backend("sim", robot)`). A `hardware` backend implements the same four methods against
real drivers (see docs/hardware.md once written): read joint/wheel encoders and the IMU into a
`RobotState`, write torques, and pace `step()` to the control period.
"""

from __future__ import annotations

from typing import Protocol

import mujoco
import numpy as np

from controllers.errors import all_finite
from controllers.interface import RobotState
from robots import Robot


class BackendError(Exception):
    """Base of backend errors (server package)."""


class SimDivergedError(BackendError):
    def __init__(self, t_s: float, warnings: dict[str, int]):
        super().__init__(f"MuJoCo diverged at t={t_s:.3f}s (warnings {warnings})")
        self.t_s, self.warnings = t_s, warnings


class Backend(Protocol):
    dt_s: float

    def read(self) -> RobotState: ...

    def write(self, tau_nm: np.ndarray) -> None: ...

    def step(self) -> None: ...

    def reset(self) -> None: ...


class SimBackend:
    """The MuJoCo twin: `read` → RobotState in Pinocchio conventions, `write` → actuator ctrl."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.model = robot.mj_model
        # Without this MuJoCo silently resets diverged data; we want to see it (field notes).
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        self.data = robot.make_mj_data()
        self.dt_s = float(self.model.opt.timestep)

    @property
    def t_s(self) -> float:
        return float(self.data.time)

    def read(self) -> RobotState:
        q, v = self.robot.mj_to_pin(self.data.qpos, self.data.qvel)
        return RobotState(self.t_s, q, v)

    def write(self, tau_nm: np.ndarray) -> None:
        self.data.ctrl[:] = tau_nm

    def step(self) -> None:
        mujoco.mj_step(self.model, self.data)
        if (
            not all_finite(self.data.qacc)
            or self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        ):
            raise SimDivergedError(
                self.t_s,
                {"badqacc": int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)},
            )

    def reset(self, qpos: np.ndarray | None = None) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.robot.initial_qpos() if qpos is None else qpos
        mujoco.mj_forward(self.model, self.data)

    def apply_force(self, body: str, force_world_n: np.ndarray) -> None:
        """Set an external force on a body's CoM (world frame); zero to clear."""
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)
        if bid < 0:
            raise BackendError(f"no body {body!r} in {self.robot.name}")
        self.data.xfrc_applied[bid, :3] = force_world_n


def make_backend(kind: str, robot: Robot) -> Backend:
    if kind == "sim":
        return SimBackend(robot)
    raise BackendError(
        f"backend {kind!r} is not available here; known: 'sim'. A 'hardware' backend implements "
        "server.backends.Backend against real drivers (docs/hardware.md)."
    )
