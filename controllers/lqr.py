"""Discrete LQR: finite-horizon Riccati recursion and the infinite-horizon gain.

Cost Σ xᵢᵀ Q xᵢ + uᵢᵀ R uᵢ + x_Nᵀ Q_f x_N on x_{i+1} = A x_i + B u_i, control u_i = -K_i x_i.
Used to initialize the 2000-step DDP (field notes: a DDP from zero controls diverged on a
cart-pole, from an LQR rollout it converged) and by the decoupled baseline, on the WIPM
linearized upright (`wipm.linearize_upright`, discretized with Euler as in §III-B3).
"""

from __future__ import annotations

import functools
import math
from types import SimpleNamespace

import numpy as np
from numba import njit

from controllers.errors import DivergenceError, InvalidParameterError, NonFiniteError


@njit(cache=True, inline="always", error_model="numpy")
def matmul_sized(A, B, out, n, m, inner):
    """out (n, m) = A (n, inner) B (inner, m); inlined, so constant sizes unroll the loops.
    Loops, not np.dot: numba's np.dot needs SciPy's BLAS, a dev-only dependency here."""
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(inner):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc


@njit(cache=True, inline="always", error_model="numpy")
def cholesky_sized(A, Lc, n):
    """Lower Cholesky factor of a small SPD matrix (n, n) into Lc; False when not positive
    definite. Inlined, so a constant n unrolls the loops."""
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= Lc[i, k] * Lc[j, k]
            if i == j:
                if acc <= 0.0 or not math.isfinite(acc):
                    return False
                Lc[i, i] = math.sqrt(acc)
            else:
                Lc[i, j] = acc / Lc[j, j]
        for j in range(i + 1, n):
            Lc[i, j] = 0.0
    return True


@njit(cache=True, inline="always", error_model="numpy")
def chol_solve_sized(Lc, b, out, n):
    """out = A⁻¹ b for A = Lc Lcᵀ (n, n), b a vector (out may not alias b); inlined."""
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= Lc[i, k] * out[k]
        out[i] = acc / Lc[i, i]
    for i in range(n - 1, -1, -1):
        acc = out[i]
        for k in range(i + 1, n):
            acc -= Lc[k, i] * out[k]
        out[i] = acc / Lc[i, i]


@njit(cache=True, inline="always", error_model="numpy")
def _riccati_step(A, B, Q, R, P, K_out, P_out, work, nx, nu):
    """K = (R + BᵀPB)⁻¹ BᵀPA, P' = Q + AᵀPA - AᵀPB K. False: S not SPD. `work` = `_work`."""
    At, Bt, PA, PB, S, Lc, BtPA, AtPA, col, sol = work
    matmul_sized(P, A, PA, nx, nx, nx)
    matmul_sized(P, B, PB, nx, nu, nx)
    matmul_sized(Bt, PB, S, nu, nu, nx)
    for i in range(nu):
        for j in range(nu):
            S[i, j] = 0.5 * (S[i, j] + S[j, i]) + R[i, j]
    if not cholesky_sized(S, Lc, nu):
        return False
    matmul_sized(Bt, PA, BtPA, nu, nx, nx)
    for j in range(nx):
        for i in range(nu):
            col[i] = BtPA[i, j]
        chol_solve_sized(Lc, col, sol, nu)
        for i in range(nu):
            K_out[i, j] = sol[i]
    matmul_sized(At, PA, AtPA, nx, nx, nx)
    # AᵀPB K = (BᵀPA)ᵀ K
    for i in range(nx):
        for j in range(nx):
            acc = Q[i, j] + AtPA[i, j]
            for k in range(nu):
                acc -= BtPA[k, i] * K_out[k, j]
            P_out[i, j] = acc
    for i in range(nx):
        for j in range(i + 1, nx):
            s = 0.5 * (P_out[i, j] + P_out[j, i])
            P_out[i, j] = s
            P_out[j, i] = s
    return True


@njit(cache=True, inline="always", error_model="numpy")
def _work(A, B, nx, nu):
    """Aᵀ, Bᵀ (contiguous) and the products' buffers, allocated once per recursion."""
    return (
        np.ascontiguousarray(A.T),
        np.ascontiguousarray(B.T),
        np.empty((nx, nx)),
        np.empty((nx, nu)),
        np.empty((nu, nu)),
        np.empty((nu, nu)),
        np.empty((nu, nx)),
        np.empty((nx, nx)),
        np.empty(nu),
        np.empty(nu),
    )


