"""Recovering from a large push: the wheels' torque goes to balance before yaw, the CoM keeps
its distance from the axle, and a robot pushed off its plan plans the goal again."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controllers import wipm
from controllers.errors import DivergenceError
from controllers.hierarchical import REPLAN_FAR_M, REPLAN_OFF_M, REPLAN_REST_S
from controllers.interface import Goal, Targets
from controllers.planning import PLAN_ARRIVAL_M
from robots import load_robot
from server.backends import SimBackend
from server.loop import make_controller
from server.runner import Overrides, simulate
from server.scenarios import Push

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def planned():
    """Krang at rest with a plan to a goal 1 m ahead, the plan's start state and time."""
    robot = load_robot("krang")
    backend = SimBackend(robot)
    ctrl = make_controller(robot, "hierarchical")
    ctrl.reset(backend.read(), Targets(goal=Goal(1.0, 0.0)))
    return ctrl, ctrl.plan_state_at(0.0).copy()


def _at(x0, dx_m=0.0, dy_m=0.0, v_mps=0.0):
    x = x0.copy()
    x[wipm.SP_X0] += dx_m
    x[wipm.SP_Y0] += dy_m
    x[wipm.SP_X_DOT] = v_mps
    return x


def test_the_goal_is_planned_again_only_when_the_robot_is_off_its_plan(planned):
    ctrl, x0 = planned
    t = 5.0  # past the plan's ramp: the plan's point is the goal, at rest
    goal = ctrl.plan_state_at(t)
    ctrl.slow_since_s = None
    on_goal = _at(goal, 0.2 * REPLAN_OFF_M)
    assert not ctrl._off_plan(t, on_goal) and not ctrl._off_plan(t + 1.0, on_goal)
    aside = _at(goal, 0.0, 2.0 * REPLAN_OFF_M)  # at rest beside the goal: only after a while
    ctrl.slow_since_s = None
    assert not ctrl._off_plan(t, aside)
    assert not ctrl._off_plan(t + 0.5 * REPLAN_REST_S, aside)
    assert ctrl._off_plan(t + 1.01 * REPLAN_REST_S, aside)
    heading = goal[wipm.SP_PSI]
    back = -2.0 * REPLAN_FAR_M
    away = _at(goal, back * math.cos(heading), back * math.sin(heading), v_mps=-1.0)
    assert not ctrl._off_plan(t, away)  # still rolling with the push
    assert ctrl._off_plan(t, _at(away, v_mps=+0.5))  # coming back: plan the return
    assert not ctrl._off_plan(ctrl.plan_t0 + 0.5, away)  # not within a second of a plan


@pytest.mark.parametrize("force_n", [1200.0, 1300.0])
def test_a_hard_backward_push_on_the_torso_is_survived_and_the_goal_reached(force_n):
    """The decoupled baseline survives these (it survives 1400 N); before the three changes
    above the hierarchical controller fell from 1000 N (a wheel left the floor, the robot yawed
    and ran back too fast)."""
    push = Push(2.0, 0.2, (-force_n, 0.0, 0.0), "Bracket")
    metrics = simulate("krang", "push", "hierarchical", Overrides(pushes=(push,)))
    assert not metrics["fell"]
    assert metrics["goal_error_m"] <= 0.1, metrics["goal_error_m"]


def test_the_way_back_is_planned_at_the_recovery_speed(planned):
    """A replan after a push plans the way back at robot.toml's recovery_mean_speed_mps when
    set: a shorter ramp than the goal's own speed gives, so the plan is at the goal sooner."""
    ctrl, x0 = planned
    planner = dataclasses.replace(ctrl.planner, recovery_mean_speed_mps=1.5)
    params, goal = ctrl.wipm_params(), Goal(4.0, 0.0)
    trip = planner.plan(params, x0, goal).X
    back = planner.plan(params, x0, goal, recovering=True).X

    def arrival_s(X):
        off = np.hypot(X[:, wipm.SP_X0] - goal.x_m, X[:, wipm.SP_Y0] - goal.y_m)
        return np.argmax(off < 0.1) * 0.01

    assert arrival_s(back) < 0.75 * arrival_s(trip), (arrival_s(back), arrival_s(trip))


# Krang's WIPM state in the middle of a hard brake after a 1373 N forward push (θ -0.58 rad):
# from here the plan's DDP converged to Krang leaning back at the lean limit and accelerating
# away for ever, and the robot followed that plan off 20 m.
MID_BRAKE_STATE = np.array([3.286, -0.416, -0.581, -0.097, -0.375, -0.039, 4.432, -0.247])


def test_a_plan_that_does_not_reach_its_goal_is_refused(planned):
    ctrl, _ = planned
    with pytest.raises(DivergenceError, match="does not reach its goal") as err:
        ctrl.planner.plan(ctrl.wipm_params(), MID_BRAKE_STATE, Goal(0.0, 0.0), recovering=True)
    assert err.value.evidence["off_m"] >= PLAN_ARRIVAL_M


def test_a_failed_replan_keeps_the_plan_it_was_to_replace():
    robot = load_robot("krang")
    backend = SimBackend(robot)
    ctrl = make_controller(robot, "hierarchical")
    goal = Goal(0.0, 0.0)
    ctrl.reset(backend.read(), Targets(goal=goal))
    plan, failures = ctrl.plan, ctrl.counters["plan_failures"]
    ctrl.wipm_state = lambda: MID_BRAKE_STATE.copy()
    ctrl._plan(3.0, goal, recovering=True)
    assert ctrl.plan is plan and ctrl.plan_goal == goal
    assert ctrl.counters["plan_failures"] == failures + 1
    assert not ctrl._off_plan(3.5, MID_BRAKE_STATE)  # tried again only a while later


def test_a_push_beyond_the_baselines_margin_is_survived_and_the_robot_back_in_time():
    """1600 N forward on the torso for 0.2 s: the decoupled baseline falls (it survives up to
    about 1570 N, docs/reproduction.md); the robot rolls ~4 m with it and must be back within
    0.1 m by the scenario's 10 s."""
    push = Push(2.0, 0.2, (1600.0, 0.0, 0.0), "Bracket")
    metrics = simulate("krang", "push", "hierarchical", Overrides(pushes=(push,)))
    assert not metrics["fell"]
    assert metrics["goal_error_m"] <= 0.1, metrics["goal_error_m"]


def test_saturated_wheels_give_balance_their_whole_torque():
    """Both wheels at their limit together while a push saturates τ1 (the yaw waits): the
    asymmetric split of a fixed τ0 cap left one wheel at 90 of its 150 N m."""
    push, taus = Push(2.0, 0.2, (-1300.0, 0.0, 0.0), "Bracket"), []
    robot = load_robot("krang")
    backend = SimBackend(robot)
    ctrl = make_controller(robot, "hierarchical")
    scenario_targets = Targets(goal=Goal(0.0, 0.0))
    ctrl.reset(backend.read(), scenario_targets)
    for _ in range(int(2.5 / backend.dt_s)):
        active = push.t_s <= backend.t_s < push.t_s + push.duration_s
        backend.apply_force(push.body, np.array(push.force_n) if active else np.zeros(3))
        out = ctrl.step(backend.read(), scenario_targets)
        backend.write(out.tau)
        backend.step()
        if 2.05 <= backend.t_s < 2.3:
            taus.append(np.asarray(out.tau)[list(ctrl.wip.act_wheels)])
    taus = np.abs(np.array(taus))
    lim = ctrl.qp.tau_wheel_lim.min()
    both = np.all(taus > 0.99 * lim, axis=1)
    assert both.mean() > 0.8, taus.min(axis=0)
