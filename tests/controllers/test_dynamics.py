"""Minimal-coordinate dynamics (eq 2-7, 9-10, III-B-2) against direct computation and MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from controllers.dynamics import WipModel, isolated_manipulator, wheel_accelerations
from robots import load_robot

ROBOTS = ["wip7", "krang"]


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request):
    return load_robot(request.param, cup=False)


@pytest.fixture(scope="module")
def wip(robot):
    return WipModel.from_robot(robot)


def random_state(robot, wip, rng, speed=1.0):
    """A Pinocchio state that satisfies the rolling constraint (v = J_tf qd_min)."""
    data = robot.make_mj_data()
    q, _ = robot.mj_to_pin(data.qpos, data.qvel)
    q1 = rng.uniform(-0.4, 0.4)
    psi = 0.0 if wip.planar else rng.uniform(-np.pi, np.pi)
    if wip.planar:
        q[0], q[2] = rng.uniform(-2, 2), q1
    else:
        q[:2] = rng.uniform(-2, 2, 2)
        rot = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
        rot = rot @ np.array([[np.cos(q1), 0, np.sin(q1)], [0, 1, 0], [-np.sin(q1), 0, np.cos(q1)]])
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, rot.ravel())
        q[3:6], q[6] = quat[1:], quat[0]
    q[list(wip.iq_body)] += rng.uniform(-0.3, 0.3, len(wip.iq_body))
    qd_min = speed * rng.normal(size=wip.n_min)
    return q, wip.transform_jacobian(q1) @ qd_min, qd_min


def test_minimal_state_round_trip(robot, wip):
    rng = np.random.default_rng(0)
    data = wip.create_data()
    for _ in range(20):
        q, v, qd_min = random_state(robot, wip, rng)
        wip.compute(data, q, v)
        np.testing.assert_allclose(data.qd_min, qd_min, atol=1e-12)
        np.testing.assert_allclose(data.J_tf @ data.qd_min, v, atol=1e-12)


def test_dynamics_match_full_model_projection(robot, wip):
    """A, h of eq 3 equal J_tfᵀ(M J_tf, M J̇ qd + nle + D v) at the true (world) configuration."""
    import pinocchio as pin

    rng = np.random.default_rng(1)
    data = wip.create_data()
    pd = wip.pin_model.createData()
    for _ in range(10):
        q, v, qd_min = random_state(robot, wip, rng)
        wip.compute(data, q, v)
        M = pin.crba(wip.pin_model, pd, q)
        M = np.triu(M) + np.triu(M, 1).T
        nle = pin.nle(wip.pin_model, pd, q, v)
        J = data.J_tf
        np.testing.assert_allclose(data.A, J.T @ M @ J, atol=1e-9 * np.abs(data.A).max())
        Jdv = wip.transform_jacobian_dot_v(data.q1, qd_min)
        h_ref = J.T @ (M @ Jdv + nle + wip.damping_v * v)
        np.testing.assert_allclose(data.h, h_ref, atol=1e-9 * (1 + np.abs(h_ref).max()))


def test_transform_jacobian_dot_is_time_derivative(wip):
    rng = np.random.default_rng(2)
    for _ in range(5):
        q1, qd = rng.uniform(-0.5, 0.5), rng.normal(size=wip.n_min)
        eps = 1e-6
        k = wip.n_wheel_coords
        dJ = wip.transform_jacobian(q1 + eps * qd[k]) - wip.transform_jacobian(q1 - eps * qd[k])
        np.testing.assert_allclose(
            wip.transform_jacobian_dot_v(q1, qd), dJ @ qd / (2 * eps), atol=1e-7
        )


def test_isolated_manipulator_equals_direct_elimination(robot, wip):
    """eq 7's block formulas == eliminating ẍ (and ψ̈) from eq 6 by a linear solve."""
    rng = np.random.default_rng(3)
    data = wip.create_data()
    k, n = wip.n_wheel_coords, wip.n_body
    for _ in range(20):
        q, v, _ = random_state(robot, wip, rng)
        wip.compute(data, q, v)
        tau0 = 0.0 if wip.planar else rng.normal() * 20
        calA, p = isolated_manipulator(wip, data.A, data.h, tau0)
        qdd = rng.normal(size=n)
        gamma = calA @ qdd + p
        # Direct: unknowns [ẅ (k), Γ (n)]; rows of eq 6 with the wheel rows' torques in Γ[0].
        rhs = -data.h - data.A[:, k:] @ qdd
        lhs = np.zeros((k + n, k + n))
        lhs[:, :k] = data.A[:, :k]
        lhs[0, k] = 1.0 / wip.wheel_radius_m  # x row: ... = -τ1/R
        lhs[k:, k:] = -np.eye(n)
        if k == 2:
            rhs[1] += tau0
        sol = np.linalg.solve(lhs, rhs)
        np.testing.assert_allclose(gamma, sol[k:], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(
            wheel_accelerations(wip, data.A, data.h, qdd, tau0, gamma[0]), sol[:k], atol=1e-9
        )


def test_zero_dynamics_identity(robot, wip):
    """eq 9-10: R·(x row) + (q1 row) eliminates τ1; the coefficients match eq 10's closed form."""
    rng = np.random.default_rng(4)
    data = wip.create_data()
    R, k = wip.wheel_radius_m, wip.n_wheel_coords
    worst = 0.0
    for _ in range(20):
        q, v, _ = random_state(robot, wip, rng, speed=0.0)
        wip.compute(data, q, v)
        lam = data.wipm
        M, Z, X = lam["M"], lam["Z_com"], lam["X_com"]
        coeff_x = R * data.A[0, 0] + data.A[k, 0]
        expected = R * (lam["m_w"] + lam["I_w"] / R**2 + M) + M * Z
        worst = max(worst, abs(coeff_x - expected) / expected)
        # Gravity: R Q_x + Q_q1 = -M g X_com (static, v = 0).
        gravity = R * data.h[0] + data.h[k]
        np.testing.assert_allclose(gravity, -M * 9.81 * X, rtol=1e-9, atol=1e-9)
    assert worst < 1e-9, f"eq 10 ẍ coefficient residual {worst:.2e}"


def test_minimal_model_predicts_mujoco_accelerations(robot, wip):
    """Random torques for 1 s in MuJoCo; A⁻¹(Bτ - h) vs MuJoCo's qacc in minimal coordinates.

    MuJoCo's qacc (full coordinates, soft wheel contact) is mapped to minimal coordinates by
    least squares on v̇ = J_tf q̈ + J̇_tf q̇. What bounds the mismatch: the wheel contact is soft
    (the axle bounces by fractions of a mm, an acceleration the rolling model has not got) and
    slips slightly; A is ill-conditioned (light distal links), so accelerations amplify that.
    In force space (A q̈_mujoco + h - Bτ, eq 3's residual) the mismatch is a small fraction of
    the gravity and Coriolis torques h.
    """
    from server.backends import SimBackend

    rng = np.random.default_rng(5)
    backend = SimBackend(robot)
    data = wip.create_data()
    m, d = backend.model, backend.data
    acc_err, acc_scale, force_err, force_scale = [], [], [], []
    noise = np.zeros(m.nu)
    q0 = d.qpos[[robot.mj_joint_qpos_adr(n) for n in robot.actuator_names]].copy()
    limits = robot.torque_limits_nm
    for i in range(1000):
        if i % 100 == 0:
            noise = rng.uniform(-0.03, 0.03, m.nu) * limits
        # Random torques on top of a joint PD that keeps the arms from collapsing (the model
        # must predict MuJoCo whatever the torques are; the PD only keeps the pose sensible).
        q_act = d.qpos[[robot.mj_joint_qpos_adr(n) for n in robot.actuator_names]]
        tau = (
            noise - 0.5 * limits * (q_act - q0) - 0.05 * limits * d.qvel[robot.actuator_dof_adr_mj]
        )
        mujoco.mj_forward(m, d)
        wip.compute(data, *robot.mj_to_pin(d.qpos, d.qvel))
        # ...and a crude CoM-angle PD on the wheels so that it stays up for the whole second.
        balance = (1500.0 * data.theta + 300.0 * data.theta_dot) / len(wip.act_wheels)
        tau[list(wip.act_wheels)] = noise[list(wip.act_wheels)] + balance
        tau = np.clip(tau, -limits, limits)
        backend.write(tau)
        mujoco.mj_forward(m, d)
        if _body_touches_floor(robot, d):
            break  # a fallen robot is in contact the rolling model does not describe
        state = backend.read()
        wip.compute(data, state.q, state.v)
        qdd_mj = _mujoco_qacc_in_minimal(robot, wip, data, d)
        if i >= 50:  # the wheel contact settles in the first tens of ms
            qdd_model = np.linalg.solve(data.A, data.B @ tau - data.h)
            acc_err.append(np.abs(qdd_model - qdd_mj).max())
            acc_scale.append(np.abs(qdd_mj).max())
            force_err.append(np.abs(data.A @ qdd_mj + data.h - data.B @ tau).max())
            force_scale.append(np.abs(data.h).max())
        backend.step()
    rel_force = np.median(force_err) / np.median(force_scale)
    rel_acc = np.median(acc_err) / np.median(acc_scale)
    print(
        f"\n{robot.name}: eq 3 residual median {np.median(force_err):.3g} N·m "
        f"({rel_force:.2%} of |h|), p99 {np.percentile(force_err, 99):.3g}; "
        f"accelerations median |Δq̈|∞ {np.median(acc_err):.3g} ({rel_acc:.1%})"
    )
    assert len(force_err) >= 250, "fell before 0.3 s"
    assert rel_force < 0.02 and rel_acc < 0.1


def _body_touches_floor(robot, d) -> bool:
    m = robot.mj_model
    wheels = {
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in robot.frames["wheel_bodies"]
    }
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    for c in d.contact[: d.ncon]:
        other = c.geom2 if c.geom1 == floor else c.geom1 if c.geom2 == floor else None
        if other is not None and m.geom_bodyid[other] not in wheels:
            return True
    return False


def _mujoco_qacc_in_minimal(robot, wip, data, d):
    qacc = d.qacc[: robot.nv_robot].copy()
    if robot.has_free_root:  # v_local = Rᵀ v_world ⇒ v̇_local = Rᵀ a_world - ω × v_local
        _, v_pin = robot.mj_to_pin(d.qpos, d.qvel)
        rot = robot.velocity_map_pin_to_mj(d.qpos)[:3, :3]
        qacc[:3] = rot @ qacc[:3] - np.cross(v_pin[3:6], v_pin[:3])
    rhs = qacc - wip.transform_jacobian_dot_v(data.q1, data.qd_min)
    return np.linalg.lstsq(data.J_tf, rhs, rcond=None)[0]


def test_theta_dot_matches_finite_differences_along_a_trajectory(robot, wip):
    """θ̇ from J_com (III-B-2) equals the finite difference of θ(q) along a smooth motion."""
    rng = np.random.default_rng(6)
    q, _, _ = random_state(robot, wip, rng, speed=0.0)
    qd_min = rng.normal(size=wip.n_min)
    data = wip.create_data()
    eps = 1e-6
    for _ in range(5):
        v = wip.transform_jacobian(wip.heading_pitch_from_q(q)[1]) @ qd_min
        wip.compute(data, q, v)
        theta_dot = data.theta_dot
        thetas = []
        for sign in (-1.0, 1.0):
            q_eps = pin_integrate(wip, q, sign * eps * v)
            wip.compute(data, q_eps, v)
            thetas.append(data.theta)
        assert theta_dot == pytest.approx((thetas[1] - thetas[0]) / (2 * eps), rel=1e-5, abs=1e-7)
        q = on_flat_ground(wip, pin_integrate(wip, q, 0.05 * v))  # move along the trajectory


def pin_integrate(wip, q, dv):
    import pinocchio as pin

    return pin.integrate(wip.pin_model, q, dv)


def on_flat_ground(wip, q):
    """Drop the roll that a finite step of a constant twist accumulates (second order)."""
    if wip.planar:
        return q
    psi, q1 = wip.heading_pitch_from_q(q)
    rot = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
    rot = rot @ np.array([[np.cos(q1), 0, np.sin(q1)], [0, 1, 0], [-np.sin(q1), 0, np.cos(q1)]])
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rot.ravel())
    q = q.copy()
    q[3:6], q[6] = quat[1:], quat[0]
    return q


