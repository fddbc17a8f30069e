"""Wheeled Inverted Pendulum Model (WIPM): the high-level controller's model (paper §III-B).

The full robot is seen as one link of mass M, CoM distance L from the wheel axle and inertia I
about the axle, on a wheel pair (paper Fig. 2c). Parameters λ(q) = (X_com, Z_com, I) and the yaw
inertia are refreshed from the full robot (`WipmParams.with_lambda`); θ, θ̇ are states.

Conventions: wheel masses/inertias are totals of both wheels (eq 10 writes 2m_w, 2I_w for the
per-wheel values; eq 11-14 use the totals). θ > 0 leans forward (+x). ψ is CCW about +z.

Derivation (Lagrange, generalized coordinates x (wheel-axle travel), θ, ψ; rolling without slip):
    T = ½(m_w + I_w/R² + M) ẋ² + M L cosθ ẋ θ̇ + ½ I θ̇² + ½ I_ψ(θ) ψ̇²,   V = M g L cosθ,
with X_com = L sinθ, Z_com = L cosθ. The motor torque τ1 (eq 5) and the viscous wheel friction
(c per wheel on the wheel-base relative speed ẋ/R - θ̇) act between wheel and base, so their
generalized forces are (-τ/R on x, +τ on θ), exactly like eq 9's right-hand side:
    eq 11:  R(m_w + I_w/R² + M) ẍ + R M Z_com θ̈ - R M X_com θ̇² = -τ1 - 2c(ẋ/R - θ̇)
    eq 12:  M Z_com ẍ + I θ̈ - M g X_com                         =  τ1 + 2c(ẋ/R - θ̇)
Adding them eliminates τ1 *and the friction* (both are internal wheel-base torques), giving the
zero dynamics (eq 13), divided by M L as in eq 14:
    (α + cosθ) ẍ + (β + R cosθ) θ̈ = g sinθ + R sinθ θ̇²,
    α = R/(M L) (M + m_w + I_w/R²),   β = I/(M L).
Two slips of the paper are corrected here (dimension check and `test_wipm.py` energy test):
eq 11 has +R M X_com θ̇² (the centripetal term of the CoM is -L sinθ θ̇², so it is -), and eq 13
dropped the R of R M Z_com θ̈ (eq 13/14's "M Z_com + I" adds N to N·m; β + cosθ adds m to 1).
The field notes' α slip of the authors' code (R/L + m + I_w/R²) is not repeated.

Planar model (eq 15): X = [θ, θ̇, x, ẋ], u = [θ̈], ẋ' = (g sθ + R sθ θ̇² - (β + R cθ) u)/(α + cθ).

3D model (§III-B end): X = [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0], u = [θ̈_ref, τ0]. The ψ row of eq 3/6
for a single link (d/dt ∂T/∂ψ̇ plus friction) is
    I_ψ(θ) ψ̈ + I_ψ'(θ) θ̇ ψ̇ + 2c (L_track/(2R))² ψ̇ = τ0,
    I_ψ(θ) = I_yaw + M L² sin²θ + m_w (L_track/2)² + I_w/2 + I_w (L_track/(2R))²,
with I_yaw the body's yaw inertia about the vertical through its CoM, M L² sin²θ the parallel-axis
term of the leaning CoM, m_w (L/2)² the wheel masses off the axis, I_w/2 the wheels' transverse
inertia (thin disks: half the spin inertia) and I_w (L/2R)² the wheel spin induced by yaw
(φ̇_L,R = (ẋ ∓ ψ̇ L/2)/R). The friction on φ̇_L,R - θ̇ gives, through eq 4's ψ row, the spin damping
2c (L/2R)² ψ̇; in the x/θ rows it cancels as above. Spin also adds the centrifugal terms the paper
drops (footnote 1, "function of ψ̇²"): -M L sinθ ψ̇² in eq 11 and -M L² sinθ cosθ ψ̇² in eq 12, so
    (α + cθ) ẍ + (β + R cθ) θ̈ = g sθ + R sθ θ̇² + (R + L cθ) sθ ψ̇².
They vanish at ψ̇ = 0 and cost nothing. Ẋ0 = ẋ cosψ, Ẏ0 = ẋ sinψ.
τ0 is the generalized force of eq 6's ψ row; by eq 4, τ0 = (L_track/(2R)) (τ_R - τ_L), i.e. the
authors' τ_L,R = ∓(R/L) τ0 - τ1/2 (the sign of eq 5's τ0 is the opposite one).

Discretization (§III-B): explicit Euler X_{i+1} = X_i + Δt f_c(X_i, u_i), so f_x = I + Δt ∂f_c/∂X
and f_u = Δt ∂f_c/∂u, both analytic here.

The numba kernels take a packed parameter vector (`WipmParams.packed()`). Numba's cache does not
notice edits of kernels called from other modules: delete `__pycache__` after editing these.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, fields, replace

import numpy as np
from numba import njit

from controllers.errors import InvalidParameterError, NonFiniteError, all_finite

PLANAR_NX = 4
PLANAR_NU = 1
SPATIAL_NX = 8
SPATIAL_NU = 2

# Planar state indices [θ, θ̇, x, ẋ].
PL_THETA, PL_THETA_DOT, PL_X, PL_X_DOT = 0, 1, 2, 3
# 3D state indices [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0] (the authors' order).
SP_X, SP_PSI, SP_THETA, SP_X_DOT, SP_PSI_DOT, SP_THETA_DOT, SP_X0, SP_Y0 = range(8)

# Packed parameter vector used by the kernels.
P_R, P_G, P_ALPHA, P_BETA, P_L, P_ML2, P_IPSI0, P_SPIN_DAMP = range(8)
N_PACKED = 8

# A pendulum past 90° has fallen: rollouts beyond it are divergence, not a plan.
THETA_FALLEN_RAD = 0.5 * math.pi
GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class WipmParams:
    """WIPM parameters (eq 11-15), SI units.

    R: wheel radius [m]; m_w, I_w: total mass [kg] and spin inertia [kg m²] of the wheels;
    M: body mass [kg]; X_com, Z_com: body CoM in the heading frame w.r.t. the axle [m] (they
    define L = hypot(X_com, Z_com)); I: body inertia about the wheel axis [kg m²] (eq 13's I,
    a_{q1q1}); g [m/s²]; c_wheel: viscous friction per wheel on wheel-base speed [N m s/rad];
    L_track: wheel-to-wheel distance [m]; I_yaw: body yaw inertia about the vertical through
    the body CoM [kg m²].
    """

    R: float
    m_w: float
    I_w: float
    M: float
    X_com: float
    Z_com: float
    I: float
    g: float = GRAVITY_MPS2
    c_wheel: float = 0.5
    L_track: float = 0.0
    I_yaw: float = 0.0

    def __post_init__(self) -> None:
        for name in _WIPM_FIELDS:
            value = getattr(self, name)
            if not math.isfinite(value):
                raise NonFiniteError("WipmParams field is not finite", field=name, value=value)
        for name in ("R", "M", "I"):
            if getattr(self, name) <= 0.0:
                raise InvalidParameterError("must be > 0", field=name, value=getattr(self, name))
        for name in ("m_w", "I_w", "g", "c_wheel", "L_track", "I_yaw"):
            if getattr(self, name) < 0.0:
                raise InvalidParameterError("must be >= 0", field=name, value=getattr(self, name))
        if self.L <= 0.0:
            raise InvalidParameterError("CoM on the axle", X_com=self.X_com, Z_com=self.Z_com)

    @classmethod
    def krang_like(cls) -> WipmParams:
        """A ~142 kg Golem-Krang-like WIPM (body 133 kg, wheels 2 x 4.66 kg, R = 0.25 m).

        Example figures for tests and defaults; a controller uses `with_lambda` from the robot.
        """
        m_wheel_kg = 4.66
        return cls(
            R=0.25,
            m_w=2 * m_wheel_kg,
            I_w=2 * 0.5 * m_wheel_kg * 0.25**2,
            M=133.0,
            X_com=0.0,
            Z_com=0.55,
            I=55.0,
            g=9.81,
            c_wheel=0.5,
            L_track=0.715,
            I_yaw=6.0,
        )

    def with_lambda(
        self, X_com: float, Z_com: float, I: float, I_yaw: float | None = None
    ) -> WipmParams:
        """λ(q) from the full robot (§III-B2): CoM, inertia about the axle, yaw inertia."""
        return replace(
            self, X_com=X_com, Z_com=Z_com, I=I, I_yaw=self.I_yaw if I_yaw is None else I_yaw
        )

    @property
    def L(self) -> float:
        """CoM distance from the wheel axle [m] (eq 14)."""
        return math.hypot(self.X_com, self.Z_com)

    @property
    def theta_com_rad(self) -> float:
        """θ = atan(X_com/Z_com) of the full robot's λ(q) (§III-B2)."""
        return math.atan2(self.X_com, self.Z_com)

    @property
    def alpha(self) -> float:
        """α = R/(M L) (M + m_w + I_w/R²) (eq 14)."""
        return self.R / (self.M * self.L) * (self.M + self.m_w + self.I_w / self.R**2)

    @property
    def beta(self) -> float:
        """β = I/(M L) [m] (eq 14)."""
        return self.I / (self.M * self.L)

    def yaw_inertia(self, theta_rad: float) -> float:
        """I_ψ(θ) of the ψ̈ equation (module docstring) [kg m²]."""
        return self.packed()[P_IPSI0] + self.M * self.L**2 * math.sin(theta_rad) ** 2

    def packed(self) -> np.ndarray:
        """The parameter vector of the numba kernels (derived constants precomputed)."""
        try:
            p = np.array(packed_values(*self.field_values()))
        except ArithmeticError as exc:  # (Python floats raise on overflow, not give inf)
            raise NonFiniteError(
                "derived WIPM constants overflow", error=str(exc), params=self
            ) from exc
        if not all_finite(p):
            raise NonFiniteError("derived WIPM constants overflow", packed=p.tolist(), params=self)
        return p

    def field_values(self) -> tuple[float, ...]:
        """The fields in declaration order (`WipmParams(*p.field_values()) == p`)."""
        return tuple(getattr(self, name) for name in _WIPM_FIELDS)

    def packed_for(self, spatial: bool) -> np.ndarray:
        """`packed()`, checking the 3D model's yaw inertia is not zero."""
        p = self.packed()
        if spatial and p[P_IPSI0] <= 0.0:
            raise InvalidParameterError(
                "3D WIPM needs a yaw inertia", I_yaw=self.I_yaw, L_track=self.L_track, I_w=self.I_w
            )
        return p


