"""Physical limits inside the control hierarchy, sized per robot from its geometry.

Nothing in the paper's hierarchy bounds how far the CoM may lean or the base may pitch: after a
large push the MPC asks for the lean that brakes hardest, and the QP reaches it by pitching the
base until its box hits the floor. Two limits close that gap, both from one figure of the
robot's geometry (`robots.geometry.pitch_room_rad`: how far the initial pose can pitch about
the axle before a non-wheel body comes within `floor_clearance_m` of the floor):

- the high level (MPC and plan) bounds the CoM lean θ to θ_init + that range, capped at
  ±lean_max_rad (forward: lean_forward_max_rad, when lower), with its rate and the control
  θ̈_ref bounded too (`ddp.LeanLimits`, an exterior penalty in the DDP cost);
- the low level bounds the base pitch q1 to q1_init + that range, as the joints' position
  limits are bounded (acceleration bounds of the QP, eq 8's constraints, so they take priority
  over every task).

robot.toml `[limits]` sets the figures (defaults below).
"""

from __future__ import annotations

from dataclasses import dataclass

from controllers import ddp

DEFAULTS = {
    "floor_clearance_m": 0.02,
    "lean_max_rad": 0.6,
    "lean_forward_max_rad": 0.6,
    "lean_rate_max_radps": 30.0,
    "lean_accel_max_radps2": 200.0,
    "limit_weight": 1e7,
    "lean_margin_rad": 0.1,
}


@dataclass(frozen=True)
class PhysicalLimits:
    """The base-pitch bounds of the low level [rad] and the lean limits of the high level."""

    base_pitch_rad: tuple[float, float]
    lean: ddp.LeanLimits
    room_rad: tuple[float, float]  # the geometry's pitch room about the initial pose


def settings(robot) -> dict[str, float]:
    """robot.toml `[limits]` over DEFAULTS."""
    return {**DEFAULTS, **{k: float(v) for k, v in robot.config.get("limits", {}).items()}}


def physical_limits(robot, q1_init_rad: float, theta_init_rad: float) -> PhysicalLimits:
    """The limits of `robot` whose initial pose has base pitch q1_init and CoM lean θ_init."""
    from robots.geometry import pitch_room_rad

    cfg = settings(robot)
    lo, hi = pitch_room_rad(robot, cfg["floor_clearance_m"])
    cap = cfg["lean_max_rad"]
    lean = ddp.LeanLimits(
        theta_lo_rad=max(theta_init_rad + lo, -cap),
        theta_hi_rad=min(theta_init_rad + hi, cap, cfg["lean_forward_max_rad"]),
        theta_dot_max_radps=cfg["lean_rate_max_radps"],
        theta_ddot_max_radps2=cfg["lean_accel_max_radps2"],
        weight=cfg["limit_weight"],
        margin_rad=cfg["lean_margin_rad"],
    )
    return PhysicalLimits((q1_init_rad + lo, q1_init_rad + hi), lean, (lo, hi))