def _recorded_states(robot, wip, rng, n):
    """Pinocchio states of a MuJoCo rollout under random torques (v off the rolling constraint
    by the contact's slip and bounce, unlike `random_state`)."""
    from server.backends import SimBackend

    backend = SimBackend(robot)
    m, d = backend.model, backend.data
    states = []
    for i in range(n):
        if i % 25 == 0:
            backend.write(rng.uniform(-0.05, 0.05, m.nu) * robot.torque_limits_nm)
        mujoco.mj_step(m, d)
        state = backend.read()
        states.append((state.q.copy(), state.v.copy()))
    return states


def _max_rel_diff(new, ref, floor: float = 1e-300) -> float:
    """Max |new - ref| over the array, relative to max |ref| (scalars: to |ref|), or to
    `floor` when that is larger."""
    new, ref = np.asarray(new, dtype=float), np.asarray(ref, dtype=float)
    scale = max(float(np.abs(ref).max()), floor)
    return float(np.abs(new - ref).max()) / scale


SCALAR_FLOOR = 1e-3
COMPUTE_OUTPUTS = (
    "A",
    "h",
    "B",
    "q_h",
    "q_body",
    "qd_min",
    "J_tf",
    "psi",
    "q1",
    "X0_m",
    "Y0_m",
    "axle_in_world_m",
    "com_body_in_heading_m",
    "com_body_vel_in_heading",
    "J_com_body",
    "com_body_drift",
    "theta",
    "theta_dot",
    "J_theta",
    "theta_drift",
)


