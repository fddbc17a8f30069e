"""Scenarios are data: robots/<robot>/scenarios/<name>.toml (schema in docs/architecture.md)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field

from controllers.interface import Goal
from robots import ROBOTS_DIR, list_scenarios

KNOWN_KEYS = {"name", "description", "duration_s", "scene", "goal", "push", "success"}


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
            ),
            plan_spin=bool(goal.get("plan_spin", False)),
            pushes=tuple(
                Push(
                    float(p["t_s"]),
                    float(p["duration_s"]),
                    tuple(float(f) for f in p["force_n"]),
                    str(p["body"]),
                )
                for p in raw.get("push", [])
            ),
            success=dict(raw.get("success", {})),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ScenarioError(f"{path}: {exc!r}") from exc
