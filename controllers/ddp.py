"""DDP trajectory optimization for the WIPM (paper §III-B3, refs [55], [56]) and plan_trajectory.

Algorithm: iLQR, i.e. DDP in the form of Tassa et al. 2012 [56] with the Gauss-Newton
approximation (the second derivatives of the dynamics are dropped; the cost is quadratic so its
Hessians are exact). Cost with a time-varying reference (§III-B3's L_i^ddp / L_i^mpc):
    J = Σ_i (X_i - Xref_i)ᵀ Q (X_i - Xref_i) + (u_i - uref_i)ᵀ R (u_i - uref_i)
        + (X_N - Xref_N)ᵀ Q_f (X_N - Xref_N).
Backward pass with Levenberg-Marquardt regularization Quu + μI (μ grows on a non-PD Quu or a
failed line search, shrinks on success), forward pass with backtracking α ∈ {1, ½, ¼, ...}
accepted on actual/expected reduction. Candidates that are non-finite or leave the state bounds
(|θ| < π/2 for the WIPM) are rejected and counted; a non-finite or out-of-bound *initial*
rollout raises (`NonFiniteError` / `DivergenceError`): a result is always a finite plan, and
`status` says whether it converged ("converged", "max_iter") or not ("stalled": regularization
hit its ceiling; the last good plan is returned with `ok == False`).

With zero initial controls on a linear-quadratic problem the first iteration is the discrete
finite-horizon LQR (Riccati) solution, which `tests/controllers/test_ddp.py` checks.

The whole loop runs in one numba kernel on preallocated arrays (`DdpWorkspace`); the 2000-step
plan starts from an LQR rollout (field notes: zero controls diverged on a cart-pole). Kernels
use numba's `error_model="numpy"`: a division by zero gives ±inf/NaN (which the finite checks
reject) instead of a Python-style check before every division — that check made the backward
pass ×1.5 slower and never fired, as every divisor is a Cholesky pivot or a mass term > 0.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Protocol

import numpy as np
from numba import njit

from controllers import lqr, wipm
from controllers.errors import (
    DivergenceError,
    InvalidParameterError,
    NonFiniteError,
    all_finite,
    all_finite_flat,
)
from controllers.interface import Goal

MODEL_PLANAR = 0
MODEL_SPATIAL = 1
MODEL_LINEAR = 2

STATUS_CONVERGED = 0
STATUS_MAX_ITER = 1
STATUS_STALLED = 2
STATUS_NONFINITE = 3
STATUS_DIVERGED = 4
STATUS_NAMES = ("converged", "max_iter", "stalled", "nonfinite", "diverged")

# info vector: the kernel's results and, between stages, its loop state
# (INFO_STAGES: the stages run so far, rollout | backward pass | line search)
# (INFO_WARM: 1 when X and K hold the previous solve shifted one step, `load_inputs`)
(
    INFO_STATUS,
    INFO_ITER,
    INFO_MU,
    INFO_REJECTED,
    INFO_FAIL_STEP,
    INFO_COST,
    INFO_STAGE,
    INFO_DMU,
    INFO_DV1,
    INFO_DV2,
    INFO_STAGES,
    INFO_WARM,
) = range(12)
N_INFO = 12
# stages of a solve (`_solve_kernel`)
STAGE_INIT, STAGE_BACKWARD, STAGE_FORWARD, STAGE_DONE = 0.0, 1.0, 2.0, 3.0
ALL_STAGES = 1 << 30  # max_stages of an uninterrupted solve

_MU_FACTOR = 1.6  # Tassa's regularization schedule factor


def _source_key() -> int:
    """A number that changes with the source of the code the solve kernels compile in
    (this module, the WIPM and the LQR helpers). numba's disk cache looks only at the file of
    the function it caches: a closure that inlines this module's stages from another file
    (server/mpc_thread.py) would keep a stale build after an edit here. Kernels put this number
    in their closure, which is part of numba's cache key."""
    import hashlib
    import inspect

    digest = hashlib.sha256()
    own = inspect.getmodule(_source_key)
    assert own is not None  # (this module)
    for module in (own, wipm, lqr):
        digest.update(inspect.getsource(module).encode())
    return int(digest.hexdigest()[:15], 16)


SOURCE_KEY = _source_key()


# ---------------------------------------------------------------------------------------------
# Dynamics description
# ---------------------------------------------------------------------------------------------


# rows of a Dynamics' `bounds` (7, max(nx, nu)): the hard |x| bound of a rollout; the soft
# limits lo <= x <= hi with the weight w of their exterior penalty w·(distance beyond them)² per
# step; the same for the controls (their first nu columns)
BOUND_HARD, BOUND_LO, BOUND_HI, BOUND_WEIGHT, BOUND_U_LO, BOUND_U_HI, BOUND_U_WEIGHT = range(7)
N_BOUND_ROWS = 7


def _no_bounds(nx: int, nu: int) -> np.ndarray:
    bounds = np.zeros((N_BOUND_ROWS, max(nx, nu)))
    bounds[[BOUND_HARD, BOUND_HI, BOUND_U_HI]] = np.inf
    bounds[[BOUND_LO, BOUND_U_LO]] = -np.inf
    return bounds


@dataclass(frozen=True)
class LeanLimits:
    """Bounds on the CoM lean θ and its rate in a WIPM optimal-control problem, enforced as an
    exterior quadratic penalty added to the cost of §III-B3 at every step:
        w·dist(θ, [θ_lo + m, θ_hi - m])² + w·dist(θ̇, [-θ̇_max, θ̇_max])²,
    and the same on the control θ̈_ref, |θ̈_ref| <= θ̈_max (the WIPM lets θ̈ change ẍ at once
    through eq 14; the wheels' torque limit bounds it on the robot). The penalty is
    exact in value, gradient and (Gauss-Newton) Hessian, so the backward pass treats it like
    the tracking cost. With w far above the tracking weights the optimum sits on the limit
    within a small violation (≈ the rest's gradient / 2w); the margin m starts the penalty that
    much inside the bounds so the plan stays within them."""

    theta_lo_rad: float
    theta_hi_rad: float
    theta_dot_max_radps: float = math.inf
    theta_ddot_max_radps2: float = math.inf
    weight: float = 1e6
    margin_rad: float = 0.0

    def __post_init__(self) -> None:
        values = (
            self.theta_lo_rad,
            self.theta_hi_rad,
            self.theta_dot_max_radps,
            self.theta_ddot_max_radps2,
            self.weight,
            self.margin_rad,
        )
        if (
            any(math.isnan(v) for v in values)
            or self.weight < 0.0
            or self.margin_rad < 0.0
            or not self.theta_lo_rad + self.margin_rad < 0.0 < self.theta_hi_rad - self.margin_rad
            or self.theta_dot_max_radps <= 0.0
            or self.theta_ddot_max_radps2 <= 0.0
        ):
            raise InvalidParameterError(
                "lean limits need θ_lo + margin < 0 < θ_hi - margin, θ̇_max > 0, θ̈_max > 0, "
                "weight >= 0",
                theta_lo_rad=self.theta_lo_rad,
                theta_hi_rad=self.theta_hi_rad,
                theta_dot_max_radps=self.theta_dot_max_radps,
                theta_ddot_max_radps2=self.theta_ddot_max_radps2,
                weight=self.weight,
                margin_rad=self.margin_rad,
            )


