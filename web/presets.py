"""Task-parameter presets as TOML files (diffable, hand-editable).

Layout (one table per task, the MPC table optional):

    robot = "krang"
    [tasks.balance]
    weight = 10.0
    kp = 50.0
    kv = 100.0
    enabled = true
    [mpc]
    horizon_steps = 10
    [mpc.weights]
    theta = 1.0

The UI only writes inside one presets folder and only file names matching PRESET_NAME_PATTERN:
a browser must not be able to choose a path on the server's disk.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from web import WebError

PRESET_NAME_PATTERN = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
TASK_KEYS = ("weight", "kp", "kv", "enabled")


class PresetError(WebError):
    """A preset name or file that cannot be used; the message names the file and the key."""


@dataclass
class Preset:
    robot: str
    tasks: dict[str, dict[str, Any]]
    mpc: dict[str, Any] = field(default_factory=dict)


def preset_path(folder: Path, name: str) -> Path:
    if not PRESET_NAME_PATTERN.fullmatch(name or ""):  # match() with $ lets "x\n" through
        raise PresetError(
            f"preset name {name!r} must match {PRESET_NAME_PATTERN.pattern} (no paths)"
        )
    return Path(folder) / f"{name}.toml"


def list_presets(folder: Path) -> list[str]:
    folder = Path(folder)
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []


def preset_from_snapshot(robot: str, task_params: dict, mpc_params: dict | None) -> Preset:
    """The tunable part of a snapshot: per task weight/kp/kv/enabled, MPC horizon + weights."""
    tasks = {
        name: {k: _plain(v[k]) for k in TASK_KEYS if k in v and v[k] is not None}
        for name, v in sorted(task_params.items())
    }
    mpc: dict[str, Any] = {}
    if mpc_params:
        if mpc_params.get("horizon_steps") is not None:
            mpc["horizon_steps"] = int(mpc_params["horizon_steps"])
        weights = mpc_params.get("weights") or {}
        if weights:
            mpc["weights"] = {k: float(v) for k, v in sorted(weights.items())}
    return Preset(robot, tasks, mpc)


def save_preset(path: Path, preset: Preset) -> Path:
    doc: dict[str, Any] = {"robot": preset.robot, "tasks": preset.tasks}
    if preset.mpc:
        doc["mpc"] = preset.mpc
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".toml.tmp")
    tmp.write_text(tomli_w.dumps(doc))
    tmp.replace(path)  # atomic: a crash never leaves half a preset
    return path


def load_preset(path: Path) -> Preset:
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise PresetError(f"preset {path} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise PresetError(f"preset {path}: {exc}") from exc
    tasks = doc.get("tasks", {})
    if not isinstance(tasks, dict):
        raise PresetError(f"preset {path}: [tasks] must be a table")
    for name, values in tasks.items():
        _check_task(path, name, values)
    mpc = doc.get("mpc", {})
    if not isinstance(mpc, dict):
        raise PresetError(f"preset {path}: [mpc] must be a table")
    return Preset(str(doc.get("robot", "")), tasks, mpc)


def preset_commands(preset: Preset) -> list[Any]:
    """The commands that apply a preset (SetTask per task, then SetMpc): what the UI's "Load
    preset" and `POST /api/presets/{name}/load` submit. Raises pydantic.ValidationError."""
    from server import commands as cmds

    out: list[Any] = [cmds.SetTask(name=name, **values) for name, values in preset.tasks.items()]
    if preset.mpc:
        out.append(cmds.SetMpc(**preset.mpc))
    return out


def _check_task(path: Path, name: str, values: Any) -> None:
    if not isinstance(values, dict):
        raise PresetError(f"preset {path}: tasks.{name} must be a table")
    for key, value in values.items():
        if key not in TASK_KEYS:
            raise PresetError(f"preset {path}: tasks.{name}.{key} is not one of {TASK_KEYS}")
        if key == "enabled":
            if not isinstance(value, bool):
                raise PresetError(f"preset {path}: tasks.{name}.enabled = {value!r} not a bool")
        elif not isinstance(value, int | float) or not math.isfinite(value):
            raise PresetError(f"preset {path}: tasks.{name}.{key} = {value!r} not finite")


def _plain(value: Any) -> Any:
    return value if isinstance(value, bool) else float(value)