@njit(cache=True, inline="always", error_model="numpy")
def _finite_horizon(A, B, Q, R, Qf, K, P, nx, nu):
    N = K.shape[0]
    work = _work(A, B, nx, nu)
    P[N, :, :] = Qf
    for i in range(N - 1, -1, -1):
        if not _riccati_step(A, B, Q, R, P[i + 1], K[i], P[i], work, nx, nu):
            return i
    return -1


@njit(cache=True, inline="always", error_model="numpy")
def _infinite_horizon(A, B, Q, R, max_steps, tol, K, P, nx, nu):
    """Iterate the Riccati map to its fixed point; the steps taken (< 0: no convergence)."""
    work = _work(A, B, nx, nu)
    P_next = np.empty_like(P)
    P[:, :] = Q
    for step in range(max_steps):
        if not _riccati_step(A, B, Q, R, P, K, P_next, work, nx, nu):
            return -3
        change = np.max(np.abs(P_next - P))
        P[:, :] = P_next
        if not np.isfinite(change):
            return -2
        if change <= tol * max(np.max(np.abs(P)), 1.0):
            return step + 1
    return -1


@functools.cache
def kernels(nx: int, nu: int) -> SimpleNamespace:
    """Riccati recursions compiled for nx states and nu inputs: the sizes are closure constants
    of these two kernels and the functions above are inlined into them, so numba unrolls the
    small loops (the arithmetic and its order unchanged). The closures hold only the two ints,
    so numba's on-disk cache finds them again in every process."""

    @njit(cache=True, error_model="numpy")
    def finite_horizon(A, B, Q, R, Qf, K, P):
        return _finite_horizon(A, B, Q, R, Qf, K, P, nx, nu)

    @njit(cache=True, error_model="numpy")
    def infinite_horizon(A, B, Q, R, max_steps, tol, K, P):
        return _infinite_horizon(A, B, Q, R, max_steps, tol, K, P, nx, nu)

    return SimpleNamespace(finite_horizon=finite_horizon, infinite_horizon=infinite_horizon)


def _checked(A, B, Q, R) -> tuple[np.ndarray, ...]:
    mats = [np.ascontiguousarray(np.asarray(M, dtype=float)) for M in (A, B, Q, R)]
    A, B, Q, R = mats
    nx, nu = B.shape
    if A.shape != (nx, nx) or Q.shape != (nx, nx) or R.shape != (nu, nu):
        raise InvalidParameterError("LQR shapes", A=A.shape, B=B.shape, Q=Q.shape, R=R.shape)
    for name, M in zip(("A", "B", "Q", "R"), mats, strict=True):
        if not np.all(np.isfinite(M)):
            raise NonFiniteError("LQR matrix is not finite", name=name)
    return A, B, Q, R


def finite_horizon_lqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, Q_f: np.ndarray, N: int
) -> tuple[np.ndarray, np.ndarray]:
    """Time-varying gains K (N, nu, nx) and cost-to-go matrices P (N+1, nx, nx)."""
    A, B, Q, R = _checked(A, B, Q, R)
    Q_f = np.ascontiguousarray(np.asarray(Q_f, dtype=float))
    nx, nu = B.shape
    K = np.empty((N, nu, nx))
    P = np.empty((N + 1, nx, nx))
    bad_step = kernels(nx, nu).finite_horizon(A, B, Q, R, Q_f, K, P)
    if bad_step >= 0:
        raise InvalidParameterError("R + BᵀPB is not positive definite", step=bad_step)
    if not np.all(np.isfinite(K)):
        raise NonFiniteError("Riccati recursion overflowed", N=N)
    return K, P


def dlqr(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    max_steps: int = 200_000,
    tol: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR gain K (nu, nx) and DARE solution P (u = -K x)."""
    A, B, Q, R = _checked(A, B, Q, R)
    nx, nu = B.shape
    K = np.empty((nu, nx))
    P = np.empty((nx, nx))
    steps = kernels(nx, nu).infinite_horizon(A, B, Q, R, max_steps, tol, K, P)
    if steps < 0:
        raise DivergenceError(
            "Riccati iteration did not converge (not stabilizable?)", steps=max_steps, code=steps
        )
    return K, P


def discretize_euler(A_c: np.ndarray, B_c: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(I + Δt A, Δt B): the explicit-Euler discretization the WIPM planner uses (§III-B3)."""
    A_c = np.asarray(A_c, dtype=float)
    return np.eye(A_c.shape[0]) + dt * A_c, dt * np.asarray(B_c, dtype=float)