def _wipm_state_bounds(spatial: bool, limits: LeanLimits | None) -> np.ndarray:
    """`Dynamics.bounds` of a WIPM: θ below the fallen angle (the rest 1e6), and the lean
    limits' penalty on θ and θ̇ (read-only)."""
    nx = wipm.SPATIAL_NX if spatial else wipm.PLANAR_NX
    th = wipm.SP_THETA if spatial else wipm.PL_THETA
    thd = wipm.SP_THETA_DOT if spatial else wipm.PL_THETA_DOT
    bounds = _no_bounds(nx, wipm.SPATIAL_NU if spatial else wipm.PLANAR_NU)
    bounds[BOUND_HARD] = 1e6
    bounds[BOUND_HARD, th] = wipm.THETA_FALLEN_RAD
    if limits is not None:
        bounds[BOUND_U_LO, 0] = -limits.theta_ddot_max_radps2
        bounds[BOUND_U_HI, 0] = limits.theta_ddot_max_radps2
        bounds[BOUND_U_WEIGHT, 0] = limits.weight
        bounds[BOUND_LO, th] = limits.theta_lo_rad + limits.margin_rad
        bounds[BOUND_HI, th] = limits.theta_hi_rad - limits.margin_rad
        bounds[BOUND_LO, thd] = -limits.theta_dot_max_radps
        bounds[BOUND_HI, thd] = limits.theta_dot_max_radps
        bounds[BOUND_WEIGHT, [th, thd]] = limits.weight
    bounds.flags.writeable = False
    return bounds


@dataclass(frozen=True)
class Dynamics:
    """Discrete dynamics the kernel can evaluate: a WIPM or a linear x' = A x + B u."""

    kind: int
    nx: int
    nu: int
    packed: np.ndarray
    dt: float
    bounds: np.ndarray  # (N_BOUND_ROWS, max(nx, nu)): rows BOUND_HARD ... BOUND_U_WEIGHT

    @property
    def state_abs_max(self) -> np.ndarray:
        """|x| bounds of a rollout (a candidate beyond them is rejected)."""
        return self.bounds[BOUND_HARD, : self.nx]

    @classmethod
    def wipm(
        cls, params: wipm.WipmParams, spatial: bool, dt: float, limits: LeanLimits | None = None
    ) -> Dynamics:
        return cls.wipm_packed(params.packed_for(spatial), spatial, dt, limits)

    @classmethod
    def wipm_packed(
        cls, packed: np.ndarray, spatial: bool, dt: float, limits: LeanLimits | None = None
    ) -> Dynamics:
        """The WIPM of a `WipmParams.packed_for` vector (an MPC keeps one, refilled per solve),
        with the lean limits' penalty in its cost."""
        nx, nu = (wipm.SPATIAL_NX, wipm.SPATIAL_NU) if spatial else (wipm.PLANAR_NX, wipm.PLANAR_NU)
        return cls(
            MODEL_SPATIAL if spatial else MODEL_PLANAR,
            nx,
            nu,
            packed,
            float(dt),
            _wipm_state_bounds(spatial, limits),
        )

    @classmethod
    def linear(cls, A_d: np.ndarray, B_d: np.ndarray) -> Dynamics:
        A_d = np.asarray(A_d, dtype=float)
        B_d = np.asarray(B_d, dtype=float)
        nx, nu = B_d.shape
        packed = np.concatenate([A_d.ravel(), B_d.ravel()])
        return cls(MODEL_LINEAR, nx, nu, packed, 1.0, _no_bounds(nx, nu))


# ---------------------------------------------------------------------------------------------
# numba kernels
# ---------------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _linear_step(x, u, p, out):
    nx = x.shape[0]
    nu = u.shape[0]
    for i in range(nx):
        acc = 0.0
        for j in range(nx):
            acc += p[i * nx + j] * x[j]
        for j in range(nu):
            acc += p[nx * nx + i * nu + j] * u[j]
        out[i] = acc


@njit(cache=True, error_model="numpy")
def _dyn_step(kind, x, u, p, dt, out):
    if kind == MODEL_PLANAR:
        wipm.planar_step(x, u, p, dt, out)
    elif kind == MODEL_SPATIAL:
        wipm.spatial_step(x, u, p, dt, out)
    else:
        _linear_step(x, u, p, out)


@njit(cache=True, error_model="numpy")
def _dyn_jac(kind, x, u, p, dt, fx, fu):
    if kind == MODEL_PLANAR:
        wipm.planar_jacobians(x, u, p, dt, fx, fu)
    elif kind == MODEL_SPATIAL:
        wipm.spatial_jacobians(x, u, p, dt, fx, fu)
    else:
        nx = x.shape[0]
        nu = u.shape[0]
        for i in range(nx):
            for j in range(nx):
                fx[i, j] = p[i * nx + j]
            for j in range(nu):
                fu[i, j] = p[nx * nx + i * nu + j]


@njit(cache=True, error_model="numpy")
def _state_code(x, bounds):
    """0: fine, 1: non-finite, 2: out of bounds."""
    for j in range(x.shape[0]):
        v = x[j]
        if not math.isfinite(v):
            return 1
        if abs(v) > bounds[BOUND_HARD, j]:
            return 2
    return 0


@njit(cache=True, error_model="numpy")
def _controls_code(u):
    for j in range(u.shape[0]):
        if not math.isfinite(u[j]):
            return 1
    return 0


@njit(cache=True, error_model="numpy")
def _rollout(kind, p, dt, x0, U, X, bounds):
    """Open-loop rollout; returns (code, step index of the first bad state)."""
    X[0, :] = x0
    code = _state_code(X[0], bounds)
    if code != 0:
        return code, 0
    for i in range(U.shape[0]):
        _dyn_step(kind, X[i], U[i], p, dt, X[i + 1])
        code = _state_code(X[i + 1], bounds)
        if code != 0:
            return code, i + 1
    return 0, -1


@njit(cache=True, error_model="numpy")
def _lqr_rollout(kind, p, dt, x0, Xref, K, U, X, bounds):
    """Closed-loop rollout u = -K_i (x - Xref_i) on the nonlinear model; (code, bad step)."""
    nx = X.shape[1]
    nu = U.shape[1]
    X[0, :] = x0
    for i in range(U.shape[0]):
        for a in range(nu):
            acc = 0.0
            for b in range(nx):
                acc -= K[i, a, b] * (X[i, b] - Xref[i, b])
            U[i, a] = acc
        _dyn_step(kind, X[i], U[i], p, dt, X[i + 1])
        code = _state_code(X[i + 1], bounds)
        if code != 0:
            return code, i + 1
    return 0, -1


@njit(cache=True, inline="always", error_model="numpy")
def _initial_rollout(kind, p, dt, x0, U, X, K, Xn, Un, bounds, info, nx, nu):
    """The controls rolled out open loop; when that leaves the bounds and the workspace holds
    the previous solve (an MPC's warm start, INFO_WARM), closed loop around it instead,
    u = U + K (x - X_prev) (the forward pass of Tassa eq 12 with α = 0): the WIPM is unstable,
    and the shifted controls alone diverge within a 1 s horizon from a state the last
    prediction missed (a push). (code, bad step) as `_rollout`."""
    if info[INFO_WARM] == 0.0:
        return _rollout(kind, p, dt, x0, U, X, bounds)
    code, bad = _rollout(kind, p, dt, x0, U, Xn, bounds)
    if code == 0:
        X[:, :] = Xn
        return 0, -1
    code, bad = _closed_loop(kind, p, dt, x0, X, U, K, K[:, :, 0], 0.0, Xn, Un, bounds, nx, nu)
    if code == 0:
        X[:, :] = Xn
        U[:, :] = Un
    return code, bad


@njit(cache=True, error_model="numpy")
def _done(info, status):
    info[INFO_STATUS] = status
    info[INFO_STAGE] = STAGE_DONE