_WIPM_FIELDS = tuple(f.name for f in fields(WipmParams))  # dataclasses.fields per call is slow


def packed_values(
    R: float,
    m_w: float,
    I_w: float,
    M: float,
    X_com: float,
    Z_com: float,
    I: float,
    g: float,
    c_wheel: float,
    L_track: float,
    I_yaw: float,
) -> tuple[float, ...]:
    """The kernels' parameter vector of these WipmParams fields, in P_* order: eq 14's α, β,
    L, M L², the yaw inertia without the body's pitch term and the wheels' spin damping
    (Python floats: the one formula, `packed` and `packed_checked` both use it)."""
    L = math.hypot(X_com, Z_com)
    half_track_over_r = 0.5 * L_track / R
    return (
        R,
        g,
        R / (M * L) * (M + m_w + I_w / R**2),
        I / (M * L),
        L,
        M * L**2,
        I_yaw + m_w * (0.5 * L_track) ** 2 + 0.5 * I_w + I_w * half_track_over_r**2,
        2.0 * c_wheel * half_track_over_r**2,
    )


def packed_checked(values: tuple[float, ...], spatial: bool) -> tuple[float, ...]:
    """`WipmParams(*values).packed_for(spatial)` as a tuple, without building the object when
    the values pass its checks (an MPC re-solve's λ(q), every 10 ms); where one fails, the
    object is built and raises its own error (with the field and value)."""
    R, m_w, I_w, M, X_com, Z_com, I, g, c_wheel, L_track, I_yaw = values
    p = None
    if (
        min(R, M, I) > 0.0
        and min(m_w, I_w, g, c_wheel, L_track, I_yaw) >= 0.0
        and (X_com != 0.0 or Z_com != 0.0)
        and math.isfinite(sum(values))
    ):
        with contextlib.suppress(ArithmeticError):
            p = packed_values(*values)
    # (every entry is >= 0 here: a finite sum is all of them finite)
    if p is not None and math.isfinite(sum(p)) and (not spatial or p[P_IPSI0] > 0.0):
        return p
    return tuple(WipmParams(*values).packed_for(spatial).tolist())


