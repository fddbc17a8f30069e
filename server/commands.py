"""The one command path: validated commands that the UI, the HTTP API and the Zenoh bridge build.

Every client builds one of these objects and hands it to `loop.submit(cmd)`; nothing else touches
the controller or the sim (docs/architecture.md, "Server command path"). Validation happens here,
at construction: only finite floats (pydantic's `float` accepts NaN/∞ by default — field notes),
range checks, no unknown fields, and no coercion (strict mode): `true` or `"0.3"` where a number
is expected is an error, not 1.0 / 0.3 (an integer for a float field is fine; JSON arrays still
fill the tuple fields). `SetMpc.weights` entries that name a known MPC setting (horizon_steps,
max_iter, ...) get that setting's range. A `pydantic.ValidationError` names the field (`loc`)
and the value (`input`); `describe_error` turns it into one readable line.

What the models cannot know (task names, end-effector names, body names, MPC parameter names) is
checked by the loop when it drains its mailbox: such commands are rejected and counted there.

`parse_command("set_drive", {"v": 0.3, "omega": 0.0})` builds a command from a type name (used by
transports that carry the type beside the payload, e.g. the Zenoh bridge).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator

NAME_PATTERN = r"^[A-Za-z0-9_.\-]{1,64}$"
Name = Annotated[str, Field(pattern=NAME_PATTERN, description="an identifier, 1-64 chars")]

MAX_DRIVE_V_MPS = 1.5
MAX_DRIVE_OMEGA_RADPS = 1.5
MAX_PUSH_FORCE_N = 1000.0
MAX_PUSH_DURATION_S = 2.0
MIN_SPEED, MAX_SPEED = 0.05, 10.0
MAX_GOAL_DISTANCE_M = 1000.0
MAX_EE_OFFSET_M = 5.0  # end-effector targets in the heading frame: well beyond any arm's reach
MAX_GAZE_DISTANCE_M = 1000.0
MAX_GAIN = 1e6
MAX_STEP_TICKS = 100_000
MAX_HORIZON_STEPS = 500  # 5 s of 10 ms steps; a longer horizon stalls the 10 ms MPC period


class _Command(BaseModel):
    """Base: immutable, finite floats only, unknown fields rejected, no type coercion."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)

    @classmethod
    def type_name(cls) -> str:
        return COMMAND_NAMES[cls]


# Strict(False) on the tuple only: a JSON array (a list) fills it; its items stay strict floats.
Vec3 = Annotated[tuple[float, float, float], Strict(False)]


def _check_norm(name: str, vec: Vec3, limit: float) -> Vec3:
    norm = math.sqrt(sum(c * c for c in vec))
    if norm > limit:
        raise ValueError(f"|{name}| = {norm:.6g} exceeds {limit:g}")
    return vec


def _check_each(name: str, vec: Vec3, limit: float) -> Vec3:
    for i, c in enumerate(vec):
        if abs(c) > limit:
            raise ValueError(f"{name}[{i}] = {c!r} outside [-{limit:g}, {limit:g}]")
    return vec


# --- controller targets and parameters ------------------------------------------------------
class SetTask(_Command):
    """Live parameters of one low-level QP task (paper eq 8/16): weight, PD gains, on/off."""

    name: Name
    weight: float | None = Field(None, ge=0.0, le=MAX_GAIN)
    kp: float | None = Field(None, ge=0.0, le=MAX_GAIN)
    kv: float | None = Field(None, ge=0.0, le=MAX_GAIN)
    enabled: bool | None = None


class SetGoal(_Command):
    """Ground goal in the world frame [m, m, rad]. `heading` None: keep the heading."""

    x: float = Field(ge=-MAX_GOAL_DISTANCE_M, le=MAX_GOAL_DISTANCE_M)
    y: float = Field(0.0, ge=-MAX_GOAL_DISTANCE_M, le=MAX_GOAL_DISTANCE_M)
    heading: float | None = Field(None, ge=-4 * math.pi, le=4 * math.pi)


class SetEeTarget(_Command):
    """End-effector target in the heading frame: position [m] and roll-pitch-yaw [rad]."""

    name: Name
    position: Vec3
    rpy: Vec3 = (0.0, 0.0, 0.0)

    @field_validator("position")
    @classmethod
    def _position_in_range(cls, v: Vec3) -> Vec3:
        return _check_each("position", v, MAX_EE_OFFSET_M)

    @field_validator("rpy")
    @classmethod
    def _rpy_in_range(cls, v: Vec3) -> Vec3:
        return _check_each("rpy", v, 2 * math.pi)


class SetGaze(_Command):
    """A world point [m] the gaze site's +x axis should look at."""

    point: Vec3

    @field_validator("point")
    @classmethod
    def _point_in_range(cls, v: Vec3) -> Vec3:
        return _check_each("point", v, MAX_GAZE_DISTANCE_M)


class SetDrive(_Command):
    """Teleop: forward speed [m/s] and turn rate [rad/s]; (0, 0) holds position. Like Zenoh
    `cmd/drive`."""

    v: float = Field(ge=-MAX_DRIVE_V_MPS, le=MAX_DRIVE_V_MPS)
    omega: float = Field(0.0, ge=-MAX_DRIVE_OMEGA_RADPS, le=MAX_DRIVE_OMEGA_RADPS)


class ClearDrive(_Command):
    """Stop teleop: the wheels follow the ground goal again."""


Weight = Annotated[float, Field(ge=0.0, le=MAX_GAIN)]

