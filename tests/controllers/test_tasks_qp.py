"""Tasks (eq 16) against finite differences, and properties of the weighted QP (eq 8) and of the
hierarchical controller's step."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from controllers.dynamics import WipModel
from controllers.hierarchical import HierarchicalController
from controllers.interface import RobotState, Targets, TaskParams
from controllers.tasks import (
    ComAngleTask,
    ComRadiusTask,
    EeOrientationTask,
    EePositionTask,
    GazeTask,
    PostureTask,
)
from robots import load_robot

EPS = 1e-6


@pytest.fixture(scope="module", params=["wip7", "krang"])
def robot(request):
    return load_robot(request.param, cup=False)


def _state(robot, rng, moving=True):
    data = robot.make_mj_data()
    q, v = robot.mj_to_pin(data.qpos, data.qvel)
    wip = WipModel.from_robot(robot)
    q[list(wip.iq_body)] += rng.uniform(-0.2, 0.2, len(wip.iq_body))
    qd_min = rng.normal(size=wip.n_min) if moving else np.zeros(wip.n_min)
    psi, q1 = wip.heading_pitch_from_q(q)
    return wip, q, wip.transform_jacobian(q1) @ qd_min


def _tasks(wip, robot):
    tasks = [ComAngleTask(), ComRadiusTask(), PostureTask(wip)]
    for key, site in robot.frames["end_effectors"].items():
        tasks += [EePositionTask(wip, site, f"{key}_pos"), EeOrientationTask(wip, site, key)]
    if robot.frames.get("gaze_site"):
        tasks.append(GazeTask(wip, robot.frames["gaze_site"]))
    return tasks


def _value(task, wip, data):
    """A task's current value whose time derivative is J q̇ (error up to constant targets)."""
    t = task.terms(wip, data)
    if isinstance(task, EeOrientationTask | GazeTask):
        return task._frame(wip, data)[3][:3, :3].copy()
    return t.error.copy()


def _rate(task, a, b):
    if isinstance(a, np.ndarray) and a.shape == (3, 3):
        omega = pin.log3(b @ a.T) / (2 * EPS)  # world-frame angular velocity
        if isinstance(task, GazeTask):
            return omega  # compared after projection below
        return omega
    return (b - a) / (2 * EPS)


def test_task_jacobians_and_drifts_match_finite_differences(robot):
    """J q̇ = d/dt(task) and J̇ q̇ = d/dt(J) q̇ along a motion with constant body rates."""
    rng = np.random.default_rng(0)
    wip, q, v = _state(robot, rng)
    data, plus, minus = wip.create_data(), wip.create_data(), wip.create_data()
    wip.compute(data, q, v)
    v_body = data.v_body_pin  # the heading-frame motion the tasks see
    for task in _tasks(wip, robot):
        terms = task.terms(wip, data)
        qd_body = data.qd_min[wip.n_wheel_coords :]
        for d_, sign in ((plus, 1.0), (minus, -1.0)):
            q_eps = pin.integrate(wip.pin_model, data.q_h, sign * EPS * v_body)
            wip.compute(d_, q_eps, v_body)
        rate = _rate(task, _value(task, wip, minus), _value(task, wip, plus))
        J_qd = terms.J @ qd_body
        if isinstance(task, GazeTask):
            axis = data.frame_pose[task.slot][:3, 0]
            rate = (np.eye(3) - np.outer(axis, axis)) @ rate
        np.testing.assert_allclose(J_qd, rate, rtol=1e-4, atol=1e-6, err_msg=task.name)
        J_dot_qd = (task.terms(wip, plus).J - task.terms(wip, minus).J) @ qd_body / (2 * EPS)
        if not isinstance(task, GazeTask):  # gaze's projector moves too; its drift is approximate
            np.testing.assert_allclose(
                terms.drift, J_dot_qd, rtol=1e-3, atol=1e-5, err_msg=task.name
            )


def _controller_at_rest(robot):
    ctrl = HierarchicalController(robot)
    data = robot.make_mj_data()
    q, v = robot.mj_to_pin(data.qpos, np.zeros_like(data.qvel))
    state = RobotState(0.0, q, v)
    ctrl.reset(state, Targets())
    return ctrl, state