# ---------------------------------------------------------------------------------------------
# numba kernels (no Python objects): x_ddot, psi_ddot and their partials
# ---------------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _x_ddot(p, theta, theta_dot, psi_dot, theta_ddot):
    """ẍ of the zero dynamics (eq 14, corrected; ψ̇² terms for the 3D model)."""
    s = math.sin(theta)
    c = math.cos(theta)
    r = p[P_R]
    num = (
        p[P_G] * s
        + r * s * theta_dot * theta_dot
        + (r + p[P_L] * c) * s * psi_dot * psi_dot
        - (p[P_BETA] + r * c) * theta_ddot
    )
    return num / (p[P_ALPHA] + c)


@njit(cache=True, error_model="numpy")
def _x_ddot_partials(p, theta, theta_dot, psi_dot, theta_ddot):
    """(ẍ, ∂ẍ/∂θ, ∂ẍ/∂θ̇, ∂ẍ/∂ψ̇, ∂ẍ/∂θ̈)."""
    s = math.sin(theta)
    c = math.cos(theta)
    r = p[P_R]
    ell = p[P_L]
    den = p[P_ALPHA] + c
    psi2 = psi_dot * psi_dot
    xdd = (
        p[P_G] * s
        + r * s * theta_dot * theta_dot
        + (r + ell * c) * s * psi2
        - (p[P_BETA] + r * c) * theta_ddot
    ) / den
    dnum_dtheta = (
        p[P_G] * c
        + r * c * theta_dot * theta_dot
        + ((r + ell * c) * c - ell * s * s) * psi2
        + r * s * theta_ddot
    )
    d_theta = (dnum_dtheta + xdd * s) / den
    d_theta_dot = 2.0 * r * s * theta_dot / den
    d_psi_dot = 2.0 * (r + ell * c) * s * psi_dot / den
    d_u = -(p[P_BETA] + r * c) / den
    return xdd, d_theta, d_theta_dot, d_psi_dot, d_u