# `weights` entries that name a setting of controllers.mpc.MpcParams rather than a cost weight:
# name -> (integer?, min, max). The same range as the top-level field where there is one, so that
# `{"weights": {"horizon_steps": 0}}` cannot do what `{"horizon_steps": 0}` may not.
MPC_SETTING_RANGES: dict[str, tuple[bool, float, float]] = {
    "horizon_steps": (True, 1, MAX_HORIZON_STEPS),
    "max_iter": (True, 1, 50),  # DDP iterations per re-solve
    "stages_per_tick": (True, 0, 1000),
    "tol_rel": (False, 0.0, 1.0),
}
MPC_FIXED = {"dt": "dt is fixed by the MPC period; not tunable", "lean": "lean is not tunable"}


class SetMpc(_Command):
    """MPC parameters (paper eq 4/7): horizon in 10 ms steps and named cost weights, written as
    attributes of `controller.mpc_params`; unknown weight names are rejected by the loop (and by
    the API against the live controller's names)."""

    horizon_steps: int | None = Field(None, ge=1, le=MAX_HORIZON_STEPS)
    weights: dict[Name, Weight | Annotated[list[Weight], Field(max_length=64)]] = Field(
        default_factory=dict,
        max_length=32,
        description="name -> scalar, or a list for a diagonal (same length as the current one); "
        f"settings have their own range: {MPC_SETTING_RANGES}; {sorted(MPC_FIXED)} are fixed",
    )

    @field_validator("weights")
    @classmethod
    def _settings_in_range(cls, weights: dict[str, Any]) -> dict[str, Any]:
        for name, value in weights.items():
            if name in MPC_FIXED:
                raise ValueError(MPC_FIXED[name])
            if name in MPC_SETTING_RANGES:
                _check_setting(name, value, *MPC_SETTING_RANGES[name])
        return weights


def _check_setting(name: str, value: Any, integer: bool, lo: float, hi: float) -> None:
    """A scalar MPC setting within [lo, hi]; an integer one may come as 3.0 (the UI sends
    floats) but not 3.5."""
    if isinstance(value, list):
        raise ValueError(f"{name} is a scalar; got a list")
    if integer and value != int(value):
        raise ValueError(f"{name} = {value!r} is not an integer")
    if not lo <= value <= hi:
        raise ValueError(f"{name} = {value!r} outside [{lo:g}, {hi:g}]")


# --- sim control ----------------------------------------------------------------------------
class Reset(_Command):
    """Back to the initial keyframe; the controller replans (controller.reset)."""


class Pause(_Command):
    pass


class Resume(_Command):
    pass


class Step(_Command):
    """Advance n ticks (1 ms each) while paused."""

    n: int = Field(1, ge=1, le=MAX_STEP_TICKS)


class SetSpeed(_Command):
    """Sim time per wall time."""

    factor: float = Field(ge=MIN_SPEED, le=MAX_SPEED)


class Push(_Command):
    """External force [N, world frame] on a body's CoM for duration_s."""

    body: Name
    force: Vec3
    duration_s: float = Field(gt=0.0, le=MAX_PUSH_DURATION_S)

    @field_validator("force")
    @classmethod
    def _force_in_range(cls, v: Vec3) -> Vec3:
        return _check_norm("force", v, MAX_PUSH_FORCE_N)


class SetController(_Command):
    kind: Literal["hierarchical", "decoupled"]


class SetCompare(_Command):
    """Run the decoupled controller in a second sim from the same state (a ghost)."""

    enabled: bool


class LoadScenario(_Command):
    """Switch robot and scenario (robots/<robot>/scenarios/<scenario>.toml; None: a free session
    holding position). The loop rebuilds robot, backend and controller between ticks; names the
    model cannot know (which robots and scenarios exist) are checked by the loop and the API."""

    robot: Name
    scenario: Name | None = None


class Seek(_Command):
    """Replay only: jump to recording time t_s."""

    t_s: float = Field(ge=0.0, le=1e7)


Command = (
    SetTask
    | SetGoal
    | SetEeTarget
    | SetGaze
    | SetDrive
    | ClearDrive
    | SetMpc
    | Reset
    | Pause
    | Resume
    | Step
    | SetSpeed
    | Push
    | SetController
    | SetCompare
    | LoadScenario
    | Seek
)

COMMAND_TYPES: dict[str, type[Command]] = {
    "set_task": SetTask,
    "set_goal": SetGoal,
    "set_ee_target": SetEeTarget,
    "set_gaze": SetGaze,
    "set_drive": SetDrive,
    "clear_drive": ClearDrive,
    "set_mpc": SetMpc,
    "reset": Reset,
    "pause": Pause,
    "resume": Resume,
    "step": Step,
    "set_speed": SetSpeed,
    "push": Push,
    "set_controller": SetController,
    "set_compare": SetCompare,
    "load_scenario": LoadScenario,
    "seek": Seek,
}
COMMAND_NAMES: dict[type[_Command], str] = {cls: name for name, cls in COMMAND_TYPES.items()}


class UnknownCommandError(ValueError):
    def __init__(self, type_name: str):
        super().__init__(
            f"unknown command type {type_name!r}; known: {', '.join(sorted(COMMAND_TYPES))}"
        )
        self.type_name = type_name


def parse_command(type_name: str, payload: dict[str, Any]) -> Command:
    """Build a command from its type name and a dict; raises UnknownCommandError or
    pydantic.ValidationError (see `describe_error`)."""
    cls = COMMAND_TYPES.get(type_name)
    if cls is None:
        raise UnknownCommandError(type_name)
    return cls.model_validate(payload)


def describe_error(exc: ValidationError) -> str:
    """One line per problem: `field=value: message`."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ())) or "(body)"
        parts.append(f"{loc}={err.get('input')!r}: {err.get('msg')}")
    return "; ".join(parts)


def command_to_dict(cmd: _Command) -> dict[str, Any]:
    """`{"type": ..., **fields}` — JSON-able (recordings, logs)."""
    return {"type": cmd.type_name(), **cmd.model_dump(mode="json")}
