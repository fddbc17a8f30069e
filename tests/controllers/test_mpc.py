"""MPC (§III-B3): closed-loop tracking of a DDP plan on the WIPM, warm start, drive reference."""

import math

import numpy as np
import pytest

from controllers import ddp, mpc, wipm
from controllers.errors import NonFiniteError
from controllers.interface import Goal

PARAMS = wipm.WipmParams.krang_like()


def _closed_loop(spatial: bool, seconds: float = 10.0):
    x0 = np.zeros(8 if spatial else 4)
    plan = ddp.plan_trajectory(PARAMS, x0, Goal(5.0, 0.0, 0.0 if spatial else None))
    controller = mpc.Mpc(spatial)
    N = controller.params.horizon_steps
    x = x0.copy()
    states, results = [x0], []
    for i in range(int(round(seconds / controller.params.dt))):
        result = controller.solve(x, PARAMS, mpc.plan_window(plan.X, i, N))
        x = wipm.step(PARAMS, x, result.u0, controller.params.dt)
        states.append(x)
        results.append(result)
    return plan, np.array(states), results


@pytest.mark.parametrize("spatial", [False, True])
def test_mpc_tracks_ddp_plan_to_goal(spatial):
    plan, states, results = _closed_loop(spatial)
    pos = states[:, wipm.SP_X0 if spatial else wipm.PL_X]
    theta = states[:, wipm.SP_THETA if spatial else wipm.PL_THETA]
    assert abs(pos[-1] - 5.0) < 0.05
    assert np.abs(theta).max() < 0.3
    assert all(r.ok and np.all(np.isfinite(r.X_pred)) for r in results)
    # what goes to the low level: u0 and the predicted θ, θ̇ of the next step
    last = results[-1]
    assert last.X_pred.shape == (101, states.shape[1])
    assert math.isfinite(last.theta_next_rad) and math.isfinite(last.theta_dot_next_radps)
    # on a perfect model it stays near the plan (not on it: MPC weights differ, u is pulled to 0)
    n = len(results)
    plan_pos = plan.X[: n + 1, wipm.SP_X0 if spatial else wipm.PL_X]
    assert np.abs(pos - plan_pos).max() < 0.1


def test_shifted_warm_start_needs_fewer_iterations_than_cold():
    params = mpc.MpcParams.default(True, max_iter=30, tol_rel=1e-6)
    plan = ddp.plan_trajectory(PARAMS, np.zeros(8), Goal(5.0, 0.0, 0.0))
    warm = mpc.Mpc(True, params)
    x = np.zeros(8)
    for i in range(150):
        result = warm.solve(x, PARAMS, mpc.plan_window(plan.X, i, params.horizon_steps))
        x = wipm.step(PARAMS, x, result.u0, params.dt)
    ref = mpc.plan_window(plan.X, 150, params.horizon_steps)
    shifted = warm.shifted_warm_start()
    np.testing.assert_array_equal(shifted[:-1], result.U[1:])
    warm_result = warm.solve(x, PARAMS, ref)
    cold = mpc.Mpc(True, params)
    cold_result = cold.solve(x, PARAMS, ref)
    assert warm_result.iterations < cold_result.iterations
    assert warm_result.cost == pytest.approx(cold_result.cost, rel=1e-3)
    warm.reset()
    assert warm.shifted_warm_start() is None


def test_horizon_change_reallocates():
    controller = mpc.Mpc(False)
    controller.params.horizon_steps = 40
    ref = mpc.drive_reference(np.zeros(4), 0.5, 0.0, 40, 0.01)
    result = controller.solve(np.zeros(4), PARAMS, ref)
    assert result.U.shape == (40, 1) and result.X_pred.shape == (41, 4)


