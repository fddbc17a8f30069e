"""The decoupled baseline (paper ref [37]): model properties and short real-MuJoCo runs."""

from __future__ import annotations

import numpy as np
import pytest

from controllers import wipm
from controllers.decoupled import (
    DEFAULT_PARAMS,
    DecoupledController,
    tau1_for_theta_ddot,
    torque_input_linearization,
    wheel_lqr_gain,
)
from controllers.interface import Goal, RobotState, Targets
from robots import load_robot
from server.backends import SimBackend


@pytest.fixture(scope="module")
def wip7():
    return load_robot("wip7")


@pytest.fixture(scope="module")
def krang():
    return load_robot("krang", cup=False)


def _run(robot, targets: Targets, duration_s: float):
    """Closed loop in MuJoCo at 1 kHz; returns the controller and the max |θ| seen."""
    backend = SimBackend(robot)
    ctrl = DecoupledController(robot)
    ctrl.reset(backend.read(), targets)
    theta_max = 0.0
    for _ in range(int(round(duration_s / backend.dt_s))):
        out = ctrl.step(backend.read(), targets)
        assert np.all(np.abs(out.tau) <= robot.torque_limits_nm + 1e-9)
        backend.write(out.tau)
        backend.step()
        theta_max = max(theta_max, abs(ctrl.data.theta))
    return ctrl, theta_max, out


def test_torque_input_linearization_matches_analytic_upright():
    """At θ = 0 eq 11-12 are linear: [[m, ML], [ML, I]] [ẍ, θ̈] = [(-τ1 - f)/R, τ1 + f + MgLθ]
    with the wheel friction torque f = c_tot (ẋ/R - θ̇) opposing the wheel-base speed."""
    p = wipm.WipmParams.krang_like()
    A, B = torque_input_linearization(p, wheel_count=2)
    m = p.m_w + p.I_w / p.R**2 + p.M
    ML = p.M * p.L
    Minv = np.linalg.inv([[m, ML], [ML, p.I]])
    c = 2 * p.c_wheel
    # rhs = F_θ θ + F_θ̇ θ̇ + F_ẋ ẋ + F_τ τ1, rows (x, θ)
    F_theta = np.array([0.0, p.M * p.g * p.L])
    F_theta_dot = np.array([c / p.R, -c])
    F_x_dot = np.array([-c / p.R**2, c / p.R])
    F_tau = np.array([-1.0 / p.R, 1.0])
    x_dd, th_dd = 0, 1
    for col, F in ((0, F_theta), (1, F_theta_dot), (3, F_x_dot)):
        acc = Minv @ F
        assert A[1, col] == pytest.approx(acc[th_dd], rel=1e-6, abs=1e-8)
        assert A[3, col] == pytest.approx(acc[x_dd], rel=1e-6, abs=1e-8)
    acc = Minv @ F_tau
    assert B[1, 0] == pytest.approx(acc[th_dd], rel=1e-6)
    assert B[3, 0] == pytest.approx(acc[x_dd], rel=1e-6)
    assert A[0, 1] == 1.0 and A[2, 3] == 1.0 and A[2, 2] == 0.0


def test_lqr_gain_stabilizes_the_discrete_wipm():
    p = wipm.WipmParams.krang_like()
    K = wheel_lqr_gain(p, DEFAULT_PARAMS["wheel_lqr"], wheel_count=2)
    A, B = torque_input_linearization(p, 2)
    A_d, B_d = np.eye(4) + 1e-3 * A, 1e-3 * B
    assert np.max(np.abs(np.linalg.eigvals(A_d - B_d @ K))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(A_d))) > 1.0  # the open loop falls


def test_feedforward_torque_gives_the_planned_theta_ddot():
    p = wipm.WipmParams.krang_like()
    X = np.array([0.05, -0.1, 1.0, 0.4])
    tau1 = tau1_for_theta_ddot(p, X, 0.7, wheel_count=2)
    _, theta_ddot = wipm.planar_forward_dynamics(p, X, tau1, 2)
    assert theta_ddot == pytest.approx(0.7, rel=1e-9)


def test_step_never_raises_on_garbage(wip7):
    backend = SimBackend(wip7)
    ctrl = DecoupledController(wip7)
    state = backend.read()
    ctrl.reset(state, Targets())
    bad = RobotState(state.t_s, np.full_like(state.q, np.nan), state.v)
    out = ctrl.step(bad, Targets())
    assert out.tau.shape == (wip7.mj_model.nu,) and np.all(np.isfinite(out.tau))


@pytest.mark.parametrize("robot_name", ["wip7", "krang"])
def test_balances_in_place(robot_name, wip7, krang):
    robot = wip7 if robot_name == "wip7" else krang
    ctrl, theta_max, out = _run(robot, Targets(), 3.0)
    assert theta_max < 0.2
    assert abs(ctrl.data.X0_m) < 0.05 and abs(ctrl.data.Y0_m) < 0.05
    d = out.diagnostics
    assert d["qp_status"] == "n/a" and len(d["lqr_gain"]) == 4
    assert d["posture_err_max_rad"] < 0.02


def test_drives_toward_a_goal(wip7):
    ctrl, theta_max, out = _run(wip7, Targets(goal=Goal(2.0)), 5.0)
    assert ctrl.plan is not None
    assert ctrl.data.X0_m > 1.0
    assert theta_max < 0.3  # the plan's own lean for a 2 m ramp of 2.5 s is ~0.23 rad
    # it tracks the same kind of DDP plan the hierarchical controller uses
    assert abs(ctrl.data.X0_m - out.diagnostics["x_ref"]) < 0.05