@njit(cache=True, error_model="numpy")
def _psi_ddot_partials(p, theta, theta_dot, psi_dot, tau0):
    """(ψ̈, ∂ψ̈/∂θ, ∂ψ̈/∂θ̇, ∂ψ̈/∂ψ̇, ∂ψ̈/∂τ0) of I_ψ(θ)ψ̈ + I_ψ'θ̇ψ̇ + dψ̇ = τ0."""
    ml2 = p[P_ML2]
    s2 = math.sin(2.0 * theta)
    c2 = math.cos(2.0 * theta)
    sn = math.sin(theta)
    inertia = p[P_IPSI0] + ml2 * sn * sn
    d_inertia = ml2 * s2
    pdd = (tau0 - p[P_SPIN_DAMP] * psi_dot - d_inertia * theta_dot * psi_dot) / inertia
    d_theta = (-2.0 * ml2 * c2 * theta_dot * psi_dot - pdd * d_inertia) / inertia
    d_theta_dot = -d_inertia * psi_dot / inertia
    d_psi_dot = (-p[P_SPIN_DAMP] - d_inertia * theta_dot) / inertia
    return pdd, d_theta, d_theta_dot, d_psi_dot, 1.0 / inertia


@njit(cache=True, error_model="numpy")
def planar_step(x, u, p, dt, out):
    """out = x + Δt f_c(x, u) for X = [θ, θ̇, x, ẋ], u = [θ̈] (eq 15)."""
    xdd = _x_ddot(p, x[0], x[1], 0.0, u[0])
    out[0] = x[0] + dt * x[1]
    out[1] = x[1] + dt * u[0]
    out[2] = x[2] + dt * x[3]
    out[3] = x[3] + dt * xdd


