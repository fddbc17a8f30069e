"""What robot.toml may hold: exactly the keys that some code reads, and their types.

The schema is plain data: a section is a dict of key → `Key(type, doc)` or → a nested section
(a dict). `schema_for(config)` adds the parts that depend on the robot: the hierarchical task
names (from `[frames]`) and the decoupled controller's gain sets (planar or not). `validate`
checks a parsed robot.toml against it and raises `RobotConfigError` naming the file, the
section and the valid names. Types are not coerced: "float" takes an int or a float (never a
bool), "int" only an int, "bool" only true/false.

Who reads what (keep it in step with the code):

- top level, [geometry], [frames], [joints], [actuators], [initial], [scene]: robots/__init__.py
  (`Robot`, `load_robot`), controllers/dynamics.py (`WipModel.from_robot`), server/loop.py and
  server/runner.py, server/stress.py, web/ui.py, robots/geometry.py (`base_body`,
  `wheel_bodies`, `end_effectors`, `gaze_site`, `push_body`, `tray_body`, `cup_body`);
  controllers/hierarchical.py (`tray_ee`: the waiter task).
- [controller.tasks.<name>]: controllers/hierarchical.py `_task_defaults`.
- [controller.decoupled.<name>]: controllers/decoupled.py `_params_default`.
- [controller.mpc]: controllers/hierarchical.py `_mpc_params`.
- [controller.plan]: controllers/planning.py `Planner.from_robot`.
- [limits]: controllers/limits.py `settings` (lean and base-pitch limits of the MPC, the plan
  and the QP).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple


class Key(NamedTuple):
    type: str  # one of TYPE_NAMES
    doc: str
    required: bool = False


# type → how an error message says it
TYPE_NAMES = {
    "str": "a string",
    "bool": "a boolean (true/false)",
    "int": "an integer",
    "float": "a number (int or float)",
    "list[str]": "a list of strings",
    "float[8]": "a list of 8 numbers",
    "table[str]": "a table of strings",
    "table[float]": "a table of numbers",
}

GEOMETRY = {
    "wheel_radius_m": Key("float", "wheel radius R (m): WIPM, odometry, wheel torques", True),
    "track_width_m": Key("float", "distance between the wheels L (m); 3D robots only"),
}

FRAMES = {
    "base_body": Key("str", "MJCF body whose pitch is q1 (CoM, fall detection)", True),
    "wheel_bodies": Key("list[str]", "MJCF wheel bodies (their floor contacts are allowed)", True),
    "wheel_joints": Key("list[str]", "MJCF wheel hinges, left then right", True),
    "end_effectors": Key("table[str]", "task key → MJCF site: tasks ee_<key>_position/orientation"),
    "gaze_site": Key("str", "MJCF site whose +x is the line of sight: the gaze task"),
    "push_body": Key("str", "MJCF body the scenarios' pushes act on"),
    "tray_body": Key("str", "MJCF body removed without a tray (`load_robot(tray=False)`)"),
    "cup_body": Key("str", "MJCF body removed without a cup; not in the Pinocchio model"),
    "tray_ee": Key("str", "the end_effectors key whose site holds the tray: the waiter task"),
}

TASK = {
    "weight": Key("float", "w of eq 8: the task's rows scale by w (0 turns it off)"),
    "kp": Key("float", "proportional gain of the task's reference acceleration (1/s²)"),
    "kv": Key("float", "derivative gain of the task's reference acceleration (1/s)"),
    "enabled": Key("bool", "whether the task is in the QP"),
}

# controllers/decoupled.py reads weight for every gain set, but only the wheel LQR uses it.
DECOUPLED = {
    "joint_pd": {k: TASK[k] for k in ("kp", "kv", "enabled")},
    "wheel_lqr": {
        "weight": Key("float", "scales the LQR state cost"),
        "kp": Key("float", "LQR weight on the x error"),
        "kv": Key("float", "LQR weight on the ẋ error"),
        "enabled": Key("bool", "whether the wheel LQR acts (else zero wheel torque)"),
    },
    "spin_pd": {k: TASK[k] for k in ("kp", "kv", "enabled")},  # 3D robots only
}

MPC = {
    "state_weights": Key("float[8]", "MPC state cost, order [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0]"),
    "terminal_weights": Key("float[8]", "MPC terminal cost, same order"),
    "horizon_steps": Key("int", "MPC horizon N (steps of 10 ms)"),
    "stages_per_tick": Key("int", "DDP stages of one MPC solve run per 1 ms tick"),
}

PLAN = {
    "state_weights": Key("float[8]", "DDP plan state cost, order [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0]"),
    "ramp": Key("bool", "ramp the goal reference in (else the paper's step reference)"),
    "ramp_mean_speed_mps": Key("float", "ramp duration ≥ distance / this speed"),
    "ramp_mean_turn_radps": Key("float", "ramp duration ≥ |Δψ| / this rate"),
    "ramp_min_s": Key("float", "shortest ramp (s)"),
    "recovery_mean_speed_mps": Key(
        "float", "mean speed of the way back after a push the robot rolled with (replan)"
    ),
}

LIMITS = {
    "floor_clearance_m": Key(
        "float",
        "no body but the wheels comes closer to the floor: sizes the base-pitch and lean bounds",
    ),
    "lean_max_rad": Key("float", "cap on |CoM lean θ| in the MPC and the plan"),
    "lean_forward_max_rad": Key("float", "a lower cap on the forward lean (θ > 0), if any"),
    "lean_rate_max_radps": Key("float", "cap on |θ̇|"),
    "lean_accel_max_radps2": Key("float", "cap on |θ̈|"),
    "limit_weight": Key("float", "weight of the limits' exterior penalty"),
    "lean_margin_rad": Key("float", "the lean bounds are tightened by this margin"),
}

SCHEMA: dict[str, Any] = {
    "name": Key("str", "the robot's name (the folder name is what --robot takes)"),
    "mjcf": Key("str", "MJCF file, relative to the robot folder", True),
    "planar": Key("bool", "sagittal-plane robot (slide/hinge root) instead of a free root"),
    "description": Key("str", "one line for humans"),
    "geometry": GEOMETRY,
    "frames": FRAMES,
    "joints": {"body": Key("list[str]", "the actuated body joints q2..qn, in order", True)},
    "actuators": {
        "torque_limit_nm": Key(
            "table[float]", "actuator → |limit| (N·m); must equal the MJCF ctrlrange"
        )
    },
    "initial": {"keyframe": Key("str", "MJCF keyframe the robot starts at (default init)")},
    "scene": {
        "tray": Key("bool", "load the tray by default"),
        "cup": Key("bool", "load the cup by default (needs the tray)"),
    },
    "controller": {"tasks": {}, "decoupled": {}, "mpc": MPC, "plan": PLAN},
    "limits": LIMITS,
}
REQUIRED_SECTIONS = ("geometry", "frames", "joints")


def task_names(frames: dict[str, Any]) -> list[str]:
    """The hierarchical controller's tasks for these frames (`HierarchicalController`)."""
    names = ["com_angle", "com_radius"]
    ees = frames.get("end_effectors", {})
    for key in ees if isinstance(ees, dict) else ():
        names += [f"ee_{key}_position", f"ee_{key}_orientation"]
    names += ["gaze"] if frames.get("gaze_site") else []
    names += ["waiter"] if frames.get("tray_ee") else []
    return names + ["posture", "regularization"]