@njit(cache=True, inline="always", error_model="numpy")
def _forward(kind, p, dt, X, U, K, kff, alpha, Xn, Un, bounds, nx, nu):
    """Closed-loop forward pass u = U + αk + K (x̂ - X) (Tassa eq 12)."""
    return _closed_loop(kind, p, dt, X[0], X, U, K, kff, alpha, Xn, Un, bounds, nx, nu)


@njit(cache=True, inline="always", error_model="numpy")
def _closed_loop(kind, p, dt, x_start, X, U, K, kff, alpha, Xn, Un, bounds, nx, nu):
    """u = U + αk + K (x̂ - X) rolled out from x_start into Xn, Un; (code, bad step)."""
    Xn[0, :] = x_start
    for i in range(U.shape[0]):
        for a in range(nu):
            acc = U[i, a] + alpha * kff[i, a]
            for b in range(nx):
                acc += K[i, a, b] * (Xn[i, b] - X[i, b])
            Un[i, a] = acc
        if _controls_code(Un[i]) != 0:
            return 1, i
        _dyn_step(kind, Xn[i], Un[i], p, dt, Xn[i + 1])
        code = _state_code(Xn[i + 1], bounds)
        if code != 0:
            return code, i + 1
    return 0, -1


@njit(cache=True, inline="always", error_model="numpy")
def _quad(v, W, n):
    acc = 0.0
    for a in range(n):
        row = 0.0
        for b in range(n):
            row += W[a, b] * v[b]
        acc += v[a] * row
    return acc


@njit(cache=True, inline="always", error_model="numpy")
def _excess(v, bounds, lo, j):
    """How far v lies beyond the soft limits of entry j (rows lo, lo + 1), signed (0 inside
    them)."""
    if v > bounds[lo + 1, j]:
        return v - bounds[lo + 1, j]
    if v < bounds[lo, j]:
        return v - bounds[lo, j]
    return 0.0


@njit(cache=True, inline="always", error_model="numpy")
def _limit_cost(x, bounds, lo, n):
    """The limits' penalty at x (states: lo = BOUND_LO, controls: lo = BOUND_U_LO)."""
    acc = 0.0
    for j in range(n):
        w = bounds[lo + 2, j]
        if w > 0.0:
            e = _excess(x[j], bounds, lo, j)
            acc += w * e * e
    return acc


@njit(cache=True, inline="always", error_model="numpy")
def _limit_derivatives(x, bounds, lo, Vx, Vxx, n):
    """Add the limits' penalty gradient and Hessian at x to Vx, Vxx."""
    for j in range(n):
        w = bounds[lo + 2, j]
        if w > 0.0:
            e = _excess(x[j], bounds, lo, j)
            if e != 0.0:
                Vx[j] += 2.0 * w * e
                Vxx[j, j] += 2.0 * w


@njit(cache=True, inline="always", error_model="numpy")
def _cost(X, U, Xref, Uref, Q, R, Qf, bounds, dx, du, nx, nu):
    N = U.shape[0]
    total = 0.0
    for i in range(N):
        dx[:] = X[i] - Xref[i]
        du[:] = U[i] - Uref[i]
        total += (
            _quad(dx, Q, nx)
            + _quad(du, R, nu)
            + _limit_cost(X[i], bounds, BOUND_LO, nx)
            + _limit_cost(U[i], bounds, BOUND_U_LO, nu)
        )
    dx[:] = X[N] - Xref[N]
    return total + _quad(dx, Qf, nx) + _limit_cost(X[N], bounds, BOUND_LO, nx)


@njit(cache=True, inline="always", error_model="numpy")
def _backward(kind, p, dt, X, U, Xref, Uref, Q, R, Qf, bounds, mu, K, kff, nx, nu):
    """Riccati-like backward pass (Tassa eq 5-11). Returns (ok, dV1, dV2).

    Each step's Jacobians (fx, fu) are evaluated where the pass needs them, into 8 × 8 and
    8 × 2 scratch: the same values as linearizing the whole trajectory first, without the
    N × (nx² + nx nu) arrays the pass would read back (memory the MPC's ticks share with
    the rest of the loop)."""
    N = U.shape[0]
    A = np.empty((nx, nx))
    B = np.empty((nx, nu))
    Vx = np.empty(nx)
    Vxx = np.empty((nx, nx))
    Qx = np.empty(nx)
    Qu = np.empty(nu)
    Qxx = np.empty((nx, nx))
    Quu = np.empty((nu, nu))
    Quu_reg = np.empty((nu, nu))
    Qux = np.empty((nu, nx))
    QuuK = np.empty((nu, nx))
    Quuk = np.empty(nu)
    VF = np.empty((nx, nx))
    VFu = np.empty((nx, nu))
    Lc = np.empty((nu, nu))
    dx = np.empty(nx)
    du = np.empty(nu)
    col = np.empty(nu)
    sol = np.empty(nu)
    # terminal: V = (x - r)ᵀ Qf (x - r)
    for a in range(nx):
        dx[a] = X[N, a] - Xref[N, a]
    for a in range(nx):
        acc = 0.0
        for b in range(nx):
            acc += Qf[a, b] * dx[b]
            Vxx[a, b] = 2.0 * Qf[a, b]
        Vx[a] = 2.0 * acc
    _limit_derivatives(X[N], bounds, BOUND_LO, Vx, Vxx, nx)
    dV1 = 0.0
    dV2 = 0.0
    for i in range(N - 1, -1, -1):
        _dyn_jac(kind, X[i], U[i], p, dt, A, B)
        for a in range(nx):
            dx[a] = X[i, a] - Xref[i, a]
        for a in range(nu):
            du[a] = U[i, a] - Uref[i, a]
        lqr.matmul_sized(Vxx, A, VF, nx, nx, nx)
        lqr.matmul_sized(Vxx, B, VFu, nx, nu, nx)
        for a in range(nx):
            acc = 0.0
            for c in range(nx):
                acc += 2.0 * Q[a, c] * dx[c] + A[c, a] * Vx[c]
            Qx[a] = acc
            for b in range(a, nx):
                acc = 2.0 * Q[a, b]
                for c in range(nx):
                    acc += A[c, a] * VF[c, b]
                Qxx[a, b] = acc
                Qxx[b, a] = acc
        _limit_derivatives(X[i], bounds, BOUND_LO, Qx, Qxx, nx)
        for a in range(nu):
            acc = 0.0
            for c in range(nu):
                acc += 2.0 * R[a, c] * du[c]
            for c in range(nx):
                acc += B[c, a] * Vx[c]
            Qu[a] = acc
            for b in range(nu):
                acc = 2.0 * R[a, b]
                for c in range(nx):
                    acc += B[c, a] * VFu[c, b]
                Quu[a, b] = acc
            for b in range(nx):
                acc = 0.0
                for c in range(nx):
                    acc += B[c, a] * VF[c, b]
                Qux[a, b] = acc
        _limit_derivatives(U[i], bounds, BOUND_U_LO, Qu, Quu, nu)
        for a in range(nu):
            for b in range(nu):
                Quu_reg[a, b] = 0.5 * (Quu[a, b] + Quu[b, a])
            Quu_reg[a, a] += mu
        if not lqr.cholesky_sized(Quu_reg, Lc, nu):
            return False, 0.0, 0.0
        lqr.chol_solve_sized(Lc, Qu, sol, nu)
        for a in range(nu):
            kff[i, a] = -sol[a]
        for b in range(nx):
            for a in range(nu):
                col[a] = Qux[a, b]
            lqr.chol_solve_sized(Lc, col, sol, nu)
            for a in range(nu):
                K[i, a, b] = -sol[a]
        # Quu k and Quu K, once per step
        for c in range(nu):
            acc = 0.0
            for d in range(nu):
                acc += Quu[c, d] * kff[i, d]
            Quuk[c] = acc
            for b in range(nx):
                acc = 0.0
                for d in range(nu):
                    acc += Quu[c, d] * K[i, d, b]
                QuuK[c, b] = acc
        # expected reduction terms
        kQuu_k = 0.0
        for a in range(nu):
            dV1 += kff[i, a] * Qu[a]
            kQuu_k += kff[i, a] * Quuk[a]
        dV2 += 0.5 * kQuu_k
        # Vx = Qx + Kᵀ Quu k + Kᵀ Qu + Quxᵀ k
        for a in range(nx):
            acc = Qx[a]
            for c in range(nu):
                acc += K[i, c, a] * (Quuk[c] + Qu[c]) + Qux[c, a] * kff[i, c]
            Vx[a] = acc
        # Vxx = Qxx + Kᵀ Quu K + Kᵀ Qux + Quxᵀ K (upper triangle, mirrored: symmetric)
        for a in range(nx):
            for b in range(a, nx):
                acc = Qxx[a, b]
                for c in range(nu):
                    acc += K[i, c, a] * (QuuK[c, b] + Qux[c, b]) + Qux[c, a] * K[i, c, b]
                Vxx[a, b] = acc
                Vxx[b, a] = acc
    return True, dV1, dV2