@njit(cache=True, error_model="numpy")
def planar_jacobians(x, u, p, dt, fx, fu):
    """fx = ∂f/∂X (4x4), fu = ∂f/∂u (4x1) of `planar_step`."""
    _, d_th, d_thd, _, d_u = _x_ddot_partials(p, x[0], x[1], 0.0, u[0])
    fx[:, :] = 0.0
    fu[:, :] = 0.0
    for i in range(4):
        fx[i, i] = 1.0
    fx[0, 1] = dt
    fx[2, 3] = dt
    fx[3, 0] = dt * d_th
    fx[3, 1] = dt * d_thd
    fu[1, 0] = dt
    fu[3, 0] = dt * d_u


@njit(cache=True, error_model="numpy")
def spatial_step(x, u, p, dt, out):
    """out = x + Δt f_c(x, u) for X = [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0], u = [θ̈_ref, τ0]."""
    theta = x[2]
    xdd = _x_ddot(p, theta, x[5], x[4], u[0])
    pdd = _psi_ddot_partials(p, theta, x[5], x[4], u[1])[0]
    psi = x[1]
    out[0] = x[0] + dt * x[3]
    out[1] = x[1] + dt * x[4]
    out[2] = x[2] + dt * x[5]
    out[3] = x[3] + dt * xdd
    out[4] = x[4] + dt * pdd
    out[5] = x[5] + dt * u[0]
    out[6] = x[6] + dt * x[3] * math.cos(psi)
    out[7] = x[7] + dt * x[3] * math.sin(psi)


@njit(cache=True, error_model="numpy")
def spatial_jacobians(x, u, p, dt, fx, fu):
    """fx (8x8), fu (8x2) of `spatial_step`."""
    theta = x[2]
    _, xa, xb, xc, xu = _x_ddot_partials(p, theta, x[5], x[4], u[0])
    _, pa, pb, pc, pu = _psi_ddot_partials(p, theta, x[5], x[4], u[1])
    fx[:, :] = 0.0
    fu[:, :] = 0.0
    for i in range(8):
        fx[i, i] = 1.0
    fx[0, 3] = dt
    fx[1, 4] = dt
    fx[2, 5] = dt
    fx[3, 2] = dt * xa
    fx[3, 5] = dt * xb
    fx[3, 4] = dt * xc
    fx[4, 2] = dt * pa
    fx[4, 5] = dt * pb
    fx[4, 4] = 1.0 + dt * pc
    cp = math.cos(x[1])
    sp = math.sin(x[1])
    fx[6, 3] = dt * cp
    fx[6, 1] = -dt * x[3] * sp
    fx[7, 3] = dt * sp
    fx[7, 1] = dt * x[3] * cp
    fu[5, 0] = dt
    fu[3, 0] = dt * xu
    fu[4, 1] = dt * pu


# ---------------------------------------------------------------------------------------------
# Python API (numpy in, numpy out)
# ---------------------------------------------------------------------------------------------


def is_spatial(X: np.ndarray) -> bool:
    """True for the 8-state 3D model, False for the 4-state planar one."""
    n = np.shape(X)[-1]
    if n not in (PLANAR_NX, SPATIAL_NX):
        raise InvalidParameterError("WIPM state must have 4 or 8 entries", size=n)
    return n == SPATIAL_NX


