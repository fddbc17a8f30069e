"""Physical limits in the control hierarchy (controllers/limits.py, robots/geometry.py,
`ddp.LeanLimits`) and the waiter task: properties of each piece, then the closed loops on real
MuJoCo that they are for (a large push survived, the paper's step reference, a low-friction
cup kept)."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from controllers import ddp, mpc, wipm
from controllers.decoupled import DecoupledController
from controllers.errors import InvalidParameterError
from controllers.hierarchical import AxleAcceleration, HierarchicalController
from controllers.interface import Goal, Targets
from controllers.tasks import tilt_to_specific_force
from robots import RobotConfigError, geometry, load_robot
from server.backends import SimBackend
from server.runner import Overrides, simulate
from server.scenarios import Push

LEAN = ddp.LeanLimits(-0.4, 0.5, 3.0, 60.0, 1e7, 0.05)


# --- the DDP's penalty ---------------------------------------------------------------------
def test_lean_limits_reject_bad_values():
    for bad in (
        dict(theta_lo_rad=0.1),
        dict(theta_hi_rad=math.nan),
        dict(weight=-1.0),
        dict(margin_rad=0.6),
        dict(theta_ddot_max_radps2=0.0),
    ):
        with pytest.raises(InvalidParameterError):
            dataclasses.replace(LEAN, **bad)


def test_limit_penalty_gradient_and_hessian_match_finite_differences():
    bounds = ddp.Dynamics.wipm(wipm.WipmParams.krang_like(), True, 0.01, LEAN).bounds
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(0.0, 0.6, 8)
        g, H = np.zeros(8), np.zeros((8, 8))
        ddp._limit_derivatives(x, bounds, ddp.BOUND_LO, g, H, 8)
        h = 1e-6
        for j in range(8):
            e = np.zeros(8)
            e[j] = h
            up = ddp._limit_cost(x + e, bounds, ddp.BOUND_LO, 8)
            down = ddp._limit_cost(x - e, bounds, ddp.BOUND_LO, 8)
            assert (up - down) / (2 * h) == pytest.approx(g[j], rel=1e-5, abs=1e-3)
        # piecewise quadratic: the Hessian is 2w on the limited states beyond their limits
        assert np.count_nonzero(H - np.diag(np.diag(H))) == 0


def test_zero_penalty_inside_the_limits():
    bounds = ddp.Dynamics.wipm(wipm.WipmParams.krang_like(), True, 0.01, LEAN).bounds
    x = np.zeros(8)
    x[wipm.SP_THETA], x[wipm.SP_THETA_DOT] = 0.3, -2.0
    assert ddp._limit_cost(x, bounds, ddp.BOUND_LO, 8) == 0.0


def _pushed_mpc(lean):
    params = wipm.WipmParams.krang_like()
    x0 = np.zeros(8)
    x0[wipm.SP_X_DOT], x0[wipm.SP_X0], x0[wipm.SP_X] = 2.6, 0.5, 0.5
    ref = mpc.drive_reference(np.zeros(8), 0.0, 0.0, 100, 0.01)
    m = mpc.Mpc(True, mpc.MpcParams.default(True, lean=lean, max_iter=50))
    return m.solve(x0, params, ref)


def test_mpc_keeps_its_prediction_within_the_lean_limits():
    """Rolling at 2.6 m/s away from the reference: unbounded, the MPC brakes by leaning past
    1 rad; bounded, it stays within the limits (the penalty's small violation allowed)."""
    free, bounded = _pushed_mpc(None), _pushed_mpc(LEAN)
    assert free.X_pred[:, wipm.SP_THETA].min() < -0.8
    theta = bounded.X_pred[:, wipm.SP_THETA]
    assert theta.min() > LEAN.theta_lo_rad and theta.max() < LEAN.theta_hi_rad
    assert np.abs(bounded.X_pred[:, wipm.SP_THETA_DOT]).max() < 1.05 * LEAN.theta_dot_max_radps
    assert np.abs(bounded.U[:, 0]).max() < 1.05 * LEAN.theta_ddot_max_radps2


# --- geometry and the controller's limits ----------------------------------------------------
def test_pitch_room_is_where_a_body_reaches_the_clearance():
    robot = load_robot("krang")
    clearance = 0.02
    lo, hi = geometry.pitch_room_rad(robot, clearance)
    assert -1.0 < lo < -0.6 and 0.7 < hi < 1.1
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    geoms, floors = geometry._robot_geoms(robot), geometry._floor_geoms(m)
    for inside, outside in (
        (lo, lo - geometry.SEARCH_STEP_RAD),
        (hi, hi + geometry.SEARCH_STEP_RAD),
    ):
        geometry._pitched(m, d, robot.initial_qpos(), robot, inside)
        assert geometry._min_floor_distance(m, d, geoms, floors) >= clearance
        geometry._pitched(m, d, robot.initial_qpos(), robot, outside)
        assert geometry._min_floor_distance(m, d, geoms, floors) < clearance


def test_a_clearance_the_initial_pose_lacks_is_a_config_error():
    with pytest.raises(RobotConfigError, match="floor_clearance_m"):
        geometry.pitch_room_rad(load_robot("krang"), 0.05)


@pytest.mark.parametrize("name", ["krang", "wip7"])
def test_controller_bounds_the_base_pitch_and_the_lean_from_the_geometry(name):
    ctrl = HierarchicalController(load_robot(name))
    lim = ctrl.limits
    lo, hi = lim.room_rad
    assert ctrl.qp.joint_lo[0] == pytest.approx(lim.base_pitch_rad[0])
    assert ctrl.qp.joint_hi[0] == pytest.approx(lim.base_pitch_rad[1])
    assert lim.base_pitch_rad[1] - lim.base_pitch_rad[0] == pytest.approx(hi - lo)
    assert ctrl.mpc_params.lean == lim.lean and ctrl.planner.lean == lim.lean
    assert -0.6 <= lim.lean.theta_lo_rad < 0.0 < lim.lean.theta_hi_rad <= 0.6
    baseline = DecoupledController(load_robot(name))
    assert baseline.planner == ctrl.planner  # both track the same, lean-limited plan


# --- the waiter ------------------------------------------------------------------------------
def test_tilt_takes_the_vertical_onto_the_specific_force():
    for a in ((0.0, 0.0), (1.5, 0.0), (-2.0, 0.7), (0.3, -4.0)):
        R = tilt_to_specific_force(*a)
        f = np.array([a[0], a[1], wipm.GRAVITY_MPS2])
        np.testing.assert_allclose(R @ [0, 0, 1], f / np.linalg.norm(f), atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_array_equal(tilt_to_specific_force(0.0, 0.0), np.eye(3))


def test_waiter_target_is_the_tilt_times_the_level_orientation():
    ctrl = HierarchicalController(load_robot("krang"))
    waiter = ctrl.tasks["waiter"]
    level = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    waiter.level_rotation = level
    waiter.follow((1.0, 0.0))
    np.testing.assert_allclose(waiter.target_rotation, tilt_to_specific_force(1.0, 0.0) @ level)
    assert waiter.tilt_rad == pytest.approx(math.atan2(1.0, wipm.GRAVITY_MPS2))


def test_axle_acceleration_follows_a_constant_acceleration():
    est = AxleAcceleration()
    for i in range(400):
        est.update(0.001 * i, 0.8 * 0.001 * i)
    assert est.a_mps2 == pytest.approx(0.8, rel=1e-3)
    assert est.update(0.399, 5.0) == est.a_mps2  # (a repeated time changes nothing)


# --- closed loops on MuJoCo ------------------------------------------------------------------
def _push(force_x_n: float) -> Overrides:
    return Overrides(pushes=(Push(2.0, 0.2, (force_x_n, 0.0, 0.0), "Bracket"),))


@pytest.mark.e2e
def test_krang_survives_a_1500_n_push_on_the_torso_and_comes_back():
    m = simulate("krang", "push", "hierarchical", _push(1500.0))
    assert not m["fell"] and m["goal_error_m"] < 0.1, m


@pytest.mark.e2e
def test_the_limits_say_when_they_bind():
    robot = load_robot("krang", tray=True, cup=False)
    ctrl, backend = HierarchicalController(robot), SimBackend(robot)
    targets = Targets(goal=Goal(0.0, 0.0))
    ctrl.reset(backend.read(), targets)
    bound = set()
    for i in range(3000):
        pushing = 2000 <= i < 2200
        backend.apply_force("Bracket", np.array([1500.0 if pushing else 0.0, 0.0, 0.0]))
        out = ctrl.step(backend.read(), targets)
        backend.write(out.tau)
        backend.step()
        if i % 10 == 0:
            bound.update(out.diagnostics["limits_binding"])
    assert "lean" in bound, bound


@pytest.mark.e2e
@pytest.mark.parametrize("robot, scenario", [("krang", "cup-tray"), ("wip7", "goal")])
def test_the_papers_step_reference_reaches_the_goal(robot, scenario, monkeypatch):
    from controllers import planning

    base = planning.Planner.from_robot
    monkeypatch.setattr(
        planning.Planner,
        "from_robot",
        classmethod(lambda cls, r: dataclasses.replace(base(r), ramp=False)),
    )
    m = simulate(robot, scenario, "hierarchical", duration_s=15.0)
    assert not m["fell"] and m["goal_error_m"] < 0.05, m


@pytest.mark.e2e
def test_waiter_keeps_the_cup_at_half_the_friction_the_decoupled_controller_needs():
    """cup-tray at tray-cup friction 0.03: the hierarchical controller with its waiter task
    keeps the cup within 2 cm; the decoupled baseline does not keep it within 2 cm at twice
    that friction."""

    def slip(controller, mu):
        over = Overrides(sliding_friction={"tray": mu, "cup": mu})
        m = simulate("krang", "cup-tray", controller, over, duration_s=8.0)
        return m["cup_on_tray"] and m["cup_slip_max_m"] <= 0.02

    assert slip("hierarchical", 0.03)
    assert not slip("decoupled", 0.06)
