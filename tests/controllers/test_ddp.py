"""DDP (iLQR form of Tassa et al. 2012): LQR equivalence, convergence, failure reporting."""

import math

import numpy as np
import pytest
import scipy.linalg

from controllers import ddp, lqr, wipm
from controllers.errors import ControllerError, DivergenceError, NonFiniteError
from controllers.interface import Goal

PARAMS = wipm.WipmParams.krang_like()


def _linear_problem():
    A_c, B_c = wipm.linearize_upright(PARAMS, spatial=False)
    A, B = lqr.discretize_euler(A_c, B_c, 0.01)
    Q = np.diag([5.0, 0.5, 2.0, 0.3])
    R = np.array([[0.05]])
    Qf = np.diag([100.0, 10.0, 100.0, 10.0])
    return A, B, Q, R, Qf


def test_ddp_on_linear_quadratic_problem_is_riccati_in_one_iteration():
    A, B, Q, R, Qf = _linear_problem()
    N = 150
    x0 = np.array([0.1, -0.2, -1.0, 0.3])
    K, _ = lqr.finite_horizon_lqr(A, B, Q, R, Qf, N)
    X_lqr = np.zeros((N + 1, 4))
    U_lqr = np.zeros((N, 1))
    X_lqr[0] = x0
    for i in range(N):
        U_lqr[i] = -K[i] @ X_lqr[i]
        X_lqr[i + 1] = A @ X_lqr[i] + B @ U_lqr[i]
    result = ddp.solve_ddp(
        ddp.Dynamics.linear(A, B), x0, np.zeros((N, 1)), np.zeros((N + 1, 4)), Q, R, Qf
    )
    assert result.status == "converged"
    assert result.iterations == 1
    np.testing.assert_allclose(result.U, U_lqr, rtol=0, atol=1e-8)
    np.testing.assert_allclose(result.X, X_lqr, rtol=0, atol=1e-8)
    # the DDP feedback gains are the Riccati gains (u = -K x)
    np.testing.assert_allclose(result.K, -K, rtol=1e-8, atol=1e-8)


def test_finite_horizon_gain_converges_to_dare_gain():
    A, B, Q, R, _ = _linear_problem()
    P_dare = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_dare = np.linalg.solve(R + B.T @ P_dare @ B, B.T @ P_dare @ A)
    K_inf, P_inf = lqr.dlqr(A, B, Q, R)
    np.testing.assert_allclose(P_inf, P_dare, rtol=1e-7)
    np.testing.assert_allclose(K_inf, K_dare, rtol=1e-7)
    K_fh, _ = lqr.finite_horizon_lqr(A, B, Q, R, Q, 3000)
    np.testing.assert_allclose(K_fh[0], K_dare, rtol=1e-6)


def test_wipm_cost_decreases_monotonically_and_converges():
    x0 = np.array([0.0, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0])  # leaning forward, turned
    N = 300
    ref = np.zeros(8)
    ref[wipm.SP_X0] = 1.0
    ref[wipm.SP_Y0] = 0.3
    weights = ddp.PlanWeights.default(spatial=True)
    Q, R, Qf = (np.diag(w) for w in (weights.state, weights.control, weights.terminal))
    result = ddp.solve_ddp(
        ddp.Dynamics.wipm(PARAMS, True, 0.01),
        x0,
        np.zeros((N, 2)),
        np.tile(ref, (N + 1, 1)),
        Q,
        R,
        Qf,
    )
    assert result.status == "converged", result
    assert result.iterations >= 2
    assert np.all(np.diff(result.cost_log) < 0.0)
    assert result.cost == pytest.approx(result.cost_log[-1])
    # a gradient-free check of optimality: perturbing the plan's controls never helps
    dyn = ddp.Dynamics.wipm(PARAMS, True, 0.01)
    rng = np.random.default_rng(3)
    for _ in range(3):
        U = result.U + 1e-3 * rng.standard_normal(result.U.shape)
        X = np.zeros_like(result.X)
        X[0] = x0
        for i in range(N):
            X[i + 1] = wipm.step(PARAMS, X[i], U[i], dyn.dt)
        dX = X - ref
        cost = (
            np.einsum("ij,jk,ik->", dX[:-1], Q, dX[:-1])
            + np.einsum("ij,jk,ik->", U, R, U)
            + dX[-1] @ Qf @ dX[-1]
        )
        assert cost >= result.cost * (1 - 1e-9)


def test_plan_reaches_5m_goal_in_time_with_modest_lean():
    for x0, goal in ((np.zeros(4), Goal(5.0)), (np.zeros(8), Goal(5.0, 0.0, 0.0))):
        plan = ddp.plan_trajectory(PARAMS, x0, goal)
        spatial = x0.size == 8
        pos = plan.X[:, wipm.SP_X0 if spatial else wipm.PL_X]
        theta = plan.X[:, wipm.SP_THETA if spatial else wipm.PL_THETA]
        assert plan.ok and plan.X.shape == (2001, x0.size) and plan.K.shape[0] == 2000
        settled_s = (np.nonzero(np.abs(pos - 5.0) > 0.05)[0].max() + 1) * plan.dt
        assert settled_s < 10.0
        assert np.abs(theta).max() < 0.25
        assert abs(pos[-1] - 5.0) < 1e-3


def test_plan_with_heading_and_lateral_goal():
    plan = ddp.plan_trajectory(PARAMS, np.zeros(8), Goal(3.0, 1.0, math.pi / 2))
    assert plan.ok
    final = plan.X[-1]
    assert final[wipm.SP_X0] == pytest.approx(3.0, abs=0.02)
    assert final[wipm.SP_Y0] == pytest.approx(1.0, abs=0.02)
    assert final[wipm.SP_PSI] == pytest.approx(math.pi / 2, abs=0.02)