def step(params: WipmParams, X: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One explicit-Euler step X_{i+1} = X_i + Δt f_c(X_i, u_i) (§III-B3)."""
    X = np.asarray(X, dtype=float)
    u = np.atleast_1d(np.asarray(u, dtype=float))
    spatial = is_spatial(X)
    out = np.empty_like(X)
    if spatial:
        spatial_step(X, u, params.packed_for(True), float(dt), out)
    else:
        planar_step(X, u, params.packed(), float(dt), out)
    return out


def continuous_dynamics(params: WipmParams, X: np.ndarray, u: np.ndarray) -> np.ndarray:
    """f_c(X, u) (eq 15 and its 3D extension)."""
    X = np.asarray(X, dtype=float)
    return step(params, X, u, 1.0) - X


def jacobians(
    params: WipmParams, X: np.ndarray, u: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (f_x, f_u) of the discrete step."""
    X = np.asarray(X, dtype=float)
    u = np.atleast_1d(np.asarray(u, dtype=float))
    spatial = is_spatial(X)
    nx, nu = (SPATIAL_NX, SPATIAL_NU) if spatial else (PLANAR_NX, PLANAR_NU)
    fx = np.empty((nx, nx))
    fu = np.empty((nx, nu))
    if spatial:
        spatial_jacobians(X, u, params.packed_for(True), float(dt), fx, fu)
    else:
        planar_jacobians(X, u, params.packed(), float(dt), fx, fu)
    return fx, fu


def linearize_upright(
    params: WipmParams, spatial: bool = False, heading_rad: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of f_c at rest upright (θ = 0, all rates 0, ψ = heading_rad).

    Euler makes f_x = I + Δt A and f_u = Δt B exactly, so (A, B) is read off with Δt = 1.
    """
    nx, nu = (SPATIAL_NX, SPATIAL_NU) if spatial else (PLANAR_NX, PLANAR_NU)
    X = np.zeros(nx)
    if spatial:
        X[SP_PSI] = heading_rad
    fx, fu = jacobians(params, X, np.zeros(nu), 1.0)
    return fx - np.eye(nx), fu


def planar_forward_dynamics(
    params: WipmParams, X: np.ndarray, tau1_nm: float, wheel_count: int = 2
) -> tuple[float, float]:
    """(ẍ, θ̈) of eq 11-12 (corrected) under motor torque τ1 (eq 5) and wheel friction.

    Not used by the planner (it eliminates τ1); it is the model the zero dynamics come from,
    so tests can check energy conservation and that eq 14 holds for any τ1.
    """
    theta, theta_dot, _, x_dot = (float(v) for v in X)
    s, c = math.sin(theta), math.cos(theta)
    M, L, R = params.M, params.L, params.R
    m_total = params.m_w + params.I_w / R**2 + M
    tau_fric = -wheel_count * params.c_wheel * (x_dot / R - theta_dot)  # on the wheels
    mass = np.array([[m_total, M * L * c], [M * L * c, params.I]])
    rhs = np.array(
        [
            (-tau1_nm + tau_fric) / R + M * L * s * theta_dot**2,
            tau1_nm - tau_fric + M * params.g * L * s,
        ]
    )
    x_ddot, theta_ddot = np.linalg.solve(mass, rhs)
    return float(x_ddot), float(theta_ddot)


def planar_energy(params: WipmParams, X: np.ndarray) -> float:
    """Kinetic + potential energy of the planar WIPM [J] (the Lagrangian's T + V)."""
    theta, theta_dot, _, x_dot = (float(v) for v in X)
    M, L = params.M, params.L
    m_total = params.m_w + params.I_w / params.R**2 + M
    kinetic = (
        0.5 * m_total * x_dot**2
        + M * L * math.cos(theta) * x_dot * theta_dot
        + 0.5 * params.I * theta_dot**2
    )
    return kinetic + M * params.g * L * math.cos(theta)