def test_compiled_compute_equals_numpy_reference(robot, wip):
    """`WipModel.compute` (compiled, its own rigid-body passes) == `compute_reference`
    (Pinocchio + numpy) within 1e-10 relative on 150 random rolling states and 150 recorded
    MuJoCo states, every output and λ(q). Scalars that cross zero (θ, X_com, ...) are
    compared relative to at least 1 mrad / 1 mm / 1 unit of theirs (1e-15 absolute)."""
    from controllers.dynamics import compute_reference

    rng = np.random.default_rng(11)
    states = [random_state(robot, wip, rng, speed=2.0)[:2] for _ in range(150)]
    states += _recorded_states(robot, wip, rng, 150)
    data, ref = wip.create_data(), wip.create_data()
    worst = {}
    for q, v in states:
        wip.compute(data, q, v)
        compute_reference(wip, ref, q, v)
        for name in COMPUTE_OUTPUTS:
            d = _max_rel_diff(getattr(data, name), getattr(ref, name), SCALAR_FLOOR)
            worst[name] = max(worst.get(name, 0.0), d)
        assert data.wipm.keys() == ref.wipm.keys()
        for key, value in ref.wipm.items():
            worst[f"wipm.{key}"] = max(
                worst.get(f"wipm.{key}", 0.0), _max_rel_diff(data.wipm[key], value, SCALAR_FLOOR)
            )
        np.testing.assert_array_equal(data.v_body, ref.v_body_pin)
    # two rigid-body implementations (world-frame passes vs Pinocchio's local ones) agree to
    # rounding: worst 6e-12 (θ's drift, a difference of products) on these states
    bad = {k: v for k, v in worst.items() if not v <= 1e-10}
    assert not bad, f"compiled vs reference relative differences {bad}"


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_controller_lambda_is_the_dynamics_lambda(robot_name):
    """The MPC's λ(q) (`HierarchicalController.wipm_params`, read from the compiled compute's
    buffers) is `dynamics.wipm_lambda` of the same state, the body's yaw inertia being the
    whole robot's a_ψψ less the wheels' m_w (L/2)² + I_w/2 + I_w (L/2R)² and M X_com² (III-B-2)."""
    from controllers.dynamics import wipm_lambda
    from controllers.hierarchical import HierarchicalController

    robot = load_robot(robot_name, cup=False)
    ctrl = HierarchicalController(robot)
    rng = np.random.default_rng(7)
    for _ in range(5):
        q, v, _ = random_state(robot, ctrl.wip, rng)
        ctrl.wip.compute(ctrl.data, q, v)
        lam, p = wipm_lambda(ctrl.wip, ctrl.data), ctrl.wipm_params()
        assert (p.R, p.m_w, p.I_w, p.M, p.X_com, p.Z_com, p.I, p.L_track) == (
            lam["R"],
            lam["m_w"],
            lam["I_w"],
            lam["M"],
            lam["X_com"],
            lam["Z_com"],
            lam["I"],
            lam["L"],
        )
        half = lam["L"] / 2
        wheels = lam["m_w"] * half**2 + lam["I_w"] / 2 + lam["I_w"] * (half / lam["R"]) ** 2
        want = max(lam["I_yaw"] - wheels - lam["M"] * lam["X_com"] ** 2, 1.0)
        assert p.I_yaw == (pytest.approx(want, rel=1e-14) if not ctrl.wip.planar else 0.0)


