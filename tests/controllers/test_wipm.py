"""WIPM (paper eq 11-15): analytic Jacobians, energy, zero-dynamics consistency, parameters."""

import math

import numpy as np
import pytest

from controllers import wipm
from controllers.errors import ControllerError, InvalidParameterError, NonFiniteError

PARAMS = wipm.WipmParams.krang_like()
RNG = np.random.default_rng(7)


def _central_difference(fun, z, eps=1e-6):
    cols = []
    for j in range(z.size):
        dz = np.zeros_like(z)
        dz[j] = eps
        cols.append((fun(z + dz) - fun(z - dz)) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("nx,nu", [(4, 1), (8, 2)])
def test_jacobians_match_central_differences(nx, nu):
    dt = 0.01
    for _ in range(5):
        X = RNG.uniform(-0.6, 0.6, nx)
        u = RNG.uniform(-2.0, 2.0, nu)
        fx, fu = wipm.jacobians(PARAMS, X, u, dt)
        fx_fd = _central_difference(lambda z, u=u: wipm.step(PARAMS, z, u, dt), X)
        fu_fd = _central_difference(lambda z, X=X: wipm.step(PARAMS, X, z, dt), u)
        np.testing.assert_allclose(fx, fx_fd, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(fu, fu_fd, rtol=1e-6, atol=1e-9)


def test_planar_and_spatial_models_agree_without_spin():
    X4 = np.array([0.1, -0.3, 1.0, 0.7])
    X8 = np.array([1.0, 0.0, 0.1, 0.7, 0.0, -0.3, 1.0, 0.0])
    f4 = wipm.continuous_dynamics(PARAMS, X4, [0.4])
    f8 = wipm.continuous_dynamics(PARAMS, X8, [0.4, 0.0])
    assert f8[wipm.SP_X_DOT] == pytest.approx(f4[wipm.PL_X_DOT], rel=1e-14)
    assert f8[wipm.SP_X0] == pytest.approx(0.7)


def test_zero_dynamics_hold_for_any_wheel_torque_and_friction_cancels():
    """eq 14 is eq 11 + eq 12 with τ1 and the wheel friction eliminated (module docstring)."""
    for _ in range(10):
        X = RNG.uniform(-0.8, 0.8, 4)
        tau1 = RNG.uniform(-100.0, 100.0)
        x_ddot, theta_ddot = wipm.planar_forward_dynamics(PARAMS, X, tau1)
        f = wipm.continuous_dynamics(PARAMS, X, [theta_ddot])
        assert f[wipm.PL_X_DOT] == pytest.approx(x_ddot, rel=1e-10, abs=1e-10)


def test_unforced_frictionless_wipm_conserves_energy():
    """Checks the signs of eq 11-12 (the paper's +R M X_com θ̇² would break this)."""
    params = PARAMS.with_lambda(X_com=0.0, Z_com=0.55, I=55.0)
    params = wipm.WipmParams(**{**params.__dict__, "c_wheel": 0.0})
    X = np.array([0.3, 0.5, 0.0, -0.2])

    def rate(X):
        x_ddot, theta_ddot = wipm.planar_forward_dynamics(params, X, 0.0)
        return np.array([X[1], theta_ddot, X[3], x_ddot])

    e0 = wipm.planar_energy(params, X)
    h = 1e-3
    for _ in range(1500):  # RK4, 1.5 s of a falling-and-swinging pendulum
        k1 = rate(X)
        k2 = rate(X + 0.5 * h * k1)
        k3 = rate(X + 0.5 * h * k2)
        k4 = rate(X + h * k3)
        X = X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs(X[0]) > 0.5  # it did move a lot
    assert wipm.planar_energy(params, X) == pytest.approx(e0, rel=1e-8)


def test_alpha_beta_follow_eq_14_with_total_wheel_mass():
    p = PARAMS
    assert p.alpha == pytest.approx(p.R / (p.M * p.L) * (p.M + p.m_w + p.I_w / p.R**2))
    assert p.beta == pytest.approx(p.I / (p.M * p.L))


def test_yaw_dynamics_spin_damping_and_inertia():
    X = np.zeros(8)
    X[wipm.SP_PSI_DOT] = 1.0
    f = wipm.continuous_dynamics(PARAMS, X, [0.0, 0.0])
    inertia = PARAMS.yaw_inertia(0.0)
    half = PARAMS.L_track / (2 * PARAMS.R)
    assert inertia == pytest.approx(
        PARAMS.I_yaw
        + PARAMS.m_w * (PARAMS.L_track / 2) ** 2
        + PARAMS.I_w / 2
        + PARAMS.I_w * half**2
    )
    assert f[wipm.SP_PSI_DOT] == pytest.approx(-2 * PARAMS.c_wheel * half**2 / inertia)
    X[wipm.SP_X_DOT] = 0.5
    X[wipm.SP_PSI] = 0.3
    f = wipm.continuous_dynamics(PARAMS, X, [0.0, 10.0])
    assert f[wipm.SP_X0] == pytest.approx(0.5 * math.cos(0.3))
    assert f[wipm.SP_Y0] == pytest.approx(0.5 * math.sin(0.3))


def test_linearize_upright_is_unstable_pendulum_chain():
    A, B = wipm.linearize_upright(PARAMS)
    assert A[wipm.PL_X_DOT, wipm.PL_THETA] == pytest.approx(PARAMS.g / (PARAMS.alpha + 1))
    assert B[wipm.PL_X_DOT, 0] == pytest.approx(-(PARAMS.beta + PARAMS.R) / (PARAMS.alpha + 1))
    A8, B8 = wipm.linearize_upright(PARAMS, spatial=True)
    assert A8.shape == (8, 8) and B8.shape == (8, 2)


def test_with_lambda_refreshes_only_lambda():
    p = PARAMS.with_lambda(X_com=0.05, Z_com=0.6, I=58.0, I_yaw=7.0)
    assert (p.X_com, p.Z_com, p.I, p.I_yaw, p.M) == (0.05, 0.6, 58.0, 7.0, PARAMS.M)
    assert p.theta_com_rad == pytest.approx(math.atan2(0.05, 0.6))


def test_bad_parameters_raise_with_evidence():
    with pytest.raises(InvalidParameterError) as err:
        wipm.WipmParams(R=-0.25, m_w=1, I_w=0.1, M=10, X_com=0, Z_com=0.5, I=3)
    assert err.value.evidence["field"] == "R"
    with pytest.raises(NonFiniteError):
        wipm.WipmParams(R=0.25, m_w=1, I_w=0.1, M=float("nan"), X_com=0, Z_com=0.5, I=3)
    with pytest.raises(ControllerError):
        wipm.step(PARAMS, np.zeros(5), [0.0], 0.01)


def test_packed_checked_is_packed_for_bit_for_bit_and_raises_its_errors():
    """The MPC's re-solves pack λ(q) without a WipmParams: the same vector, the same errors."""
    for _ in range(200):
        values = list(PARAMS.field_values())
        values[4], values[5] = RNG.normal(0.0, 0.05), RNG.uniform(0.3, 0.9)  # X_com, Z_com
        values[6], values[10] = RNG.uniform(20.0, 80.0), RNG.uniform(1.0, 10.0)  # I, I_yaw
        for spatial in (False, True):
            packed = wipm.packed_checked(tuple(values), spatial)
            assert packed == tuple(wipm.WipmParams(*values).packed_for(spatial).tolist())
    bad = {"R": -0.25, "M": float("nan"), "I_yaw": float("inf"), "c_wheel": -1.0}
    for name, value in bad.items():
        values = dict(zip(wipm._WIPM_FIELDS, PARAMS.field_values(), strict=True), **{name: value})
        with pytest.raises(ControllerError) as err:
            wipm.packed_checked(tuple(values.values()), True)
        assert err.value.evidence["field"] == name
    no_yaw = list(PARAMS.field_values())
    no_yaw[2] = no_yaw[9] = no_yaw[10] = 0.0  # no wheel inertia, no track, no body yaw inertia
    assert wipm.packed_checked(tuple(no_yaw), False)[wipm.P_IPSI0] == 0.0
    with pytest.raises(InvalidParameterError, match="yaw inertia"):  # 3D needs I_ψ0 > 0
        wipm.packed_checked(tuple(no_yaw), True)
    with pytest.raises(NonFiniteError, match="overflow"):
        wipm.packed_checked((*PARAMS.field_values()[:4], 1e200, *PARAMS.field_values()[5:]), True)