def test_drive_reference_constant_v_omega_and_hold():
    x0 = np.zeros(8)
    x0[wipm.SP_PSI] = 0.4
    x0[wipm.SP_X0], x0[wipm.SP_Y0] = 1.0, -2.0
    ref = mpc.drive_reference(x0, 0.8, 0.5, 100, 0.01)
    assert ref.shape == (101, 8)
    # the reference obeys Ẋ0 = v cosψ, Ẏ0 = v sinψ
    dX0 = np.gradient(ref[:, wipm.SP_X0], 0.01)
    np.testing.assert_allclose(dX0[1:-1], 0.8 * np.cos(ref[1:-1, wipm.SP_PSI]), atol=1e-4)
    assert ref[-1, wipm.SP_PSI] == pytest.approx(0.4 + 0.5)
    hold = mpc.drive_reference(x0, 0.0, 0.0, 100, 0.01)
    np.testing.assert_allclose(
        hold, np.tile(np.where(np.arange(8) == wipm.SP_X, 0.0, x0) * 1.0, (101, 1))
    )


def test_drive_mode_holds_balance_after_a_lean():
    controller = mpc.Mpc(True)
    x = np.zeros(8)
    x[wipm.SP_THETA] = 0.1  # a push left it leaning forward
    for _ in range(400):
        ref = mpc.drive_reference(x, 0.0, 0.0, controller.params.horizon_steps, 0.01)
        x = wipm.step(PARAMS, x, controller.solve(x, PARAMS, ref).u0, 0.01)
    assert abs(x[wipm.SP_THETA]) < 0.01 and abs(x[wipm.SP_X_DOT]) < 0.05


def test_non_finite_state_raises():
    controller = mpc.Mpc(False)
    ref = mpc.drive_reference(np.zeros(4), 0.0, 0.0, 100, 0.01)
    with pytest.raises(NonFiniteError):
        controller.solve(np.array([np.nan, 0, 0, 0]), PARAMS, ref)


def test_start_loads_the_shifted_warm_start_and_copies_its_inputs():
    """A re-solve starts from the last plan shifted one step (last control repeated), loaded in
    one compiled call; the job reads the MPC's copies of x0 and the reference, not the caller's."""
    controller = mpc.Mpc(True)
    x = np.zeros(8)
    x[wipm.SP_THETA] = 0.05
    ref = mpc.drive_reference(x, 0.3, 0.1, controller.params.horizon_steps, 0.01)
    controller.solve(x, PARAMS, ref)
    shifted = controller.shifted_warm_start()
    job = controller.start(x, PARAMS, ref)
    np.testing.assert_array_equal(job.workspace.U, shifted)
    x_before, ref_before = x.copy(), ref.copy()
    x[:], ref[:] = np.nan, np.nan  # the caller's arrays change after the start
    result = controller.finish(job.run())
    np.testing.assert_array_equal(job.workspace.x0, x_before)
    fresh = mpc.Mpc(True)
    fresh.solve(x_before, PARAMS, ref_before)
    same = fresh.finish(fresh.start(x_before, PARAMS, ref_before).run())
    np.testing.assert_array_equal(result.U, same.U)
    with pytest.raises(NonFiniteError) as err:  # a bad reference entry is named
        bad = ref_before.copy()
        bad[7, 2] = np.inf
        controller.start(x_before, PARAMS, bad)
    assert err.value.evidence["name"] == "X_ref"
    assert err.value.evidence["first_bad_index"] == [7, 2]


def test_live_weights_are_compared_by_value_in_place_edits_included():
    """The MPC's weights are live-tunable: a re-solve converts them again when their values
    change, whether the arrays are replaced, edited in place or given as lists, and keeps its
    kernel arguments while they do not change."""
    controller = mpc.Mpc(True)
    x0, ref = np.zeros(8), np.zeros((controller.params.horizon_steps + 1, 8))

    def weights_of_a_start():
        job = controller.start(x0, PARAMS, ref)
        return job.args, job.args[7], job.args[9]  # (all of them, Q, Q_f as the kernel has them)

    args0, Q0, _ = weights_of_a_start()
    assert weights_of_a_start()[0] is args0  # unchanged values: the same arguments
    controller.params.Q[1] *= 10.0  # in place
    args1, Q1, _ = weights_of_a_start()
    assert args1 is not args0 and Q1[1, 1] == 10.0 * Q0[1, 1]
    controller.params.Qf = list(controller.params.Qf)  # the same values as a list
    assert weights_of_a_start()[0] is args1
    controller.params.Qf[2] = 7.0
    _, _, Qf2 = weights_of_a_start()
    assert Qf2[2, 2] == 7.0