@njit(cache=True, inline="always", error_model="numpy")
def _gradient_norm(kff, U):
    """Tassa's stopping measure: mean over steps of max |k| / (|u| + 1)."""
    total = 0.0
    for i in range(U.shape[0]):
        worst = 0.0
        for a in range(U.shape[1]):
            v = abs(kff[i, a]) / (abs(U[i, a]) + 1.0)
            worst = max(worst, v)
        total += worst
    return total / max(U.shape[0], 1)


@njit(cache=True, inline="always", error_model="numpy")
def _init_stage(
    kind,
    p,
    dt,
    x0,
    U,
    Xref,
    Uref,
    Q,
    R,
    Qf,
    bounds,
    mu_init,
    X,
    K,
    Xn,
    Un,
    cost_log,
    info,
    dx,
    du,
    nx,
    nu,
):
    """Check the controls, roll out (`_initial_rollout`), cost; the next stage is a backward
    pass."""
    info[INFO_ITER] = 0.0
    info[INFO_REJECTED] = 0.0
    info[INFO_FAIL_STEP] = -1.0
    for i in range(U.shape[0]):
        if _controls_code(U[i]) != 0:
            info[INFO_FAIL_STEP] = i
            return _done(info, STATUS_NONFINITE)
    code, bad = _initial_rollout(kind, p, dt, x0, U, X, K, Xn, Un, bounds, info, nx, nu)
    if code != 0:
        info[INFO_FAIL_STEP] = bad
        return _done(info, STATUS_NONFINITE if code == 1 else STATUS_DIVERGED)
    J = _cost(X, U, Xref, Uref, Q, R, Qf, bounds, dx, du, nx, nu)
    if not math.isfinite(J):
        return _done(info, STATUS_NONFINITE)
    cost_log[0] = J
    info[INFO_COST] = J
    info[INFO_MU] = mu_init
    info[INFO_DMU] = 1.0
    info[INFO_STAGE] = STAGE_BACKWARD


@njit(cache=True, inline="always", error_model="numpy")
def _backward_stage(
    kind,
    p,
    dt,
    X,
    U,
    Xref,
    Uref,
    Q,
    R,
    Qf,
    bounds,
    max_iter,
    tol_grad,
    mu_min,
    mu_max,
    K,
    kff,
    info,
    nx,
    nu,
):
    """The backward pass, linearizing as it goes (raising μ until Quu is PD)."""
    if info[INFO_ITER] >= max_iter:
        return _done(info, STATUS_MAX_ITER)
    mu = info[INFO_MU]
    dmu = info[INFO_DMU]
    while True:
        ok, dV1, dV2 = _backward(
            kind, p, dt, X, U, Xref, Uref, Q, R, Qf, bounds, mu, K, kff, nx, nu
        )
        if ok:
            break
        dmu = max(dmu * _MU_FACTOR, _MU_FACTOR)
        mu = max(mu_min, mu * dmu)
        if mu > mu_max:
            break
    info[INFO_MU] = mu
    info[INFO_DMU] = dmu
    if not ok:
        return _done(info, STATUS_STALLED)
    if _gradient_norm(kff, U) < tol_grad and mu < 1e-5:
        return _done(info, STATUS_CONVERGED)
    info[INFO_DV1] = dV1
    info[INFO_DV2] = dV2
    info[INFO_STAGE] = STAGE_FORWARD


@njit(cache=True, inline="always", error_model="numpy")
def _forward_stage(
    kind,
    p,
    dt,
    X,
    U,
    Xref,
    Uref,
    Q,
    R,
    Qf,
    bounds,
    tol_rel,
    mu_min,
    mu_max,
    n_line_search,
    accept_ratio,
    K,
    kff,
    Xn,
    Un,
    cost_log,
    info,
    dx,
    du,
    nx,
    nu,
):
    """Backtracking line search; accept (and test convergence) or raise μ."""
    J = info[INFO_COST]
    dV1 = info[INFO_DV1]
    dV2 = info[INFO_DV2]
    mu = info[INFO_MU]
    dmu = info[INFO_DMU]
    accepted = False
    alpha = 1.0
    J_new = J
    for _ in range(n_line_search):
        code, bad = _forward(kind, p, dt, X, U, K, kff, alpha, Xn, Un, bounds, nx, nu)
        if code == 0:
            J_new = _cost(Xn, Un, Xref, Uref, Q, R, Qf, bounds, dx, du, nx, nu)
            expected = -alpha * (dV1 + alpha * dV2)
            if math.isfinite(J_new):
                # a non-positive expected reduction (numerically flat) accepts any decrease
                ratio = (J - J_new) / expected if expected > 0.0 else (1.0 if J_new < J else -1.0)
                if ratio > accept_ratio:
                    accepted = True
                    break
            else:
                info[INFO_REJECTED] += 1.0
        else:
            info[INFO_REJECTED] += 1.0
        alpha *= 0.5
    info[INFO_STAGE] = STAGE_BACKWARD
    if accepted:
        X[:, :] = Xn
        U[:, :] = Un
        improvement = J - J_new
        J = J_new
        it = int(info[INFO_ITER]) + 1
        info[INFO_ITER] = it
        info[INFO_COST] = J
        cost_log[it] = J
        dmu = min(dmu / _MU_FACTOR, 1.0 / _MU_FACTOR)
        info[INFO_DMU] = dmu
        info[INFO_MU] = mu * dmu if mu * dmu > mu_min else 0.0
        if improvement < tol_rel * max(J, 1e-300):
            _done(info, STATUS_CONVERGED)
    else:
        dmu = max(dmu * _MU_FACTOR, _MU_FACTOR)
        mu = max(mu_min, mu * dmu)
        info[INFO_DMU] = dmu
        info[INFO_MU] = mu
        if mu > mu_max:
            _done(info, STATUS_STALLED)