def _dense_sum(terms) -> float:
    """Σ of the terms in order, from +0.0 (the compiled loops' sums)."""
    total = 0.0
    for term in terms:
        total += term
    return total


def test_projection_loop_order_gives_the_column_sums_bit_for_bit(wip):
    """`dynamics_kernel.project_dynamics` (eq 3) runs its loops along contiguous memory; every
    entry of M J_tf, A = J_tfᵀ M J_tf and h = J_tfᵀ f must still be the sum over J_tf's
    nonzeros of its column in order, to the last bit, on random inputs."""
    from controllers import dynamics_kernel

    rng = np.random.default_rng(5)
    data = wip.create_data()
    nv, n_min = data.J_tf.shape
    col_ptr, rows = data.jtf_col_ptr, data.jtf_rows
    for _ in range(3):
        M = rng.normal(size=(nv, nv))
        M = M + M.T  # symmetric to the bit, as the rigid-body pass writes it
        nle, damping, v = rng.normal(size=nv), rng.uniform(0, 2, nv), rng.normal(size=nv)
        q1, qd_min = rng.uniform(-0.4, 0.4), rng.normal(size=n_min)
        J = wip.transform_jacobian(q1)
        MJ, f, A, h = np.zeros((nv, n_min)), np.zeros(nv), np.zeros((n_min, n_min)), np.zeros(n_min)
        dynamics_kernel.project_dynamics(
            M, nle, J, col_ptr, rows, damping, v, qd_min, q1, wip.planar, MJ, f, A, h
        )
        col = [rows[col_ptr[j] : col_ptr[j + 1]] for j in range(n_min)]
        MJ_ref = np.array(
            [
                [_dense_sum(M[i, r] * J[r, j] for r in col[j]) for j in range(n_min)]
                for i in range(nv)
            ]
        )
        A_ref = np.array(
            [
                [_dense_sum(J[r, i] * MJ_ref[r, j] for r in col[i]) for j in range(n_min)]
                for i in range(n_min)
            ]
        )
        h_ref = np.array([_dense_sum(J[r, i] * f[r] for r in col[i]) for i in range(n_min)])
        assert MJ.tobytes() == MJ_ref.tobytes()
        assert A.tobytes() == A_ref.tobytes()
        assert h.tobytes() == h_ref.tobytes()
