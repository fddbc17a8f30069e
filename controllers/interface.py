"""Types exchanged between the controllers and whoever runs them (server, bridge, tests).

See docs/architecture.md. All arrays are SI; `RobotState` uses Pinocchio's conventions.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass
class RobotState:
    """A measurement of the robot: time [s], Pinocchio configuration q and velocity v."""

    t_s: float
    q: np.ndarray
    v: np.ndarray


@dataclass
class Goal:
    """Ground goal in the world frame. `heading_rad` None: keep the heading (planar planning).
    `mean_speed_mps` None: the planner's own mean speed along its reference ramp."""

    x_m: float
    y_m: float = 0.0
    heading_rad: float | None = None
    mean_speed_mps: float | None = None


@dataclass
class Drive:
    """Teleop velocity command: forward speed [m/s] and turn rate [rad/s]. (0, 0) = hold."""

    v_mps: float = 0.0
    omega_radps: float = 0.0


@dataclass
class PoseTarget:
    """End-effector target in the heading frame: position [m] and rotation matrix."""

    position_m: np.ndarray
    rotation: np.ndarray


@dataclass
class Targets:
    """What the operator asks for. Exactly one of goal / drive drives the wheels (drive wins)."""

    goal: Goal | None = None
    drive: Drive | None = None
    ee: dict[str, PoseTarget] = field(default_factory=dict)  # missing: hold the initial pose
    gaze_point_world_m: np.ndarray | None = None


@dataclass(frozen=True)
class TaskParams:
    """Live-tunable parameters of one task of the low-level QP (eq 8, 16). Immutable: a change
    is a new object (`dataclasses.replace`) put in the controller's `task_params`, so that the
    QP keeps the gains it derived from the last ones until they differ (by value)."""

    weight: float
    kp: float = 0.0
    kv: float = 0.0
    enabled: bool = True


@dataclass
class ControlOutput:
    tau: np.ndarray  # actuator torques, MJCF actuator order, clamped to limits [N·m]
    diagnostics: Mapping[str, Any]  # a dict, or a LazyDiagnostics


class LazyDiagnostics(Mapping):
    """A tick's diagnostics, built into a dict by `build(*snapshot)` when first read.

    Most ticks' diagnostics are never read (recorders, monitors and telemetry sample them at
    100 Hz or less), and building them every tick cost ~10 % of a Krang tick. `snapshot` must
    hold copies of whatever the next tick overwrites, so that a late read sees this tick."""

    __slots__ = ("_build", "_snapshot", "_dict")

    def __init__(self, build: Callable[..., dict[str, Any]], *snapshot: Any):
        self._build, self._snapshot = build, snapshot
        self._dict: dict[str, Any] | None = None

    def _built(self) -> dict[str, Any]:
        # Readers may be other threads (the API's snapshots): two of them may both build it,
        # equally; the snapshot is kept (not cleared) so that neither finds it gone.
        if self._dict is None:
            self._dict = self._build(*self._snapshot)
        return self._dict

    def __getitem__(self, key: str) -> Any:
        return self._built()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._built())

    def __len__(self) -> int:
        return len(self._built())

    def __repr__(self) -> str:
        return f"LazyDiagnostics({self._built()!r})"

    def __reduce__(self):  # copies and pickles are of the dict, not of the controller it reads
        return dict, (self._built(),)


class Controller(Protocol):
    task_params: dict[str, TaskParams]

    def reset(self, state: RobotState, targets: Targets) -> None: ...

    def step(self, state: RobotState, targets: Targets) -> ControlOutput: ...