@njit(cache=True, inline="always", error_model="numpy")
def solve_stages(
    kind, p, dt, x0, U, Xref, Uref, Q, R, Qf, bounds, settings, work, max_stages, nx, nu
):
    """The DDP loop as stages (rollout | backward pass | line search), resumable: runs at
    most max_stages of them from `info[INFO_STAGE]` (STAGE_INIT starts a solve) and
    returns; `info[INFO_STAGE] == STAGE_DONE` when the solve has ended. The stages do the
    operations of one uninterrupted loop in the same order, so a solve cut into pieces
    gives the same plan to the last bit. U (in: initial controls, out: plan) and X are
    updated in place. `settings` and `work` are tuples (CPython passes calls of more than ~30
    arguments as *args, which numba cannot inline). Kernels that embed it: `kernels` below,
    server/mpc_thread.py's worker."""
    max_iter, tol_rel, tol_grad, mu_init, mu_min, mu_max, n_line_search, accept_ratio = settings
    X, K, kff, Xn, Un, cost_log, info = work
    dx = np.empty(nx)
    du = np.empty(nu)
    for _ in range(max_stages):
        stage = info[INFO_STAGE]
        if stage != STAGE_DONE:
            info[INFO_STAGES] += 1.0
        if stage == STAGE_INIT:
            _init_stage(
                kind,
                p,
                dt,
                x0,
                U,
                Xref,
                Uref,
                Q,
                R,
                Qf,
                bounds,
                mu_init,
                X,
                K,
                Xn,
                Un,
                cost_log,
                info,
                dx,
                du,
                nx,
                nu,
            )
        elif stage == STAGE_BACKWARD:
            _backward_stage(
                kind,
                p,
                dt,
                X,
                U,
                Xref,
                Uref,
                Q,
                R,
                Qf,
                bounds,
                max_iter,
                tol_grad,
                mu_min,
                mu_max,
                K,
                kff,
                info,
                nx,
                nu,
            )
        elif stage == STAGE_FORWARD:
            _forward_stage(
                kind,
                p,
                dt,
                X,
                U,
                Xref,
                Uref,
                Q,
                R,
                Qf,
                bounds,
                tol_rel,
                mu_min,
                mu_max,
                n_line_search,
                accept_ratio,
                K,
                kff,
                Xn,
                Un,
                cost_log,
                info,
                dx,
                du,
                nx,
                nu,
            )
        else:
            return


@functools.cache
def kernels(nx: int, nu: int) -> SimpleNamespace:
    """The DDP solve compiled for nx states and nu controls.

    The sizes are closure constants of this one kernel; the stage functions below are inlined
    into it (`inline="always"`), so numba unrolls their small loops (×2-3 faster than with
    run-time sizes) with the arithmetic and its order unchanged: bit-identical results. The
    closure holds only the two ints and SOURCE_KEY, so numba's on-disk cache finds it again in
    every process until the code changes. It releases the GIL: a server may run an MPC's solve
    on another thread (`StageRunner`).
    """
    source_key = SOURCE_KEY

    @njit(cache=True, nogil=True, error_model="numpy")
    def solve(
        kind,
        p,
        dt,
        x0,
        U,
        Xref,
        Uref,
        Q,
        R,
        Qf,
        bounds,
        max_iter,
        tol_rel,
        tol_grad,
        mu_init,
        mu_min,
        mu_max,
        n_line_search,
        accept_ratio,
        X,
        K,
        kff,
        Xn,
        Un,
        cost_log,
        info,
        max_stages,
    ):
        if source_key < 0:  # (never: the key is in the closure for numba's cache)
            return
        settings = (
            max_iter,
            tol_rel,
            tol_grad,
            mu_init,
            mu_min,
            mu_max,
            n_line_search,
            accept_ratio,
        )
        work = (X, K, kff, Xn, Un, cost_log, info)
        solve_stages(
            kind, p, dt, x0, U, Xref, Uref, Q, R, Qf, bounds, settings, work, max_stages, nx, nu
        )

    return SimpleNamespace(solve=solve)


def _solve_kernel(kind, p, dt, x0, U, *args) -> None:
    """The whole DDP loop (`kernels(nx, nu).solve`), a module attribute benchmarks can wrap."""
    kernels(x0.shape[0], U.shape[1]).solve(kind, p, dt, x0, U, *args)


# ---------------------------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------------------------


@dataclass
class DdpOptions:
    """Stopping, regularization and line-search settings (Tassa et al. 2012 defaults)."""

    max_iter: int = 50
    tol_rel: float = 1e-6  # stop when a step improves J by less than tol_rel * J
    tol_grad: float = 1e-6  # ... or when mean max |k|/(|u|+1) is below this
    mu_init: float = 0.0  # LM regularization on Quu
    mu_min: float = 1e-6
    mu_max: float = 1e10
    line_search_steps: int = 12  # α = 1, ½, ..., 2^-11
    accept_ratio: float = 1e-4  # accept when actual/expected reduction exceeds this


@dataclass
class DdpResult:
    """A finite plan: X (N+1, nx), U (N, nu), feedback K (N, nu, nx), feedforward k (N, nu)."""

    X: np.ndarray
    U: np.ndarray
    K: np.ndarray | None  # None from `finish_ddp(job, gains=False)`
    k: np.ndarray | None
    cost: float
    iterations: int
    status: str
    cost_log: np.ndarray
    solve_ms: float
    mu: float
    rejected_candidates: int
    dt: float = 0.01

    @property
    def ok(self) -> bool:
        return self.status in ("converged", "max_iter")


@dataclass
class DdpWorkspace:
    """Preallocated arrays for one (N, nx, nu); reused between solves (MPC)."""

    N: int
    nx: int
    nu: int
    X: np.ndarray = field(init=False)
    U: np.ndarray = field(init=False)
    K: np.ndarray = field(init=False)
    k: np.ndarray = field(init=False)
    Xn: np.ndarray = field(init=False)
    Un: np.ndarray = field(init=False)
    Uref_zero: np.ndarray = field(init=False)
    info: np.ndarray = field(init=False)
    # a prepared problem's inputs, copied here (`load_inputs`): a job reads no caller array
    x0: np.ndarray = field(init=False)
    Xref: np.ndarray = field(init=False)
    Uref: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        N, nx, nu = self.N, self.nx, self.nu
        self.X = np.zeros((N + 1, nx))
        self.U = np.zeros((N, nu))
        self.K = np.zeros((N, nu, nx))
        self.k = np.zeros((N, nu))
        self.Xn = np.zeros((N + 1, nx))
        self.Un = np.zeros((N, nu))
        self.Uref_zero = np.zeros((N, nu))
        self.info = np.zeros(N_INFO)
        self.x0 = np.zeros(nx)
        self.Xref = np.zeros((N + 1, nx))
        self.Uref = np.zeros((N, nu))


def weight_matrix(W: np.ndarray, n: int, name: str) -> np.ndarray:
    """A weight as the kernel takes it: a finite (n, n) C-contiguous matrix (a vector: its
    diagonal); raises InvalidParameterError / NonFiniteError."""
    W = np.asarray(W, dtype=float)
    if W.ndim == 1:
        W = np.diag(W)
    if W.shape != (n, n):
        raise InvalidParameterError(
            "weight has the wrong shape", name=name, shape=W.shape, expected=(n, n)
        )
    if not all_finite(W):
        raise NonFiniteError("weight is not finite", name=name)
    return np.ascontiguousarray(W)


def _check_finite(name: str, value: np.ndarray) -> None:
    if not all_finite(value):
        bad = np.argwhere(~np.isfinite(np.atleast_1d(value)))
        raise NonFiniteError(
            "input is not finite",
            name=name,
            first_bad_index=bad[0].tolist(),
            value=np.atleast_1d(value)[tuple(bad[0])],
        )