def test_nan_initial_state_is_reported_never_planned():
    x0 = np.zeros(8)
    x0[wipm.SP_THETA] = np.nan
    with pytest.raises(NonFiniteError) as err:
        ddp.plan_trajectory(PARAMS, x0, Goal(5.0, 0.0, 0.0))
    assert err.value.evidence["name"] == "x0"


def test_absurd_parameters_and_overflowing_rollouts_are_reported():
    absurd = wipm.WipmParams(**{**PARAMS.__dict__, "M": 1e-320})
    with pytest.raises(NonFiniteError):
        ddp.plan_trajectory(absurd, np.zeros(4), Goal(5.0))
    blowup = ddp.Dynamics.linear(1e200 * np.eye(4), np.ones((4, 1)))
    N = 50
    with pytest.raises(NonFiniteError) as err:  # x = 1, 1e200, inf
        ddp.solve_ddp(
            blowup,
            np.ones(4),
            np.zeros((N, 1)),
            np.zeros((N + 1, 4)),
            np.eye(4),
            [[1.0]],
            np.eye(4),
        )
    assert err.value.evidence["step"] == 2
    dyn = ddp.Dynamics.wipm(PARAMS, False, 0.01)
    U = np.zeros((N, 1))
    U[3] = np.inf
    with pytest.raises(ControllerError):
        ddp.solve_ddp(dyn, np.zeros(4), U, np.zeros((N + 1, 4)), np.eye(4), [[1.0]], np.eye(4))


def test_falling_initial_rollout_is_divergence():
    dyn = ddp.Dynamics.wipm(PARAMS, False, 0.01)
    N = 100
    U = np.full((N, 1), 50.0)  # θ̈ = 50 rad/s² passes π/2 within 0.26 s
    with pytest.raises(DivergenceError) as err:
        ddp.solve_ddp(dyn, np.zeros(4), U, np.zeros((N + 1, 4)), np.eye(4), [[1.0]], np.eye(4))
    assert abs(err.value.evidence["state"][wipm.PL_THETA]) > math.pi / 2


def test_line_search_rejects_falling_candidates_and_keeps_a_finite_plan():
    """A huge initial lean makes full steps leave |θ| < π/2: they are rejected, not returned."""
    dyn = ddp.Dynamics.wipm(PARAMS, False, 0.01)
    N = 200
    x0 = np.array([1.3, 0.0, 0.0, 0.0])
    Q = np.diag([1.0, 0.1, 1e3, 1.0])
    result = ddp.solve_ddp(
        dyn,
        x0,
        np.zeros((N, 1)),
        np.zeros((N + 1, 4)),
        Q,
        [[1e-4]],
        Q * 10,
        options=ddp.DdpOptions(max_iter=30),
    )
    assert result.rejected_candidates > 0
    assert np.all(np.isfinite(result.X)) and np.all(np.abs(result.X[:, 0]) < math.pi / 2)
    assert np.all(np.diff(result.cost_log) < 0.0)


def _staged_problem():
    x0 = np.array([0.0, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    N = 200
    ref = np.zeros(8)
    ref[wipm.SP_X0], ref[wipm.SP_Y0] = 1.0, 0.3
    weights = ddp.PlanWeights.default(spatial=True)
    Q, R, Qf = (np.diag(w) for w in (weights.state, weights.control, weights.terminal))
    return (
        ddp.Dynamics.wipm(PARAMS, True, 0.01),
        x0,
        np.zeros((N, 2)),
        np.tile(ref, (N + 1, 1)),
        Q,
        R,
        Qf,
    )


@pytest.mark.parametrize("stages", [1, 2, 3])
def test_solve_spread_over_calls_equals_one_solve_bit_for_bit(stages):
    """An MPC spreads a solve over control ticks (DdpJob.advance): same plan, same bits."""
    whole = ddp.solve_ddp(*_staged_problem())
    job = ddp.prepare_ddp(*_staged_problem())
    calls = 0
    while not job.advance(stages):
        calls += 1
        assert calls < 100
    assert calls >= 2  # it really was cut into pieces: init, backward and forward stages
    staged = ddp.finish_ddp(job)
    assert staged.status == whole.status and staged.iterations == whole.iterations >= 2
    for name in ("X", "U", "K", "k", "cost_log"):
        np.testing.assert_array_equal(getattr(staged, name), getattr(whole, name))
    assert staged.cost == whole.cost


def test_unfinished_job_cannot_be_read():
    job = ddp.prepare_ddp(*_staged_problem())
    job.advance(1)
    with pytest.raises(ControllerError, match="not finished"):
        ddp.finish_ddp(job)


def test_stage_count_and_inline_runner_agree_with_piecewise_advance():
    """`DdpJob.stages` counts the stages a solve ran; `InlineStages.ended_within(job, n)` is
    True exactly from the budget that one-stage `advance` calls needed (StageRunner's rule)."""
    piecewise = ddp.prepare_ddp(*_staged_problem())
    calls = 1
    while not piecewise.advance(1):
        calls += 1
    assert piecewise.stages == calls
    whole = ddp.prepare_ddp(*_staged_problem()).run()
    assert whole.stages == calls
    job = ddp.prepare_ddp(*_staged_problem())
    runner = ddp.InlineStages()
    runner.submit(job)
    answers = [runner.ended_within(job, budget) for budget in range(1, calls + 2)]
    assert answers == [False] * (calls - 1) + [True, True]
    np.testing.assert_array_equal(ddp.finish_ddp(job).U, ddp.finish_ddp(whole).U)