def test_zero_error_gives_zero_command(robot):
    """At rest on the held pose every task's error is zero: q̈ = 0, and Γ is the pure
    gravity compensation p of eq 7 (the command adds nothing to holding still)."""
    ctrl, state = _controller_at_rest(robot)
    ctrl.wip.compute(ctrl.data, state.q, state.v)
    ctrl.tasks["com_angle"].set_reference(ctrl.data.theta, 0.0, 0.0)
    tasks = [(t, ctrl.task_params[n]) for n, t in ctrl.tasks.items()]
    problem = ctrl.qp.build(ctrl.data, tasks, 0.0)
    sol = ctrl.qp.solve(problem)
    assert np.abs(sol.qdd).max() < 1e-5
    np.testing.assert_allclose(sol.gamma, problem.p, atol=1e-3 * np.abs(problem.p).max())


def test_torque_limits_hold_under_an_impossible_demand(robot):
    ctrl, state = _controller_at_rest(robot)
    ctrl.wip.compute(ctrl.data, state.q, state.v)
    ctrl.tasks["com_angle"].set_reference(ctrl.data.theta, 0.0, 500.0)  # absurd θ̈
    tasks = [(t, ctrl.task_params[n]) for n, t in ctrl.tasks.items()]
    problem = ctrl.qp.build(ctrl.data, tasks, 0.0)
    sol = ctrl.qp.solve(problem)
    assert sol.status == "solved"
    limits = ctrl.wip.torque_limits_nm
    assert np.all(np.abs(sol.tau) <= limits * (1 + 1e-6))
    assert ctrl.qp.active_limits(sol.tau, robot.actuator_names)


def test_weights_change_between_ticks_without_rebuilding(robot):
    ctrl, state = _controller_at_rest(robot)
    state.v = state.v.copy()
    solver_before = None
    out1 = ctrl.step(state, Targets())
    solver_before = ctrl.qp.solver
    ctrl.task_params["posture"] = TaskParams(weight=0.0)
    ctrl.task_params["com_angle"] = replace(ctrl.task_params["com_angle"], enabled=False)
    out2 = ctrl.step(RobotState(0.001, state.q, state.v), Targets())
    assert ctrl.qp.solver is solver_before
    assert "posture" not in out2.diagnostics["task_residuals"]
    assert "com_angle" not in out2.diagnostics["task_residuals"]
    assert "posture" in out1.diagnostics["task_residuals"]


def test_step_never_raises_and_reports_bad_state(robot):
    ctrl, state = _controller_at_rest(robot)
    bad = RobotState(0.0, state.q.copy(), state.v.copy())
    bad.v[0] = np.nan
    out = ctrl.step(bad, Targets())
    assert np.all(np.isfinite(out.tau))
    assert out.diagnostics["qp_failures"] >= 1


def test_unconstrained_fast_path_equals_the_interior_point_optimum(robot):
    """With no limit active the cost's minimizer is the QP's optimum: PIQP agrees to its
    tolerance; with a binding limit the solve goes to PIQP."""
    ctrl, state = _controller_at_rest(robot)
    ctrl.wip.compute(ctrl.data, state.q, state.v)
    tasks = [(t, ctrl.task_params[n]) for n, t in ctrl.tasks.items()]
    ctrl.tasks["com_angle"].set_reference(ctrl.data.theta, 0.0, 0.5)
    problem = ctrl.qp.build(ctrl.data, tasks, 0.0)
    status, iterations, qdd_fast = ctrl.qp._unconstrained(problem)
    assert status == "solved" and iterations == 0
    _, _, qdd_piqp = ctrl.qp._piqp(problem)
    np.testing.assert_allclose(qdd_fast, qdd_piqp, atol=1e-6)
    ctrl.tasks["com_angle"].set_reference(ctrl.data.theta, 0.0, 500.0)
    problem = ctrl.qp.build(ctrl.data, tasks, 0.0)
    assert ctrl.qp._unconstrained(problem)[0] == "constrained"
    assert ctrl.qp.solve(problem).iterations > 0