@dataclass
class DdpJob:
    """A DDP problem ready for the kernel (`prepare_ddp`): `run` solves it, `advance` solves it
    a few stages at a time (an MPC spreads a solve over control ticks), `finish_ddp` turns the
    workspace into a result. Building, solving and reading back are separate steps."""

    dynamics: Dynamics
    x0: np.ndarray
    workspace: DdpWorkspace
    cost_log: np.ndarray
    args: tuple
    busy_s: float  # time spent preparing + running + finishing (not waiting in between)

    @property
    def done(self) -> bool:
        return self.workspace.info[INFO_STAGE] == STAGE_DONE

    @property
    def stages(self) -> int:
        """Stages run so far (the one that ended the solve included)."""
        return int(self.workspace.info[INFO_STAGES])

    def advance(self, max_stages: int) -> bool:
        """Run up to max_stages stages (rollout | backward pass | line search); True when the
        solve has ended. Pieces give the same plan as one `run`, bit for bit."""
        t0 = time.perf_counter()
        _solve_kernel(*self.args, int(max_stages))
        self.busy_s += time.perf_counter() - t0
        return self.done

    def run(self) -> DdpJob:
        """Run the solve to its end."""
        self.advance(ALL_STAGES)
        return self


class StageRunner(Protocol):
    """Who runs the stages of a solve spread over control ticks (an MPC's re-solve).

    `submit(job)` hands over a prepared job; `ended_within(job, max_stages)` says whether the
    solve ends within its first max_stages stages, and when True it has ended (its workspace
    holds the result). The answer is a property of the job, not of when it is asked: any runner
    gives the controller the same plan at the same tick, bit for bit. `InlineStages` (the
    default) runs them in the caller's thread when asked; a server may run them elsewhere
    (server/mpc_thread.py) while the loop goes on."""

    def warm(self, nx: int, nu: int) -> None:
        """Load what it will run for nx states and nu controls (before a loop starts: a
        real-time loop should not pay numba's cache load in one of its ticks)."""

    def submit(self, job: DdpJob) -> None: ...

    def ended_within(self, job: DdpJob, max_stages: int) -> bool: ...

    def drain(self) -> None:
        """Return once no solve it was given is still running (one a reset abandoned runs to
        its end first: the next job will load the same workspace)."""


class InlineStages:
    """`StageRunner` in the caller's thread: `ended_within` runs the stages not yet run."""

    def warm(self, nx: int, nu: int) -> None:
        pass  # (nothing of its own: it runs the DDP kernel that the plan and the first solve use)

    def submit(self, job: DdpJob) -> None:
        pass

    def ended_within(self, job: DdpJob, max_stages: int) -> bool:
        if not job.done and max_stages > job.stages:
            job.advance(max_stages - job.stages)
        return job.done and job.stages <= max_stages

    def drain(self) -> None:
        pass  # (nothing runs between its calls)


LOADED_INPUTS = ("x0", "U_init", "X_ref", "params", "U_ref")  # `load_inputs`' codes 1..5


@njit(cache=True)
def load_inputs(
    x0, U_init, shift, X_ref, U_ref, p, ws_x0, ws_U, ws_Xref, ws_Uref, ws_X, ws_K, cost_log, info
) -> int:
    """A problem's inputs into its workspace in one call: x0, the initial controls (U_init, or
    with `shift` U_init one step on, its last control repeated: an MPC's warm start; U_init may
    be ws_U itself), X_ref, U_ref; cost_log NaN and the solve at its first stage. A shifted
    warm start shifts the previous solve's trajectory and gains (ws_X, ws_K) with it, for the
    closed-loop initial rollout (`_initial_rollout`; INFO_WARM). Returns 0, or
    1 + the index in LOADED_INPUTS of the first one (p: the dynamics' parameters) that is not
    finite."""
    ws_x0[:] = x0
    n, nu = ws_U.shape
    if shift:
        for i in range(n - 1):  # (forward: an entry is read before it is written)
            for k in range(nu):
                ws_U[i, k] = U_init[i + 1, k]
        for k in range(nu):
            ws_U[n - 1, k] = U_init[n - 1, k]
        for i in range(n):
            ws_X[i, :] = ws_X[i + 1]
            ws_K[i, :, :] = ws_K[min(i + 1, n - 1)]
        info[INFO_WARM] = 1.0 if info[INFO_STATUS] <= STATUS_STALLED else 0.0
    else:
        ws_U[:, :] = U_init
        info[INFO_WARM] = 0.0
    ws_Xref[:, :] = X_ref
    ws_Uref[:, :] = U_ref
    cost_log[:] = np.nan
    info[INFO_STAGE] = STAGE_INIT
    info[INFO_STAGES] = 0.0
    if not all_finite_flat(ws_x0):
        return 1
    if not all_finite_flat(ws_U.ravel()):
        return 2
    if not all_finite_flat(ws_Xref.ravel()):
        return 3
    if not all_finite_flat(p):
        return 4
    return 0 if all_finite_flat(ws_Uref.ravel()) else 5


def load(
    ws: DdpWorkspace,
    p: np.ndarray,
    x0: np.ndarray,
    U_init: np.ndarray,
    shift: bool,
    X_ref: np.ndarray,
    U_ref: np.ndarray,
    cost_log: np.ndarray,
) -> None:
    """`load_inputs`, raising NonFiniteError (with the first bad entry) on a non-finite input."""
    code = load_inputs(
        x0,
        U_init,
        shift,
        X_ref,
        U_ref,
        p,
        ws.x0,
        ws.U,
        ws.Xref,
        ws.Uref,
        ws.X,
        ws.K,
        cost_log,
        ws.info,
    )
    if code:
        _check_finite(LOADED_INPUTS[code - 1], (ws.x0, ws.U, ws.Xref, p, ws.Uref)[code - 1])


