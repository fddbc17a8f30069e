"""The compiled QP tick (controllers.qp_kernel) against the readable numpy path
(`WeightedTaskQp(..., reference=True)`): closed-loop replays of real scenarios, in-place task
terms, and the kernels alone (eq 7, Cholesky, bounds) against numpy."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from controllers import qp_kernel
from controllers.dynamics import WipModel, body_com_theta_reference, isolated_manipulator
from controllers.qp import WeightedTaskQp, task_errors, task_residuals
from controllers.tasks import EeOrientationTask, TaskRows
from robots import load_robot
from server.runner import _apply_pushes, prepare_scenario

TAU_ATOL_NM = 1e-9  # "speed never buys a wrong answer"
REPLAY_TICKS = 200


def _reference_qp(ctrl) -> WeightedTaskQp:
    return WeightedTaskQp(ctrl.wip, ctrl.qp.joint_lo, ctrl.qp.joint_hi, reference=True)


def _assert_problems_match(fast, ref):
    for name in ("H", "c", "G", "p", "g_lo", "g_hi", "x_lo", "x_hi"):
        a, b = getattr(fast, name), getattr(ref, name)
        scale = max(float(np.abs(b[np.isfinite(b)]).max(initial=0.0)), 1.0)
        np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-12 * scale, err_msg=name)
    assert fast.tau0 == ref.tau0


# wip7 goal: ticks 599-946 bind a limit (PIQP runs), so its window starts at tick 500
@pytest.mark.parametrize(
    "robot_name, scenario, first_tick", [("krang", "cup-tray", 0), ("wip7", "goal", 500)]
)
def test_closed_loop_replay_matches_the_reference_path(robot_name, scenario, first_tick):
    """Each tick of a real closed loop (MPC, targets, pushes as in bench/loop_bench.py), the
    compiled build + solve + diagnostics against the numpy path on the same state."""
    rig = prepare_scenario(robot_name, scenario)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    ref = _reference_qp(ctrl)
    ctrl.reset(backend.read(), targets)
    for _ in range(first_tick):
        _apply_pushes(backend, rig.scenario, backend.t_s)
        backend.write(ctrl.step(backend.read(), targets).tau)
        backend.step()
    max_dtau, piqp_ticks = 0.0, 0
    for _ in range(REPLAY_TICKS):
        ref.prev_qdd = ctrl.qp.prev_qdd.copy()  # the fallback's memory, as the fast path had it
        _apply_pushes(backend, rig.scenario, backend.t_s)
        out = ctrl.step(backend.read(), targets)
        assert "error" not in out.diagnostics
        tasks = [(t, ctrl.task_params[n]) for n, t in ctrl.tasks.items()]
        problem_ref = ref.build(ctrl.data, tasks, ctrl.tau0_ref)
        sol_ref = ref.solve(problem_ref)
        max_dtau = max(max_dtau, float(np.abs(out.tau - sol_ref.tau).max()))
        piqp_ticks += sol_ref.iterations > 0
        d = out.diagnostics
        # the same path (fast path or PIQP) and outcome; PIQP's iteration count may differ
        # by one across BLAS builds on problems that differ at 1e-15, so it is not compared
        assert (d["qp_status"], d["qp_iter"] > 0, d["qp_fallback"]) == (
            sol_ref.status,
            sol_ref.iterations > 0,
            sol_ref.fallback,
        )
        for key, want in (
            ("task_residuals", task_residuals(problem_ref, sol_ref)),
            ("task_errors", task_errors(problem_ref)),
        ):
            assert list(d[key]) == list(want), key
            np.testing.assert_allclose(
                list(d[key].values()), list(want.values()), rtol=1e-9, atol=1e-12, err_msg=key
            )
        # the fast problem of this tick, rebuilt (the QP's buffers) against the reference one
        _assert_problems_match(ctrl.qp.build(ctrl.data, tasks, ctrl.tau0_ref), problem_ref)
        backend.write(out.tau)
        backend.step()
    assert max_dtau <= TAU_ATOL_NM, max_dtau
    assert robot_name != "wip7" or piqp_ticks > 50  # the window covers the PIQP path too


@pytest.fixture(scope="module")
def krang_rig():
    rig = prepare_scenario("krang", "cup-tray")
    rig.controller.reset(rig.backend.read(), rig.targets)
    for _ in range(50):
        out = rig.controller.step(rig.backend.read(), rig.targets)
        rig.backend.write(out.tau)
        rig.backend.step()
    return rig


def test_in_place_task_terms_equal_the_task_terms(krang_rig):
    """write_terms (into a stack's views) gives exactly terms() and feedforward(), gaze too."""
    ctrl = krang_rig.controller
    wip, data = ctrl.wip, ctrl.data
    ctrl.tasks["gaze"].target_in_heading_m = np.array([2.0, 0.5, 1.2])
    for task in ctrl.tasks.values():
        t = task.terms(wip, data)
        rows = TaskRows(np.full((task.dim, wip.n_body), np.nan), *np.zeros((4, task.dim)))
        task.write_terms(wip, data, rows)
        np.testing.assert_array_equal(rows.J, t.J, err_msg=task.name)
        for field in ("drift", "error", "velocity"):
            if field == "error" and isinstance(task, EeOrientationTask):
                # the compiled log3 against pin.log3: the same map, other roundings
                np.testing.assert_allclose(
                    rows.error, t.error, rtol=0, atol=1e-13, err_msg=task.name
                )
                continue
            np.testing.assert_array_equal(
                getattr(rows, field), getattr(t, field), err_msg=f"{task.name}.{field}"
            )
        np.testing.assert_array_equal(rows.feedforward, task.feedforward(), err_msg=task.name)


def test_binding_limit_goes_to_piqp_on_both_paths(krang_rig):
    """An impossible θ̈ demand: the fast path hands over to PIQP; same optimum as the
    reference path (the problems agree to 1e-12, PIQP to its tolerance)."""
    ctrl = krang_rig.controller
    ref = _reference_qp(ctrl)
    ctrl.tasks["com_angle"].set_reference(ctrl.data.theta, 0.0, 500.0)
    tasks = [(t, ctrl.task_params[n]) for n, t in ctrl.tasks.items()]
    sol_ref = ref.solve(ref.build(ctrl.data, tasks, 3.0))
    problem = ctrl.qp.build(ctrl.data, tasks, 3.0)
    sol = ctrl.qp.solve(problem)
    assert sol.status == sol_ref.status == "solved"
    assert sol.iterations > 0 and sol_ref.iterations > 0
    np.testing.assert_allclose(sol.tau, sol_ref.tau, atol=1e-6)


@pytest.mark.parametrize("k", [1, 2])
def test_isolated_manipulator_kernel_equals_eq7_in_numpy(k):
    rng = np.random.default_rng(k)
    n = 9
    X = rng.normal(size=(n + k, n + k))
    A = X @ X.T + (n + k) * np.eye(n + k)
    h = rng.normal(size=n + k)
    wip = type("Wip", (), {"n_wheel_coords": k, "wheel_radius_m": 0.25})()
    calA_ref, p_ref = isolated_manipulator(wip, A, h, 1.7)
    calA, p, Gw = np.empty((n, n)), np.empty(n), np.empty((n, 2))
    qp_kernel.isolated_manipulator(A, h, k, 0.25, 1.7, calA, p, Gw)
    np.testing.assert_allclose(calA, calA_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(p, p_ref, rtol=1e-13, atol=1e-13)


def _box_problem(n, rng):
    X = rng.normal(size=(n, n))
    H = X @ X.T + 1e-3 * np.eye(n)
    c = rng.normal(size=n)
    calA, p = rng.normal(size=(n, n)), rng.normal(size=n)
    x = np.linalg.solve(H, -c)
    g = calA @ x
    return H, c, calA, p, g - 1.0, g + 1.0, x - 1.0, x + 1.0


def _solve(H, c, calA, p, g_lo, g_hi, x_lo, x_hi):
    n = len(c)
    qdd, gamma, tau = np.empty(n), np.empty(n), np.zeros(n + 1)
    code = qp_kernel.solve_unconstrained(
        H,
        c,
        calA,
        p,
        g_lo,
        g_hi,
        x_lo,
        x_hi,
        0.5,
        0.4,
        False,
        np.arange(2, n + 1, dtype=np.intp),
        np.array([0, 1], dtype=np.intp),
        np.full(n + 1, 1e3),
        np.zeros((n, n)),
        qdd,
        gamma,
        tau,
    )
    return code, qdd, gamma, tau


def test_cholesky_fast_path_equals_numpy_and_checks_every_bound():
    rng = np.random.default_rng(3)
    H, c, calA, p, g_lo, g_hi, x_lo, x_hi = _box_problem(12, rng)
    code, qdd, gamma, tau = _solve(H, c, calA, p, g_lo, g_hi, x_lo, x_hi)
    assert code == qp_kernel.SOLVED
    np.testing.assert_allclose(qdd, np.linalg.solve(H, -c), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(gamma, calA @ qdd + p, rtol=1e-12, atol=1e-12)
    tau1, tau0, k = gamma[0], 0.5, 0.4
    np.testing.assert_allclose(tau, np.r_[-tau1 / 2 - k * tau0, -tau1 / 2 + k * tau0, gamma[1:]])
    g = calA @ qdd
    excluding = {
        "g_lo": (g_lo, g[3] + 0.5),
        "g_hi": (g_hi, g[3] - 0.5),
        "x_lo": (x_lo, qdd[3] + 0.5),
        "x_hi": (x_hi, qdd[3] - 0.5),
    }
    for name, (bound, value) in excluding.items():  # each bound alone makes it CONSTRAINED
        saved, bound[3] = bound[3], value
        assert _solve(H, c, calA, p, g_lo, g_hi, x_lo, x_hi)[0] == qp_kernel.CONSTRAINED, name
        bound[3] = saved
    H_bad = H.copy()
    H_bad[5, 5] = -1.0
    assert _solve(H_bad, c, calA, p, g_lo, g_hi, x_lo, x_hi)[0] == (qp_kernel.NOT_POSITIVE_DEFINITE)


def test_acceleration_bounds_kernel_equals_numpy_with_infinite_and_crossed_limits(krang_rig):
    ctrl = krang_rig.controller
    wip, data = ctrl.wip, ctrl.data
    k, n = wip.n_wheel_coords, wip.n_body
    joint_lo, joint_hi = ctrl.qp.joint_lo.copy(), ctrl.qp.joint_hi.copy()
    joint_lo[3], joint_hi[4] = -np.inf, np.inf  # unlimited directions, as on other robots
    qp = WeightedTaskQp(wip, joint_lo, joint_hi, reference=True)
    saved = data.q_body.copy(), data.qd_min.copy()
    data.q_body[6] = joint_hi[6] + 0.1  # past its upper limit
    data.qd_min[k + 1 + 7] = 50.0  # racing toward one
    try:
        lo_ref, hi_ref = qp.acceleration_bounds(data)
        lo, hi = np.empty(n), np.empty(n)
        qp_kernel.acceleration_bounds(
            data.q_body, data.qd_min[k:], joint_lo, joint_hi, 0.1, 0.1**2, 1e4, lo, hi
        )
    finally:
        data.q_body[:], data.qd_min[:] = saved
    np.testing.assert_array_equal(lo, lo_ref)
    np.testing.assert_array_equal(hi, hi_ref)
    assert np.all(lo <= hi)


@pytest.mark.parametrize("robot_name", ["krang", "wip7"])
def test_body_com_theta_kernel_is_bit_identical_to_numpy(robot_name):
    """`dynamics_kernel.compute`'s CoM/θ tail against its numpy reference, moving states."""
    robot = load_robot(robot_name, cup=False)
    wip = WipModel.from_robot(robot)
    rng = np.random.default_rng(7)
    fields = (
        "J_com_body",
        "com_body_in_heading_m",
        "com_body_vel_in_heading",
        "com_body_drift",
        "J_theta",
        "theta",
        "theta_dot",
        "theta_drift",
    )
    for _ in range(5):
        mj = robot.make_mj_data()
        q, _ = robot.mj_to_pin(mj.qpos, mj.qvel)
        q[list(wip.iq_body)] += rng.uniform(-0.3, 0.3, len(wip.iq_body))
        psi, q1 = wip.heading_pitch_from_q(q)
        v = wip.transform_jacobian(q1) @ rng.normal(size=wip.n_min)
        data, ref = wip.create_data(), wip.create_data()
        wip.compute(data, q, v)
        wip.compute(ref, q, v)
        # the reference tail on the same inputs: the compiled pass' total CoM terms
        com, vcom, acom = data.com_total
        scale = (wip.mass_body_kg + wip.mass_wheels_kg) / wip.mass_body_kg
        body_com_theta_reference(ref, data.Jc_total, com, vcom, acom, scale)
        for name in fields:
            np.testing.assert_array_equal(getattr(data, name), getattr(ref, name), err_msg=name)


@pytest.mark.parametrize("robot_name", ["krang", "wip7"])
def test_body_rate_rows_are_the_dense_products_bit_for_bit(robot_name):
    """`rows_times_body` sums only over J_tf's nonzeros: each entry must be the dense dot
    product J_full[r] · J_tf_body[:, j] summed in order over every velocity index, to the
    last bit, on random finite rows (and zeros where J_tf_body has none)."""
    wip = WipModel.from_robot(load_robot(robot_name, cup=False))
    data = wip.create_data()
    B = data.J_tf_body
    rng = np.random.default_rng(3)
    for first in (0, 3):
        J_full = rng.normal(size=(6, B.shape[0])) * rng.choice([0.0, 1e-300, 1.0, 1e12], (6, 1))
        out = np.full((3, B.shape[1]), np.nan)
        qp_kernel.rows_times_body(J_full, first, B, data.jtf_pattern, out)
        dense = np.zeros_like(out)
        for r in range(3):
            for j in range(B.shape[1]):
                for m in range(B.shape[0]):
                    dense[r, j] += J_full[first + r, m] * B[m, j]
        assert out.tobytes() == dense.tobytes()


def test_log3_is_pinocchios_log3_and_exact_near_pi():
    """The compiled log3 (used by the orientation rows): == pin.log3 to 1e-11 up to π - 1e-2
    (pin switches to its less precise near-π formula there), exp3(log3(R)) == R to 1e-14 at
    every angle up to π - 1e-12, and it renormalizes a scaled, perturbed R as pin.log3 does."""
    rng = np.random.default_rng(3)
    out = np.zeros(3)
    for k in range(3000):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = (
            np.pi - 10 ** rng.uniform(-12, -1),
            10 ** rng.uniform(-12, -2),
            rng.uniform(0, np.pi - 1e-2),
        )[k % 3]
        R = pin.exp3(angle * axis)
        qp_kernel.log3(R.copy(), out)
        np.testing.assert_allclose(pin.exp3(out), R, rtol=0, atol=1e-14)
        if angle < np.pi - 1e-2:
            np.testing.assert_allclose(out, pin.log3(R), rtol=0, atol=1e-11)
        qp_kernel.log3(1.01 * R + 1e-9 * rng.normal(size=(3, 3)), out)
        # near π ±axis are the same rotation: compare the rotations
        np.testing.assert_allclose(pin.exp3(out), R, rtol=0, atol=1e-8)


@pytest.mark.parametrize(
    "robot_name, scenario, first_tick", [("krang", "cup-tray", 0), ("wip7", "goal", 550)]
)
def test_fused_tick_equals_build_then_solve_to_the_last_bit(robot_name, scenario, first_tick):
    """`build_solve` (the controller's tick: one compiled call) against `build` + `solve` on
    the same state, tick by tick of a closed loop: the task rows (`qp_kernel.task_rows` vs
    each task's `write_terms`), the problem, the torques and the residuals are equal bit for
    bit, PIQP ticks included (wip7 binds a limit from tick 599). Krang's gaze task is on: a
    task of no compiled kind (`TASK_PYTHON`) writes its rows in Python inside the fused tick."""
    rig = prepare_scenario(robot_name, scenario)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    if "gaze" in ctrl.task_params:
        ctrl.task_params["gaze"] = replace(ctrl.task_params["gaze"], enabled=True)
        assert ctrl.tasks["gaze"].kind == qp_kernel.TASK_PYTHON
    twin = WeightedTaskQp(ctrl.wip, ctrl.qp.joint_lo, ctrl.qp.joint_hi)
    ctrl.reset(backend.read(), targets)
    piqp_ticks = 0
    for tick in range(first_tick + 120):
        twin.prev_qdd = ctrl.qp.prev_qdd.copy()
        _apply_pushes(backend, rig.scenario, backend.t_s)
        out = ctrl.step(backend.read(), targets)
        if tick >= first_tick:
            tasks = [(t, ctrl.task_params[n]) for n, t in ctrl.tasks.items()]
            problem = twin.build(ctrl.data, tasks, ctrl.tau0_ref)
            sol = twin.solve(problem)
            piqp_ticks += sol.iterations > 0
            fused = ctrl.qp._stack
            np.testing.assert_array_equal(fused.J, problem.stack.J)
            np.testing.assert_array_equal(fused.terms, problem.stack.terms)
            q = ctrl.qp  # the fused tick's problem: the QP's buffers
            for name, buf in (
                ("H", q._H),
                ("c", q._c),
                ("G", q._calA),
                ("p", q._p),
                ("g_lo", q._g_lo),
                ("g_hi", q._g_hi),
                ("x_lo", q._x_lo),
                ("x_hi", q._x_hi),
            ):
                np.testing.assert_array_equal(buf, getattr(problem, name), err_msg=name)
            np.testing.assert_array_equal(out.tau, sol.tau)
            assert out.diagnostics["task_residuals"] == task_residuals(problem, sol)
            assert out.diagnostics["qp_status"] == sol.status
        backend.write(out.tau)
        backend.step()
    assert robot_name != "wip7" or piqp_ticks > 20
    stack = ctrl.qp._stack
    assert "gaze" not in stack.names or stack.active[stack.names.index("gaze")]


@pytest.mark.parametrize("robot_name, scenario", [("krang", "cup-tray"), ("wip7", "goal")])
def test_tick_following_the_prediction_equals_sampling_then_build_solve(robot_name, scenario):
    """The controller's tick (`build_solve_following`: the θ references and τ0 sampled from the
    MPC's prediction inside the compiled call) against `HighLevelTargets.at` + the CoM-angle
    task's `set_reference` + `build_solve` on a twin QP, tick by tick of a closed loop: the
    same references, τ0 (clamped as `clamp_tau0`), problem and torques, bit for bit. A change
    of the task params makes the next tick prepare the stack again (`build_solve`)."""
    rig = prepare_scenario(robot_name, scenario)
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    twin = WeightedTaskQp(ctrl.wip, ctrl.qp.joint_lo, ctrl.qp.joint_hi)
    calls = {"build_solve": 0, "build_solve_following": 0}

    def counting(name):
        fn = getattr(ctrl.qp, name)

        def counted(*args):
            calls[name] += 1
            return fn(*args)

        return counted

    for name in calls:
        setattr(ctrl.qp, name, counting(name))
    ctrl.reset(backend.read(), targets)
    for tick in range(150):
        if tick == 100:  # a live-tuned weight: the gains are derived again
            ctrl.task_params["posture"] = replace(ctrl.task_params["posture"], weight=2.0)
        twin.prev_qdd = ctrl.qp.prev_qdd.copy()
        state = backend.read()
        out = ctrl.step(state, targets)
        assert "error" not in out.diagnostics
        refs = ctrl.hl.at(state.t_s)
        assert ctrl.refs_now == refs
        np.testing.assert_array_equal(ctrl.tasks["com_angle"].target_vector, refs[:3])
        tasks = [(t, ctrl.task_params[n]) for n, t in ctrl.tasks.items()]
        problem, sol = twin.build_solve(ctrl.data, tasks, refs[3])
        assert problem.tau0 == ctrl.qp.clamp_tau0(refs[3]) == ctrl.qp._problem_of_stack.tau0
        q = ctrl.qp
        for name, buf in (
            ("H", q._H),
            ("c", q._c),
            ("G", q._calA),
            ("p", q._p),
            ("g_lo", q._g_lo),
            ("g_hi", q._g_hi),
            ("x_lo", q._x_lo),
            ("x_hi", q._x_hi),
        ):
            np.testing.assert_array_equal(buf, getattr(problem, name), err_msg=name)
        np.testing.assert_array_equal(out.tau, sol.tau)
        backend.write(out.tau)
        backend.step()
    # the first tick and the one after the change prepared the stack; the others followed
    assert calls == {"build_solve": 2, "build_solve_following": 148}


def test_tick_following_clamps_tau0_as_clamp_tau0(krang_rig):
    """A τ0 beyond what leaves τ1 room within the wheel limits (eq 5) is clamped, and |τ1|'s
    limit set from the clamped τ0, as `clamp_tau0` and `tau1_limit` do."""
    ctrl = krang_rig.controller
    qp, hl = ctrl.qp, ctrl.hl
    stack = qp.prepared_stack(tuple(ctrl.task_params[n] for n in ctrl.tasks))
    assert stack is not None
    for tau0 in (1e6, -1e6, 0.3 * qp._tau0_cap, -0.0):
        rows = hl.rows.copy()
        rows[3] = tau0
        clamped = qp.clamp_tau0(tau0)  # (from the previous solution's |τ1|, as the tick's)
        problem, _, refs = qp.build_solve_following(
            ctrl.data, stack, rows, 0.5, list(ctrl.tasks).index("com_angle")
        )
        assert refs[3] == tau0
        assert problem.tau0 == clamped
        assert qp._gamma_lim[0] == qp.tau1_limit(clamped)


@pytest.mark.parametrize("reserve_frac", [0.0, 0.1])
def test_yaw_cap_gives_balance_the_wheels_first(reserve_frac):
    """Eq 5 shares each wheel's torque between τ1 (balance) and τ0 (yaw): τ0's cap is the
    whole cap while |τ1| is small, shrinks to zero as the previous |τ1| takes the wheel limit,
    and leaves τ1 the reserve to grow into."""
    lim, r_over_l = 150.0, 0.25 / 0.68
    cap, reserve = 0.5 * lim / r_over_l, reserve_frac * lim
    caps = [
        qp_kernel.yaw_cap(cap, lim, t1, reserve, r_over_l) for t1 in np.linspace(0, 2 * lim, 61)
    ]
    assert caps[0] == cap
    assert np.all(np.diff(caps) <= 0.0)
    assert caps[-1] == 0.0
    for t1, c in zip(np.linspace(0, 2 * lim, 61), caps, strict=True):
        if c > 0.0:  # τ1 keeps its room
            assert qp_kernel.tau1_limit(c, False, r_over_l, lim) >= t1 + 2 * reserve - 1e-9
    assert qp_kernel.yaw_cap(cap, lim, 0.0, reserve, 0.0) == 0.0  # planar
