"""Trajectory generation settings of one robot (III-B-3): DDP weights and the reference ramp.

Both controllers plan through the same `Planner`, so the hierarchical controller and the
decoupled baseline track the same DDP reference.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from controllers import ddp, wipm
from controllers.errors import DivergenceError
from controllers.interface import Goal

PLAN_DT_S = 0.01
PLAN_HORIZON_S = 20.0
# 8-state order [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0]. With a ramped reference the position can be
# weighted much more than with the paper's step reference (the lean is bounded by the ramp's
# acceleration, not by the θ weight): settles the 5 m task in ~6 s with |θ| ~0.1 rad.
RAMPED_STATE_8 = (0.0, 50.0, 500.0, 30.0, 0.1, 0.1, 100.0, 100.0)


# A plan must end within this of its reference's end. From a state far from upright (a replan
# in the middle of a hard brake) the DDP can converge to a local optimum that never comes back:
# Krang leaning at the lean limit and accelerating away, 14 m off after 6 s.
PLAN_ARRIVAL_M = 0.5


@dataclass(frozen=True)
class Planner:
    """DDP weights and the ramp: ramp_s = max(min, distance / v_mean, |Δψ| / ω_mean).
    `weights_8` None: RAMPED_STATE_8 with the ramp, the step reference's `ddp.DEFAULT_STATE_8`
    without it (the paper's reference: the goal from t = 0)."""

    weights_8: tuple[float, ...] | None = None
    ramp: bool = True
    ramp_mean_speed_mps: float = 0.8
    ramp_mean_turn_radps: float = 0.25
    ramp_min_s: float = 2.0
    # The way back to the goal after a push the robot rolled with (`HierarchicalController`'s
    # replan): None, the goal's own speed. Faster than a commanded trip: the robot is meant to
    # be back where it stood within seconds, as the decoupled LQR comes back.
    recovery_mean_speed_mps: float | None = None
    lean: ddp.LeanLimits | None = None  # the plan's lean limits (`ddp.LeanLimits`)

    @classmethod
    def from_robot(cls, robot) -> Planner:
        """robot.toml [controller.plan]: state_weights, ramp, ramp_mean_speed_mps, ..."""
        cfg = robot.config.get("controller", {}).get("plan", {})
        base = cls()
        return cls(
            weights_8=(
                tuple(float(v) for v in cfg["state_weights"]) if "state_weights" in cfg else None
            ),
            ramp=bool(cfg.get("ramp", base.ramp)),
            ramp_mean_speed_mps=float(cfg.get("ramp_mean_speed_mps", base.ramp_mean_speed_mps)),
            ramp_mean_turn_radps=float(cfg.get("ramp_mean_turn_radps", base.ramp_mean_turn_radps)),
            ramp_min_s=float(cfg.get("ramp_min_s", base.ramp_min_s)),
            recovery_mean_speed_mps=(
                float(cfg["recovery_mean_speed_mps"]) if "recovery_mean_speed_mps" in cfg else None
            ),
        )

    def weights(self, spatial: bool) -> ddp.PlanWeights:
        default = ddp.PlanWeights.default(spatial)
        w8 = self.weights_8 or (RAMPED_STATE_8 if self.ramp else ddp.DEFAULT_STATE_8)
        state = tuple(w8) if spatial else tuple(w8[i] for i in ddp.PLANAR_FROM_SPATIAL)
        return ddp.PlanWeights(state, default.control, default.terminal)

    def ramp_s(self, x0: np.ndarray, goal: Goal) -> float | None:
        if not self.ramp:
            return None
        if wipm.is_spatial(x0):
            dist = math.hypot(goal.x_m - x0[wipm.SP_X0], goal.y_m - x0[wipm.SP_Y0])
            turn = 0.0 if goal.heading_rad is None else abs(goal.heading_rad - x0[wipm.SP_PSI])
        else:
            dist, turn = abs(goal.x_m - x0[wipm.PL_X]), 0.0
        speed = goal.mean_speed_mps or self.ramp_mean_speed_mps
        return max(self.ramp_min_s, dist / speed, turn / self.ramp_mean_turn_radps)

    def plan(
        self, params: wipm.WipmParams, x0: np.ndarray, goal: Goal, recovering: bool = False
    ) -> ddp.DdpResult:
        """The DDP reference trajectory from x0 to the goal (raises ControllerError);
        recovering: back to it after a disturbance, at `recovery_mean_speed_mps` when set."""
        if recovering and self.recovery_mean_speed_mps is not None:
            goal = dataclasses.replace(goal, mean_speed_mps=self.recovery_mean_speed_mps)
        pb = self.problem(params, x0, goal)
        return _arriving(ddp.solve_plan(pb), pb.X_ref[-1])

    def problem(
        self, params: wipm.WipmParams, x0: np.ndarray, goal: Goal, t_f: float = PLAN_HORIZON_S
    ) -> ddp.PlanProblem:
        """The optimal-control problem `plan` solves (over t_f: benchmarks shorten it)."""
        return ddp.plan_problem(
            params,
            x0,
            goal,
            t_f,
            PLAN_DT_S,
            self.weights(wipm.is_spatial(x0)),
            self.ramp_s(x0, goal),
            self.lean,
        )


def _arriving(res: ddp.DdpResult, ref_end: np.ndarray) -> ddp.DdpResult:
    """res, or DivergenceError when its last state is PLAN_ARRIVAL_M or more from ref_end."""
    end = res.X[-1]
    if wipm.is_spatial(end):
        off = math.hypot(*(end[i] - ref_end[i] for i in (wipm.SP_X0, wipm.SP_Y0)))
    else:
        off = abs(end[wipm.PL_X] - ref_end[wipm.PL_X])
    if not off < PLAN_ARRIVAL_M:
        raise DivergenceError(
            "the plan does not reach its goal", off_m=off, end=end.tolist(), goal=ref_end.tolist()
        )
    return res
