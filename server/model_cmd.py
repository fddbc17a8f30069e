"""`wheelie model --robot NAME [--json]`: a robot's figures (issue: foundation, section 5)."""

from __future__ import annotations

import json
import sys

import mujoco
import numpy as np

from controllers.dynamics import WipModel
from controllers.errors import ModelError
from robots import RobotError, engine_agreement, list_robots, load_robot


def add_arguments(parser) -> None:
    parser.add_argument("--robot", required=True, help=f"one of: {', '.join(list_robots())}")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def robot_figures(name: str) -> dict:
    robot = load_robot(name, tray=False, cup=False)  # mass of the robot alone
    scene = load_robot(name, cup=False)
    wip = WipModel.from_robot(scene)
    data = scene.make_mj_data()
    mujoco.mj_forward(scene.mj_model, data)
    base = mujoco.mj_name2id(scene.mj_model, mujoco.mjtObj.mjOBJ_BODY, scene.frames["base_body"])
    return {
        "name": robot.name,
        "n_dof_minimal": wip.n_min,
        "n_actuators": robot.mj_model.nu,
        "actuators": robot.actuator_names,
        "mass_kg": round(robot.pin_mass_kg(), 4),
        "wheel_radius_m": robot.wheel_radius_m,
        "track_width_m": robot.track_width_m,
        "com_height_m": round(float(data.subtree_com[base][2]), 4),
        "torque_limits_nm": dict(
            zip(robot.actuator_names, map(float, robot.torque_limits_nm), strict=True)
        ),
        "mj_pin_max_rel_err": engine_agreement(scene, n_states=100),
    }


def main(args) -> int:
    try:
        figures = robot_figures(args.robot)
    except (RobotError, ModelError) as exc:  # robot.toml / MJCF invalid: message, no traceback
        print(f"wheelie model: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    for key, value in figures.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k} {v:g}" for k, v in value.items())
        elif isinstance(value, list):
            value = ", ".join(value)
        elif isinstance(value, float):
            value = f"{value:.6g}" if not np.isnan(value) else "nan"
        print(f"{key:>20}: {value}")
    return 0
