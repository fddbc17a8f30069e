"""Pitch room of a robot's initial pose: how far the whole pose can pitch about the wheel axle
before a body other than the wheels comes within a clearance of the floor.

The controllers size their physical limits from it (robot.toml `[limits] floor_clearance_m`):
the low-level QP bounds the base pitch q1 to the initial q1 plus this range, and the MPC and
the plan bound the CoM lean θ to the initial θ plus the same range (a rigid pitch of the pose
moves the CoM angle by the same amount). Only geoms that can collide with the floor count
(visual geoms such as wheel rims do not), as in the fall detector.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

SEARCH_MAX_RAD = 1.2  # beyond this a WIP humanoid has fallen (|θ| > 1 rad) anyway
SEARCH_STEP_RAD = 0.005


def pitch_room_rad(robot, clearance_m: float) -> tuple[float, float]:
    """(δ_lo <= 0, δ_hi >= 0): the pitch offsets of the initial pose about the axle (positive
    leans forward, +x) within which every collidable non-wheel geom of the robot stays at
    least `clearance_m` above the floor; ±SEARCH_MAX_RAD where nothing comes that close."""
    from robots import RobotConfigError

    m = robot.mj_model
    d = mujoco.MjData(m)
    q0 = robot.initial_qpos()
    geoms, floors = _robot_geoms(robot), _floor_geoms(m)
    _pitched(m, d, q0, robot, 0.0)
    at_rest_m = _min_floor_distance(m, d, geoms, floors)
    if at_rest_m < clearance_m:
        raise RobotConfigError(
            f"robots/{robot.name}/robot.toml [limits] floor_clearance_m = {clearance_m} m: the "
            f"initial pose is only {at_rest_m:.4f} m above the floor; use a smaller clearance"
        )
    return (
        _first_contact(m, d, q0, robot, geoms, floors, clearance_m, -1.0),
        _first_contact(m, d, q0, robot, geoms, floors, clearance_m, 1.0),
    )


def _first_contact(m, d, q0, robot, geoms, floors, clearance_m, sign) -> float:
    delta = 0.0
    while delta < SEARCH_MAX_RAD:
        nxt = delta + SEARCH_STEP_RAD
        _pitched(m, d, q0, robot, sign * nxt)
        if _min_floor_distance(m, d, geoms, floors) < clearance_m:
            return sign * delta
        delta = nxt
    return sign * SEARCH_MAX_RAD


def _pitched(m, d, q0, robot, delta: float) -> None:
    """d = the initial pose pitched by delta about the axle (the base body's origin)."""
    d.qpos[:] = q0
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.frames["base_body"])
    first = int(m.body_jntadr[base])
    for j in range(first, first + int(m.body_jntnum[base])):
        adr = int(m.jnt_qposadr[j])
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:  # about world y (the pose faces +x)
            turn = np.array([math.cos(delta / 2), 0.0, math.sin(delta / 2), 0.0])
            out = np.empty(4)
            mujoco.mju_mulQuat(out, turn, q0[adr + 3 : adr + 7])
            d.qpos[adr + 3 : adr + 7] = out
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:  # a planar root's pitch
            d.qpos[adr] = q0[adr] + delta
    mujoco.mj_kinematics(m, d)


def _min_floor_distance(m, d, geoms, floors) -> float:
    fromto = np.zeros(6)
    return min(mujoco.mj_geomDistance(m, d, g, f, 1.0, fromto) for g in geoms for f in floors)


def _floor_geoms(m) -> list[int]:
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] == 0]


def robot_nonwheel_geoms(robot) -> np.ndarray:
    """Mask over the MjModel's geoms: those of the robot's tree but not of its wheels (the
    bodies whose floor contact is a fall: the fall detector's set too)."""
    m = robot.mj_model
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.frames["base_body"])
    wheels = [
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in robot.frames["wheel_bodies"]
    ]
    body = m.geom_bodyid
    return (m.body_rootid[body] == m.body_rootid[base]) & ~np.isin(body, wheels)


def _robot_geoms(robot) -> list[int]:
    """`robot_nonwheel_geoms` that can collide with the floor (not visual geoms)."""
    m = robot.mj_model
    floors = _floor_geoms(m)
    return [int(g) for g in np.flatnonzero(robot_nonwheel_geoms(robot)) if _collides(m, g, floors)]


def _collides(m, g: int, floors: list[int]) -> bool:
    return any(
        (m.geom_contype[g] & m.geom_conaffinity[f]) or (m.geom_conaffinity[g] & m.geom_contype[f])
        for f in floors
    )