def schema_for(config: dict[str, Any]) -> dict[str, Any]:
    """SCHEMA with this robot's task names and decoupled gain sets filled in."""
    frames = config.get("frames", {})
    frames = frames if isinstance(frames, dict) else {}
    decoupled = dict(DECOUPLED)
    if config.get("planar", False):
        del decoupled["spin_pd"]  # the planar decoupled controller has no heading loop
    controller = {
        **SCHEMA["controller"],
        "decoupled": decoupled,
        "tasks": {name: TASK for name in task_names(frames)},
    }
    return {**SCHEMA, "controller": controller}


def validate(config: dict[str, Any], path: Path | str) -> None:
    """Raise RobotConfigError listing every problem of `config` (robot.toml at `path`)."""
    from robots import RobotConfigError

    problems = _check_section(config, schema_for(config), ())
    problems += [f"missing section [{s}]" for s in REQUIRED_SECTIONS if s not in config]
    problems += _check_tray_ee(config.get("frames"))
    if problems:
        text = f" {problems[0]}" if len(problems) == 1 else "".join(f"\n  - {p}" for p in problems)
        raise RobotConfigError(f"{path}:{text}")


def _check_tray_ee(frames: Any) -> list[str]:
    """[frames] tray_ee must be a key of [frames] end_effectors."""
    if not isinstance(frames, dict) or not isinstance(frames.get("tray_ee"), str):
        return []
    ees = frames.get("end_effectors", {})
    keys = list(ees) if isinstance(ees, dict) else []
    if frames["tray_ee"] in keys:
        return []
    return [
        f"[frames] tray_ee: {frames['tray_ee']!r} is not an end_effectors key; valid: "
        f"{', '.join(keys) or '(none)'}"
    ]


def _check_section(
    table: dict[str, Any], schema: dict[str, Any], where: tuple[str, ...]
) -> list[str]:
    problems = [_unknown(name, table[name], schema, where) for name in table if name not in schema]
    for name, spec in schema.items():
        if name not in table:
            if isinstance(spec, Key) and spec.required:
                problems.append(f"{_label(where)}: missing key {name} ({spec.doc})")
            continue
        if isinstance(spec, dict):
            problems += _check_subsection(table[name], spec, (*where, name))
        elif (problem := _check_type(table[name], spec.type)) is not None:
            problems.append(
                f"{_label(where)} {name}: expected {TYPE_NAMES[spec.type]}, got {problem}"
            )
    return problems


def _check_subsection(value: Any, schema: dict[str, Any], where: tuple[str, ...]) -> list[str]:
    if not isinstance(value, dict):
        return [f"{_label(where)}: expected a table, got {_show(value)}"]
    return _check_section(value, schema, where)


def _unknown(name: str, value: Any, schema: dict[str, Any], where: tuple[str, ...]) -> str:
    valid = ", ".join(schema) or "(none)"
    if isinstance(value, dict):
        return f"{_label((*where, name))}: unknown section; valid in {_label(where)}: {valid}"
    return f"{_label(where)} {name}: unknown key; valid keys: {valid}"


def _label(where: tuple[str, ...]) -> str:
    return f"[{'.'.join(where)}]" if where else "top level"


def _check_type(value: Any, type_: str) -> str | None:
    """None if `value` is of `type_`, else how the value looks (for the message)."""
    return None if CHECKS[type_](value) else _show(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _show(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


CHECKS = {
    "str": lambda v: isinstance(v, str),
    "bool": lambda v: isinstance(v, bool),
    "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "float": _is_number,
    "list[str]": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
    "float[8]": lambda v: isinstance(v, list) and len(v) == 8 and all(map(_is_number, v)),
    "table[str]": lambda v: isinstance(v, dict) and all(isinstance(x, str) for x in v.values()),
    "table[float]": lambda v: isinstance(v, dict) and all(map(_is_number, v.values())),
}