def state_inputs(
    ws: DdpWorkspace, x0: np.ndarray, X_ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """x0 and X_ref as float arrays of the workspace's shapes (InvalidParameterError if not)."""
    x0, X_ref = np.asarray(x0, dtype=float), np.asarray(X_ref, dtype=float)
    if X_ref.shape != ws.Xref.shape or x0.shape != ws.x0.shape:
        raise InvalidParameterError(
            "shape mismatch", x0=x0.shape, X_ref=X_ref.shape, expected_X_ref=ws.Xref.shape
        )
    return x0, X_ref


def control_input(ws: DdpWorkspace, U: np.ndarray, name: str) -> np.ndarray:
    """Controls as a float array of the workspace's (N, nu) (InvalidParameterError if not)."""
    U = np.asarray(U, dtype=float).reshape(-1, ws.nu)
    if U.shape != ws.U.shape:
        raise InvalidParameterError(
            "controls have the wrong shape", name=name, shape=U.shape, expected=ws.U.shape
        )
    return U


def job_args(
    dynamics: Dynamics, ws: DdpWorkspace, weights: tuple, options: DdpOptions, cost_log: np.ndarray
) -> tuple:
    """The kernel's arguments for a problem loaded into `ws` (`_solve_kernel`'s order)."""
    Qm, Rm, Qfm = weights
    return (
        dynamics.kind,
        dynamics.packed,
        dynamics.dt,
        ws.x0,
        ws.U,
        ws.Xref,
        ws.Uref,
        Qm,
        Rm,
        Qfm,
        dynamics.bounds,
        int(options.max_iter),
        options.tol_rel,
        options.tol_grad,
        options.mu_init,
        options.mu_min,
        options.mu_max,
        int(options.line_search_steps),
        options.accept_ratio,
        ws.X,
        ws.K,
        ws.k,
        ws.Xn,
        ws.Un,
        cost_log,
        ws.info,
    )


def prepare_ddp(
    dynamics: Dynamics,
    x0: np.ndarray,
    U_init: np.ndarray,
    X_ref: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    Q_f: np.ndarray,
    U_ref: np.ndarray | None = None,
    options: DdpOptions | None = None,
    workspace: DdpWorkspace | None = None,
) -> DdpJob:
    """Validate the problem and load it into the workspace (see `solve_ddp`; raises on bad
    inputs): the job reads the workspace's copies of x0, U_init, X_ref and U_ref."""
    t_start = time.perf_counter()
    options = options or DdpOptions()
    nx, nu = dynamics.nx, dynamics.nu
    U_init = np.asarray(U_init, dtype=float).reshape(-1, nu)
    N = U_init.shape[0]
    ws = workspace if workspace is not None else DdpWorkspace(N, nx, nu)
    if (ws.N, ws.nx, ws.nu) != (N, nx, nu):
        raise InvalidParameterError(
            "workspace does not match", workspace=(ws.N, ws.nx, ws.nu), problem=(N, nx, nu)
        )
    x0, X_ref = state_inputs(ws, x0, X_ref)
    U_ref = ws.Uref_zero if U_ref is None else control_input(ws, U_ref, "U_ref")
    weights = (weight_matrix(Q, nx, "Q"), weight_matrix(R, nu, "R"), weight_matrix(Q_f, nx, "Q_f"))
    cost_log = np.empty(options.max_iter + 1)
    load(ws, dynamics.packed, x0, U_init, False, X_ref, U_ref, cost_log)
    return DdpJob(
        dynamics,
        ws.x0,
        ws,
        cost_log,
        job_args(dynamics, ws, weights, options, cost_log),
        time.perf_counter() - t_start,
    )


def finish_ddp(job: DdpJob, gains: bool = True) -> DdpResult:
    """The result of a job that has run (raises NonFiniteError / DivergenceError when its
    initial rollout was not a valid trajectory). `gains=False` leaves K, k out (None): an MPC
    applies its plan's controls, and copying the gains cost it as much as the rest."""
    t0 = time.perf_counter()
    ws, dynamics = job.workspace, job.dynamics
    info = ws.info.tolist()  # (Python floats: one call, not one numpy scalar per entry)
    if info[INFO_STAGE] != STAGE_DONE:
        raise InvalidParameterError("the DDP job has not finished", stage=info[INFO_STAGE])
    status = int(info[INFO_STATUS])
    if status == STATUS_NONFINITE:
        raise NonFiniteError(
            "initial rollout is not finite", step=int(info[INFO_FAIL_STEP]), x0=job.x0.tolist()
        )
    if status == STATUS_DIVERGED:
        step_i = int(info[INFO_FAIL_STEP])
        raise DivergenceError(
            "initial rollout left the state bounds",
            step=step_i,
            state=ws.X[step_i].tolist(),
            bounds=dynamics.state_abs_max.tolist(),
        )
    iterations = int(info[INFO_ITER])
    result = DdpResult(
        X=ws.X.copy(),
        U=ws.U.copy(),
        K=ws.K.copy() if gains else None,
        k=ws.k.copy() if gains else None,
        cost=info[INFO_COST],
        iterations=iterations,
        status=STATUS_NAMES[status],
        cost_log=job.cost_log[: iterations + 1].copy(),
        solve_ms=0.0,
        mu=info[INFO_MU],
        rejected_candidates=int(info[INFO_REJECTED]),
        dt=dynamics.dt,
    )
    result.solve_ms = 1e3 * (job.busy_s + time.perf_counter() - t0)
    return result


def solve_ddp(
    dynamics: Dynamics,
    x0: np.ndarray,
    U_init: np.ndarray,
    X_ref: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    Q_f: np.ndarray,
    U_ref: np.ndarray | None = None,
    options: DdpOptions | None = None,
    workspace: DdpWorkspace | None = None,
) -> DdpResult:
    """Minimize the tracking cost from x0, warm-started from U_init (N, nu).

    Raises NonFiniteError / DivergenceError when the inputs or the initial rollout are not a
    valid trajectory; otherwise returns the best plan found (see `DdpResult.status`).
    """
    job = prepare_ddp(dynamics, x0, U_init, X_ref, Q, R, Q_f, U_ref, options, workspace)
    return finish_ddp(job.run())


# ---------------------------------------------------------------------------------------------
# Trajectory generation (§III-B3, §IV)
# ---------------------------------------------------------------------------------------------

# The authors' 8-state weights (13b_controlParams_HEAD.cfg), order [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0].
AUTHORS_STATE_8 = (0.0, 0.1, 1.0, 0.1, 0.1, 0.1, 0.1, 0.1)
AUTHORS_CONTROL_8 = (0.01, 0.01)
AUTHORS_TERMINAL_8 = (0.0, 1e4, 1e4, 1e4, 1e4, 1e4, 1e4, 1e4)
# planar [θ, θ̇, x, ẋ] takes the 8-state entries [θ, θ̇, X0, ẋ]
PLANAR_FROM_SPATIAL = (wipm.SP_THETA, wipm.SP_THETA_DOT, wipm.SP_X0, wipm.SP_X_DOT)


@dataclass
class PlanWeights:
    """Diagonal DDP weights (G_ddp, g_ddp of §III-B3 and a terminal weight), model order."""

    state: tuple[float, ...]
    control: tuple[float, ...]
    terminal: tuple[float, ...]

    @classmethod
    def default(cls, spatial: bool) -> PlanWeights:
        """Tuned defaults (`DEFAULT_*_8`: the authors' weights with a higher θ weight)."""
        state, control, terminal = DEFAULT_STATE_8, DEFAULT_CONTROL_8, DEFAULT_TERMINAL_8
        if spatial:
            return cls(tuple(state), tuple(control), tuple(terminal))
        pick = PLANAR_FROM_SPATIAL
        return cls(tuple(state[i] for i in pick), (control[0],), tuple(terminal[i] for i in pick))

    @classmethod
    def authors(cls, spatial: bool) -> PlanWeights:
        """The authors' cfg values, unchanged."""
        if spatial:
            return cls(AUTHORS_STATE_8, AUTHORS_CONTROL_8, AUTHORS_TERMINAL_8)
        pick = PLANAR_FROM_SPATIAL
        return cls(
            tuple(AUTHORS_STATE_8[i] for i in pick),
            (AUTHORS_CONTROL_8[0],),
            tuple(AUTHORS_TERMINAL_8[i] for i in pick),
        )


# Defaults: the authors' weights with θ 1 -> 500 (§IV: "a higher weight ... to the pendulum
# angle" keeps the plan in the stable region), ẋ 0.1 -> 3 (damps the overshoot a quadratic
# position cost gives) and X0, Y0 0.1 -> 1 (arrive sooner). On the Krang-like WIPM
# (`WipmParams.krang_like`) a 5 m goal is then settled within 5 cm at 8.45 s (overshoot 3 cm),
# max |θ| 0.21 rad, peak 1.12 m/s (the 7-DOF task of §IV took 7.5 s, Krang's cup-tray 10 s).
# The authors' weights settle at 5.3 s but lean 0.44 rad at 2.6 m/s on this heavy a robot.
DEFAULT_STATE_8 = (0.0, 0.1, 500.0, 3.0, 0.1, 0.1, 1.0, 1.0)
DEFAULT_CONTROL_8 = AUTHORS_CONTROL_8
DEFAULT_TERMINAL_8 = AUTHORS_TERMINAL_8


def goal_reference(
    x0: np.ndarray, goal: Goal, weights: PlanWeights
) -> tuple[np.ndarray, PlanWeights]:
    """Constant goal state X^ref (§III-B3) and the weights (ψ unweighted without a heading)."""
    x0 = np.asarray(x0, dtype=float)
    if not wipm.is_spatial(x0):
        return np.array([0.0, 0.0, goal.x_m, 0.0]), weights
    ref = np.zeros(wipm.SPATIAL_NX)
    ref[wipm.SP_X0] = goal.x_m
    ref[wipm.SP_Y0] = goal.y_m
    if goal.heading_rad is None:
        ref[wipm.SP_PSI] = x0[wipm.SP_PSI]
        state = list(weights.state)
        terminal = list(weights.terminal)
        state[wipm.SP_PSI] = 0.0
        terminal[wipm.SP_PSI] = 0.0
        weights = PlanWeights(tuple(state), weights.control, tuple(terminal))
    else:
        ref[wipm.SP_PSI] = goal.heading_rad
    return ref, weights


def lqr_initial_controls(
    dynamics: Dynamics,
    x0: np.ndarray,
    X_ref: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    Q_f: np.ndarray,
    heading_rad: float,
    params: wipm.WipmParams,
) -> tuple[np.ndarray, np.ndarray] | None:
    """(U, X) of a finite-horizon LQR (upright linearization) rolled out on the WIPM.

    None when that rollout leaves the state bounds (the caller then starts from zeros).
    """
    N = X_ref.shape[0] - 1
    spatial = dynamics.kind == MODEL_SPATIAL
    A_c, B_c = wipm.linearize_upright(params, spatial=spatial, heading_rad=heading_rad)
    A_d, B_d = lqr.discretize_euler(A_c, B_c, dynamics.dt)
    K, _ = lqr.finite_horizon_lqr(A_d, B_d, Q, R, Q_f, N)
    U = np.zeros((N, dynamics.nu))
    X = np.zeros((N + 1, dynamics.nx))
    code, _ = _lqr_rollout(
        dynamics.kind, dynamics.packed, dynamics.dt, x0, X_ref, K, U, X, dynamics.bounds
    )
    return (U, X) if code == 0 else None


def min_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """s(τ) = 10τ³ - 15τ⁴ + 6τ⁵ on [0, 1] (clipped outside) and ds/dτ."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2), 30 * tau**2 * (1 - tau) ** 2


def ramped_reference(
    x0: np.ndarray, ref: np.ndarray, N: int, dt: float, ramp_s: float
) -> np.ndarray:
    """X_ref(t) moving from x0 to the goal `ref` along a minimum-jerk profile over ramp_s.

    The paper's X^ref is the goal itself from t = 0 (§III-B3); a quadratic cost on that step
    gives an exponential approach that settles late unless θ is allowed to lean far. Ramping the
    position reference (and feeding its speed to ẋ^ref) keeps the same cost and weights while
    making the plan arrive by ~ramp_s with a lean set by the ramp's acceleration.
    """
    t = dt * np.arange(N + 1)
    s, ds = min_jerk(t / ramp_s)
    X_ref = np.tile(ref, (N + 1, 1))
    if not wipm.is_spatial(x0):
        dist = ref[wipm.PL_X] - x0[wipm.PL_X]
        X_ref[:, wipm.PL_X] = x0[wipm.PL_X] + dist * s
        X_ref[:, wipm.PL_X_DOT] = dist * ds / ramp_s
        return X_ref
    for i in (wipm.SP_X0, wipm.SP_Y0, wipm.SP_PSI):
        X_ref[:, i] = x0[i] + (ref[i] - x0[i]) * s
    dist = math.hypot(ref[wipm.SP_X0] - x0[wipm.SP_X0], ref[wipm.SP_Y0] - x0[wipm.SP_Y0])
    X_ref[:, wipm.SP_X_DOT] = dist * ds / ramp_s
    X_ref[:, wipm.SP_PSI_DOT] = (ref[wipm.SP_PSI] - x0[wipm.SP_PSI]) * ds / ramp_s
    X_ref[:, wipm.SP_X] = x0[wipm.SP_X] + dist * s
    return X_ref


@dataclass(frozen=True)
class PlanProblem:
    """The plan's optimal-control problem (§III-B3): the WIPM with λ(q) frozen at `params`,
    x0, the reference and the diagonal weights (`plan_problem`)."""

    params: wipm.WipmParams
    dynamics: Dynamics
    x0: np.ndarray
    X_ref: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Q_f: np.ndarray

    @property
    def N(self) -> int:
        return self.X_ref.shape[0] - 1


def plan_problem(
    params: wipm.WipmParams,
    x0: np.ndarray,
    goal: Goal,
    t_f: float = 20.0,
    dt: float = 0.01,
    weights: PlanWeights | None = None,
    ramp_s: float | None = None,
    limits: LeanLimits | None = None,
) -> PlanProblem:
    """The problem `plan_trajectory` solves (see there; raises on bad inputs)."""
    x0 = np.asarray(x0, dtype=float)
    _check_finite("x0", x0)
    spatial = wipm.is_spatial(x0)
    weights = weights or PlanWeights.default(spatial)
    ref, weights = goal_reference(x0, goal, weights)
    N = int(round(t_f / dt))
    if ramp_s is not None and ramp_s <= 0.0:
        raise InvalidParameterError("ramp must be positive", ramp_s=ramp_s)
    X_ref = np.tile(ref, (N + 1, 1)) if ramp_s is None else ramped_reference(x0, ref, N, dt, ramp_s)
    Q, R, Q_f = (
        np.diag(np.asarray(w, dtype=float))
        for w in (weights.state, weights.control, weights.terminal)
    )
    return PlanProblem(params, Dynamics.wipm(params, spatial, dt, limits), x0, X_ref, Q, R, Q_f)


def initial_guess(pb: PlanProblem) -> tuple[np.ndarray, np.ndarray]:
    """(U, X) the plan's DDP starts from: the LQR rollout, or zero controls (and their
    rollout) when that leaves the state bounds."""
    heading = float(pb.x0[wipm.SP_PSI]) if wipm.is_spatial(pb.x0) else 0.0
    start = lqr_initial_controls(
        pb.dynamics, pb.x0, pb.X_ref, pb.Q, pb.R, pb.Q_f, heading, pb.params
    )
    if start is not None:
        return start
    dyn = pb.dynamics
    U, X = np.zeros((pb.N, dyn.nu)), np.zeros((pb.N + 1, dyn.nx))
    _rollout(dyn.kind, dyn.packed, dyn.dt, pb.x0, U, X, dyn.bounds)
    return U, X


def solve_plan(pb: PlanProblem, options: DdpOptions | None = None) -> DdpResult:
    """DDP from the LQR start (`initial_guess`): the plan."""
    U_init, _ = initial_guess(pb)
    return solve_ddp(pb.dynamics, pb.x0, U_init, pb.X_ref, pb.Q, pb.R, pb.Q_f, options=options)


def plan_trajectory(
    params: wipm.WipmParams,
    x0: np.ndarray,
    goal: Goal,
    t_f: float = 20.0,
    dt: float = 0.01,
    weights: PlanWeights | None = None,
    options: DdpOptions | None = None,
    ramp_s: float | None = None,
) -> DdpResult:
    """DDP reference trajectory over the full horizon t_f to a ground goal (§III-B3, §IV).

    x0 has 4 entries (planar, goal.x_m is the target x) or 8 (3D: target X0, Y0 and, when
    goal.heading_rad is set, ψ). λ(q) is frozen at `params` as in the paper. Starts from an
    LQR rollout. Raises ControllerError subclasses on non-finite/diverging inputs.
    `ramp_s`: None tracks the goal itself (the paper); a duration ramps the reference to the
    goal along a minimum-jerk profile (`ramped_reference`).
    """
    return solve_plan(plan_problem(params, x0, goal, t_f, dt, weights, ramp_s), options)
