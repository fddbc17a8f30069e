"""Scenarios are data: robots/<robot>/scenarios/<name>.toml (schema in docs/architecture.md)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace

from controllers.interface import Goal
from robots import ROBOTS_DIR, list_scenarios

KNOWN_KEYS = {"name", "description", "duration_s", "scene", "goal", "push", "success", "tasks"}
TASK_KEYS = {"weight": float, "kp": float, "kv": float, "enabled": bool}


class ScenarioError(Exception):
    """A scenario file is missing or malformed; the message names the file and key."""


@dataclass(frozen=True)
class Push:
    t_s: float
    duration_s: float
    force_n: tuple[float, float, float]
    body: str


@dataclass(frozen=True)
class Scenario:
    robot: str
    name: str
    description: str
    duration_s: float
    tray: bool
    cup: bool
    goal: Goal
    plan_spin: bool
    pushes: tuple[Push, ...] = ()
    success: dict = field(default_factory=dict)
    tasks: dict = field(default_factory=dict)  # task name -> {weight, kp, kv, enabled}

    def apply_tasks(self, controller) -> None:
        """The scenario's `[tasks.<name>]` settings over the controller's task parameters
        (robot.toml's), e.g. cup-tray's waiter task, set as the API's task edits set them
        (new TaskParams in `controller.task_params`). The names are the hierarchical
        controller's tasks (checked when the scenario is loaded); a controller without them
        (the decoupled baseline) keeps its own."""
        params = getattr(controller, "task_params", None)
        for name, cfg in self.tasks.items():
            if params is not None and name in params:
                params[name] = replace(params[name], **cfg)


def _tasks(table: dict, path, robot: str) -> dict:
    """`[tasks.<name>]` tables: tasks of the robot's hierarchical controller, known keys of the
    right type (no coercion: a bool is no number, a number no bool)."""
    out = {}
    names = _task_names(robot) if table else []
    for name, cfg in table.items():
        if name not in names:
            raise ScenarioError(
                f"{path}: [tasks.{name}]: no such task of {robot}; tasks: {', '.join(names)}"
            )
        if not isinstance(cfg, dict):
            raise ScenarioError(f"{path}: [tasks.{name}] must be a table")
        for key, value in cfg.items():
            kind = TASK_KEYS.get(key)
            if kind is None:
                raise ScenarioError(
                    f"{path}: [tasks.{name}] unknown key {key!r}; valid: {', '.join(TASK_KEYS)}"
                )
            ok = (
                isinstance(value, bool)
                if kind is bool
                else isinstance(value, int | float) and not isinstance(value, bool)
            )
            if not ok:
                raise ScenarioError(
                    f"{path}: [tasks.{name}] {key} must be {kind.__name__}, not {value!r}"
                )
        out[name] = {k: (float(v) if TASK_KEYS[k] is float else v) for k, v in cfg.items()}
    return out


def _task_names(robot: str) -> list[str]:
    from robots import read_config, schema

    return schema.task_names(read_config(ROBOTS_DIR / robot / "robot.toml")["frames"])


def _vec3(v) -> tuple[float, float, float]:
    """Three numbers (ValueError for another count: load_scenario's ScenarioError)."""
    x, y, z = v
    return float(x), float(y), float(z)


def _positive(table: dict, key: str, path) -> float | None:
    """An optional positive number of `table` (no coercion of strings or booleans)."""
    if key not in table:
        return None
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise ScenarioError(f"{path}: [goal] {key} must be a positive number, not {value!r}")
    return float(value)


def load_scenario(robot: str, name: str) -> Scenario:
    path = ROBOTS_DIR / robot / "scenarios" / f"{name}.toml"
    if not path.is_file():
        raise ScenarioError(
            f"no scenario {name!r} for robot {robot!r}; known: "
            f"{', '.join(list_scenarios(robot)) or '(none)'}"
        )
    raw = tomllib.loads(path.read_text())
    unknown = set(raw) - KNOWN_KEYS
    if unknown:
        raise ScenarioError(f"{path}: unknown keys {sorted(unknown)}")
    try:
        goal = raw["goal"]
        scene = raw.get("scene", {})
        return Scenario(
            robot=robot,
            name=raw.get("name", name),
            description=raw.get("description", ""),
            duration_s=float(raw["duration_s"]),
            tray=bool(scene.get("tray", True)),
            cup=bool(scene.get("cup", False)),
            goal=Goal(
                float(goal["x_m"]),
                float(goal.get("y_m", 0.0)),
                None if "heading_rad" not in goal else float(goal["heading_rad"]),
                _positive(goal, "mean_speed_mps", path),
            ),
            plan_spin=bool(goal.get("plan_spin", False)),
            pushes=tuple(
                Push(
                    float(p["t_s"]),
                    float(p["duration_s"]),
                    _vec3(p["force_n"]),
                    str(p["body"]),
                )
                for p in raw.get("push", [])
            ),
            success=dict(raw.get("success", {})),
            tasks=_tasks(raw.get("tasks", {}), path, robot),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ScenarioError(f"{path}: {exc!r}") from exc
