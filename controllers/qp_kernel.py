"""Compiled arithmetic of the low-level QP tick (paper III-A-2: eq 7, 8, 16), on preallocated
buffers.

`controllers.qp.WeightedTaskQp` keeps its readable numpy code as the reference path
(`reference=True`); these kernels do the same floating-point operations per entry, so they
differ from it only by the summation order inside matrix products (relative ~1e-15):

- `build_qp`: eq 7's (𝒜, p) by the block formulas, the task targets b_t of eq 16, the
  weighted cost H = Σ w_t² P_tᵀ P_t + εI, c = -Σ w_t² P_tᵀ b_t (eq 8), the torque and
  acceleration bounds, and ‖x_t - x^d‖ per task.
- `solve_unconstrained`: the cost's minimizer by Cholesky, checked against every bound; when it
  is inside them it IS the QP's optimum (status SOLVED), and Γ = 𝒜 q̈ + p and the actuator
  torques (eq 5, clamped) follow. Otherwise (CONSTRAINED) the caller runs PIQP.
- `task_residuals`: ‖P_t q̈ - b_t‖ per task.
- `position_task_rows`, `orientation_task_rows`: an end-effector task's J, J̇q̇, velocity
  (and the position error) from the frame's raw Pinocchio terms (eq 16's r_ee, φ_ee).
- `rows_times_body`: a full-velocity Jacobian's rows times J_tf's body columns (eq 2), summed
  over J_tf's nonzeros only (the frame and CoM Jacobians w.r.t. the body rates).
- `body_com_theta`: the body CoM and θ = atan2(X, Z) with its rate, Jacobian and drift
  (III-B-2), the tail of `dynamics_kernel.compute` (its numpy reference:
  `controllers.dynamics.body_com_theta_reference`).
- `active_limits`: the actuators at their torque limits (diagnostics).

Task rows are stacked: J (m × n, row offset per task), and `terms` (5 × m) whose rows are the
drift J̇q̇, the error x - x^d, the velocity ẋ - ẋ^d, the feedforward ẍ^d and (output) b.
`meta[t] = (row offset, dim)`, `gains[4t : 4t + 4] = (active, w², kp, kv)`.

numba's `error_model="numpy"`: a zero divisor gives inf/NaN, which the finiteness checks turn
into a fallback, instead of a ZeroDivisionError escaping `HierarchicalController.step`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers import dynamics_layout
from controllers.arena import view1, view2

SOLVED, CONSTRAINED, NOT_POSITIVE_DEFINITE = 0, 1, 2
DRIFT, ERROR, VELOCITY, FEEDFORWARD, TARGET = 0, 1, 2, 3, 4  # rows of `terms`
# `Task.kind`: the tasks whose rows `task_rows` writes (TASK_PYTHON: the task writes its own)
(
    TASK_PYTHON,
    TASK_COM_ANGLE,
    TASK_EE_POSITION,
    TASK_EE_ORIENTATION,
    TASK_POSTURE,
    TASK_REGULARIZATION,
    TASK_COM_RADIUS,
) = range(7)


@njit(cache=True, error_model="numpy")
def _nan_min(a, b):
    """np.minimum of two scalars (a NaN propagates)."""
    if a != a or b != b:
        return a + b
    return a if a < b else b


@njit(cache=True, error_model="numpy")
def _nan_max(a, b):
    """np.maximum of two scalars (a NaN propagates)."""
    if a != a or b != b:
        return a + b
    return a if a > b else b


@njit(cache=True, error_model="numpy")
def isolated_manipulator(A, h, k, R, tau0, calA, p, Gw):
    """Eq 7 into calA (n × n) and p (n): Γ = 𝒜 q̈ + p, the wheel coordinates (k = 1: x;
    k = 2: x, ψ with τ0 given) eliminated through their k × k block. Gw (n × 2) is scratch
    for A_qw A_ww⁻¹. The operations of `controllers.dynamics.isolated_manipulator`."""
    n = calA.shape[0]
    if k == 1:
        a = A[0, 0]
        for i in range(n):
            Gw[i, 0] = A[1 + i, 0] / a
    else:
        m00, m01, m10, m11 = A[0, 0], A[0, 1], A[1, 0], A[1, 1]
        det = m00 * m11 - m01 * m10
        i00, i01, i10, i11 = m11 / det, -m01 / det, -m10 / det, m00 / det
        for i in range(n):
            a0, a1 = A[k + i, 0], A[k + i, 1]
            Gw[i, 0] = a0 * i00 + a1 * i10
            Gw[i, 1] = a0 * i01 + a1 * i11
    # A* = A_qq - G A_qwᵀ into calA, rhs = h_q - G h_w (+ G[:, 1] τ0) into p
    for i in range(n):
        for j in range(n):
            s = Gw[i, 0] * A[k + j, 0]
            if k == 2:
                s += Gw[i, 1] * A[k + j, 1]
            calA[i, j] = A[k + i, k + j] - s
        s = Gw[i, 0] * h[0]
        if k == 2:
            s += Gw[i, 1] * h[1]
        p[i] = h[k + i] - s
        if k == 2:
            p[i] = p[i] + Gw[i, 1] * tau0
    beta = 1.0 / (1.0 + Gw[0, 0] / R)
    rhs0 = p[0]
    # row 0 of A* is needed by every row: update rows 1.. first, row 0 last
    for i in range(n - 1, -1, -1):
        b_i = Gw[i, 0] / R
        for j in range(n):
            calA[i, j] = calA[i, j] - beta * (b_i * calA[0, j])
        p[i] = p[i] - beta * b_i * rhs0


@njit(cache=True, error_model="numpy")
def acceleration_bounds(q_body, qd_body, joint_lo, joint_hi, T, T2, big, x_lo, x_hi):
    """q̈ that stops each limited coordinate (the base pitch q1 and the joints q2..qn) within
    T; never an empty box. The operations of `WeightedTaskQp.acceleration_bounds` (limits may
    be ±inf)."""
    for j in range(x_lo.shape[0]):
        qd_T = qd_body[j] * T
        lo_b = 2.0 * (joint_lo[j] - q_body[j] - qd_T) / T2
        hi_b = 2.0 * (joint_hi[j] - q_body[j] - qd_T) / T2
        x_lo[j] = _nan_min(_nan_max(_nan_min(lo_b, _nan_max(hi_b, 0.0)), -big), big)
        x_hi[j] = _nan_min(_nan_max(_nan_max(hi_b, lo_b), -big), big)


@njit(cache=True, error_model="numpy")
def task_cost(J, terms, meta, gains, tikhonov, H, c, error_norms, row):
    """b_t = ẍ^d - Kp e - Kv ė - J̇q̇ (eq 16) into terms[TARGET]; H = εI + Σ w² P_tᵀ P_t and
    c = -Σ w² P_tᵀ b_t (eq 8) over the active tasks; ‖e_t‖ per task (0 when inactive).
    `row` (n) is scratch."""
    n = H.shape[0]
    for i in range(n):
        c[i] = 0.0
        for j in range(n):
            H[i, j] = 0.0
        H[i, i] = tikhonov
    for t in range(meta.shape[0]):
        off, dim = meta[t, 0], meta[t, 1]
        error_norms[t] = 0.0
        if gains[4 * t] == 0.0:
            continue
        w2, kp, kv = gains[4 * t + 1], gains[4 * t + 2], gains[4 * t + 3]
        e2 = 0.0
        for r in range(off, off + dim):
            a_ref = terms[FEEDFORWARD, r] - kp * terms[ERROR, r] - kv * terms[VELOCITY, r]
            terms[TARGET, r] = a_ref - terms[DRIFT, r]
            e2 += terms[ERROR, r] * terms[ERROR, r]
        error_norms[t] = math.sqrt(e2)
        # c_i -= Σ_r (w² J[r, i]) b_r, each i's sum over the rows in order, the rows outer
        # so that the inner loop runs along J's row (`row` holds the sums)
        for i in range(n):
            row[i] = 0.0
        for r in range(off, off + dim):
            b_r = terms[TARGET, r]
            for i in range(n):
                row[i] += (w2 * J[r, i]) * b_r
        for i in range(n):
            c[i] -= row[i]
        for i in range(n):
            # row i of w² P_tᵀ P_t, summed over the task's rows in order (as a dot product
            # does), with the inner loop along contiguous memory; a zero J[r, i] adds only
            # zeros (posture and regularization rows are mostly zero), so it is skipped
            for j in range(n):
                row[j] = 0.0
            for r in range(off, off + dim):
                w_ri = w2 * J[r, i]
                if w_ri == 0.0:
                    continue
                for j in range(n):
                    row[j] += w_ri * J[r, j]
            for j in range(n):
                H[i, j] += row[j]


@njit(cache=True, error_model="numpy")
def build_qp(
    A,
    h,
    k,
    R,
    tau0,
    gamma_lim,
    q_body,
    qd_body,
    joint_lo,
    joint_hi,
    T,
    T2,
    big,
    J,
    terms,
    meta,
    gains,
    tikhonov,
    H,
    c,
    calA,
    p,
    bounds,
    Gw,
    error_norms,
):
    """The whole QP of one tick: eq 7, eq 8/16 cost, bounds. `bounds` rows: g_lo, g_hi (on Γ),
    x_lo, x_hi (on q̈); gamma_lim = [|τ1|max, body torque limits]. Gw (n × 2): scratch."""
    isolated_manipulator(A, h, k, R, tau0, calA, p, Gw)
    for i in range(p.shape[0]):
        bounds[1, i] = gamma_lim[i] - p[i]
        bounds[0, i] = -gamma_lim[i] - p[i]
    acceleration_bounds(q_body, qd_body, joint_lo, joint_hi, T, T2, big, bounds[2], bounds[3])
    task_cost(J, terms, meta, gains, tikhonov, H, c, error_norms, np.empty(H.shape[0]))


@njit(cache=True, error_model="numpy")
def cholesky_solve(H, rhs, L, x):
    """x = H⁻¹ rhs by H = L Lᵀ (lower triangle of H read); False if H is not positive
    definite (a pivot <= 0 or NaN)."""
    n = H.shape[0]
    for j in range(n):
        s = H[j, j]
        for m in range(j):
            s -= L[j, m] * L[j, m]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = H[i, j]
            for m in range(j):
                s -= L[i, m] * L[j, m]
            L[i, j] = s / d
    for i in range(n):  # L y = rhs
        s = rhs[i]
        for m in range(i):
            s -= L[i, m] * x[m]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ x = y
        s = x[i]
        for m in range(i + 1, n):
            s -= L[m, i] * x[m]
        x[i] = s / L[i, i]
    return True


@njit(cache=True, error_model="numpy")
def solve_unconstrained(
    H,
    c,
    calA,
    p,
    g_lo,
    g_hi,
    x_lo,
    x_hi,
    tau0,
    r_over_l,
    planar,
    act_body,
    act_wheels,
    tau_lim,
    L,
    qdd,
    gamma,
    tau,
):
    """The cost's minimizer q̈ = -H⁻¹c; SOLVED when it is finite and inside every bound, then
    Γ = 𝒜 q̈ + p and the actuator torques (body from Γ[1:], wheels by eq 5 from τ0, τ1,
    clamped to their limits) are filled. CONSTRAINED / NOT_POSITIVE_DEFINITE otherwise."""
    n = H.shape[0]
    for i in range(n):
        gamma[i] = -c[i]  # the right-hand side, overwritten below
    if not cholesky_solve(H, gamma, L, qdd):
        return NOT_POSITIVE_DEFINITE
    inside = True
    for i in range(n):
        x = qdd[i]
        if not (x - x == 0.0 and x >= x_lo[i] and x <= x_hi[i]):
            inside = False
    for i in range(n):
        g = 0.0
        for j in range(n):
            g += calA[i, j] * qdd[j]
        if not (g >= g_lo[i] and g <= g_hi[i]):
            inside = False
        gamma[i] = g + p[i]
    if not inside:
        return CONSTRAINED
    for j in range(act_body.shape[0]):
        tau[act_body[j]] = gamma[1 + j]
    tau1 = gamma[0]
    if planar:
        tau[act_wheels[0]] = -tau1
    else:
        tau[act_wheels[0]] = -tau1 / 2 - r_over_l * tau0
        tau[act_wheels[1]] = -tau1 / 2 + r_over_l * tau0
    for a in range(tau.shape[0]):
        tau[a] = _nan_min(_nan_max(tau[a], -tau_lim[a]), tau_lim[a])
    return SOLVED


@njit(cache=True, error_model="numpy")
def task_residuals(J, terms, meta, gains, qdd, out):
    """‖P_t q̈ - b_t‖ per task (0 when inactive: gains[4t] == 0)."""
    n = qdd.shape[0]
    for t in range(meta.shape[0]):
        off, dim = meta[t, 0], meta[t, 1]
        out[t] = 0.0
        if gains[4 * t] == 0.0:
            continue
        r2 = 0.0
        for r in range(off, off + dim):
            s = 0.0
            for j in range(n):
                s += J[r, j] * qdd[j]
            s -= terms[TARGET, r]
            r2 += s * s
        out[t] = math.sqrt(r2)


@njit(cache=True, error_model="numpy")
def active_limits(tau, active_lim):
    """Indices of the torques at (or within ACTIVE_TOL of) their limits: |τ| >= lim."""
    count = 0
    for a in range(tau.shape[0]):
        if abs(tau[a]) >= active_lim[a]:
            count += 1
    hits = np.empty(count, dtype=np.intp)
    count = 0
    for a in range(tau.shape[0]):
        if abs(tau[a]) >= active_lim[a]:
            hits[count] = a
            count += 1
    return hits


@njit(cache=True, error_model="numpy")
def rows_times_body(J_full, first, J_tf_body, pattern, out):
    """out[r] = J_full[first + r] J_tf_body for each row r of out: a Jacobian w.r.t. the full
    velocity → w.r.t. the body rates (eq 2). `pattern` = (col_ptr, rows, k): J_tf's nonzeros
    column by column, rows ascending (`WipModel.transform_jacobian_pattern`), and J_tf_body =
    J_tf's columns k... Each entry is the dense dot product's sum, in its order, over the
    nonzeros of its column only (20 of Krang's 450 entries): a zero term would leave the sum,
    which starts at +0.0, as it is (J_full finite), so the result is the dense one, bit for
    bit."""
    col_ptr, rows, k = pattern
    for j in range(J_tf_body.shape[1]):
        for r in range(out.shape[0]):
            s = 0.0
            for p in range(col_ptr[k + j], col_ptr[k + j + 1]):
                m = rows[p]
                s += J_full[first + r, m] * J_tf_body[m, j]
            out[r, j] = s


@njit(cache=True, error_model="numpy")
def _frame_rows(J_frame, J_tf_body, pattern, first, v6, a6, J, drift, velocity):
    """Rows first..first+2 (0: linear, 3: angular) of J_frame J_tf_body (the frame Jacobian
    w.r.t. the body rates), of the classical acceleration (J̇q̇) and of the velocity."""
    rows_times_body(J_frame, first, J_tf_body, pattern, J[:3])
    for r in range(3):
        drift[r] = a6[first + r]
        velocity[r] = v6[first + r]


@njit(cache=True, error_model="numpy")
def position_task_rows(
    J_frame, J_tf_body, pattern, v6, a6, oMf, axle, target, J, drift, error, velocity
):
    """EePositionTask.terms in place: error = (p_frame - axle) - target (heading frame)."""
    _frame_rows(J_frame, J_tf_body, pattern, 0, v6, a6, J, drift, velocity)
    for i in range(3):
        error[i] = (oMf[i, 3] - axle[i]) - target[i]


@njit(cache=True, error_model="numpy")
def orientation_task_rows(
    J_frame, J_tf_body, pattern, v6, a6, oMf, R_d, J, drift, error, velocity, scratch
):
    """EeOrientationTask.terms in place: error = R_d log3(R_dᵀ R) (world), with `log3` (the
    same map as pin.log3). `scratch` (3 × 3 + 3 = 12 floats) holds R_dᵀ R and the log."""
    _frame_rows(J_frame, J_tf_body, pattern, 3, v6, a6, J, drift, velocity)
    rel = scratch[:9].reshape((3, 3))
    for i in range(3):
        for j in range(3):
            rel[i, j] = R_d[0, i] * oMf[0, j] + R_d[1, i] * oMf[1, j] + R_d[2, i] * oMf[2, j]
    w = scratch[9:12]
    log3(rel, w)
    for i in range(3):
        error[i] = R_d[i, 0] * w[0] + R_d[i, 1] * w[1] + R_d[i, 2] * w[2]


@njit(cache=True, error_model="numpy")
def _renormalize_rotation(R):
    """Pinocchio's renormalize_rotation_matrix, in place."""
    n0 = math.sqrt(R[0, 0] ** 2 + R[1, 0] ** 2 + R[2, 0] ** 2)
    n1 = math.sqrt(R[0, 1] ** 2 + R[1, 1] ** 2 + R[2, 1] ** 2)
    for i in range(3):
        R[i, 0] /= n0
        R[i, 1] /= n1
    for c, a, b in ((2, 0, 1), (0, 1, 2)):  # column c = column a × column b
        R[0, c] = R[1, a] * R[2, b] - R[2, a] * R[1, b]
        R[1, c] = R[2, a] * R[0, b] - R[0, a] * R[2, b]
        R[2, c] = R[0, a] * R[1, b] - R[1, a] * R[0, b]


@njit(cache=True, error_model="numpy")
def log3(R, out):
    """The rotation vector of R (angle in [0, π]) into out, the map of pin.log3: R is first
    renormalized as Pinocchio does (columns 0, 1 unit, 2 = 0 × 1, then 0 = 1 × 2: a user's
    slightly non-orthonormal target), then taken through its unit quaternion (Shepperd's
    branch choice, as Eigen's Quaternion(R)), which stays exact near π. `R` is overwritten
    by its renormalized self (scratch of the caller)."""
    _renormalize_rotation(R)
    t = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)  # x, y, z, w
    if t > 0.0:
        s = math.sqrt(t + 1.0)
        q[3] = 0.5 * s
        s = 0.5 / s
        q[0] = (R[2, 1] - R[1, 2]) * s
        q[1] = (R[0, 2] - R[2, 0]) * s
        q[2] = (R[1, 0] - R[0, 1]) * s
    else:
        i = 0
        if R[1, 1] > R[0, 0]:
            i = 1
        if R[2, 2] > R[i, i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(R[i, i] - R[j, j] - R[k, k] + 1.0)
        q[i] = 0.5 * s
        s = 0.5 / s
        q[3] = (R[k, j] - R[j, k]) * s
        q[j] = (R[j, i] + R[i, j]) * s
        q[k] = (R[k, i] + R[i, k]) * s
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = 1.0 if q[3] >= 0.0 else -1.0  # the quaternion with w >= 0: angle in [0, π]
    w = sign * q[3] / norm
    v2 = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]) / (norm * norm)
    v_norm = math.sqrt(v2)
    if v2 < 1e-12:  # small angle: θ/‖v‖ = 2/w (1 - ‖v‖²/(3w²)) + O(‖v‖⁴)
        factor = 2.0 / w * (1.0 - v2 / (3.0 * w * w))
    else:
        factor = 2.0 * math.atan2(v_norm, w) / v_norm
    for i in range(3):
        out[i] = factor * sign * q[i] / norm


@njit(cache=True, error_model="numpy")
def body_com_theta(
    Jc,
    J_tf_body,
    pattern,
    com,
    vcom,
    acom,
    axle,
    scale,
    J_com_body,
    com_body,
    com_vel,
    com_drift,
    J_theta,
):
    """The body CoM in the heading frame (scale = M_total / M_body), its velocity, drift and
    Jacobian w.r.t. the body rates, and θ = atan2(X, Z) with θ̇ = (Z Ẋ - X Ż) / L², J_θ and
    J̇_θq̇ (III-B-2), in place; returns (θ, θ̇, J̇_θq̇). `dynamics_kernel.compute`'s tail."""
    n = J_tf_body.shape[1]
    rows_times_body(Jc, 0, J_tf_body, pattern, J_com_body)
    for r in range(3):
        for j in range(n):
            J_com_body[r, j] = scale * J_com_body[r, j]
        com_body[r] = scale * (com[r] - axle[r])
        com_vel[r] = scale * vcom[r]
        com_drift[r] = scale * acom[r]
    X, Z = com_body[0], com_body[2]
    Xd, Zd = com_vel[0], com_vel[2]
    L2 = X * X + Z * Z
    theta = math.atan2(X, Z)
    for j in range(n):
        J_theta[j] = (Z * J_com_body[0, j] - X * J_com_body[2, j]) / L2
    theta_dot = (Z * Xd - X * Zd) / L2
    ax, az = com_drift[0], com_drift[2]
    theta_drift = (Z * ax - X * az) / L2 - 2 * theta_dot * (X * Xd + Z * Zd) / L2
    return theta, theta_dot, theta_drift


def empty_rows(m: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Zeroed (J, terms) buffers for m stacked task rows over n accelerations."""
    return np.zeros((m, n)), np.zeros((5, m))


@njit(cache=True, error_model="numpy")
def com_radius_rows(J_com_body, com, vel, acc, target, rows, drift, error, velocity):
    """`tasks.ComRadiusTask`'s row: L = hypot(X, Z) of the body CoM in the heading frame,
    J_L = (X J_X + Z J_Z) / L, L̇ = (X Ẋ + Z Ż) / L, J̇_L q̇ = (X a_X + Z a_Z + Ẋ² + Ż² - L̇²) / L
    (a = J̇_com q̇), error L - target[0]."""
    X, Z, Xd, Zd = com[0], com[2], vel[0], vel[2]
    L = math.sqrt(X * X + Z * Z)
    L_dot = (X * Xd + Z * Zd) / L
    for j in range(rows.shape[1]):
        rows[0, j] = (X * J_com_body[0, j] + Z * J_com_body[2, j]) / L
    drift[0] = (X * acc[0] + Z * acc[2] + Xd * Xd + Zd * Zd - L_dot * L_dot) / L
    error[0] = L - target[0]
    velocity[0] = L_dot


@njit(cache=True, error_model="numpy")
def task_rows(kinds, slots, targets, gains, meta, J, terms, kin, pattern, k, scratch):
    """The rows of every active task of a compiled kind, as its `Task.write_terms` writes them
    (the same operations: tests/controllers/test_qp_kernel.py checks them bit-equal).
    `targets[t]`: task t's `target_vector`; `slots[t]`: its frame in the `kin` arrays
    (`dynamics_layout.qp_inputs`); `pattern`: J_tf's (`rows_times_body`); rows that are never
    written stay zero."""
    (
        frame_jac,
        frame_vel,
        frame_acc,
        frame_pose,
        J_tf_body,
        axle,
        J_theta,
        theta_terms,
        q_body,
        qd_min,
        J_com_body,
        com_body,
        com_vel,
        com_drift,
    ) = kin
    for t in range(kinds.shape[0]):
        if gains[4 * t] == 0.0:
            continue
        off, dim, kind = meta[t, 0], meta[t, 1], kinds[t]
        tg = targets[t]
        rows = J[off : off + dim]
        drift = terms[DRIFT, off : off + dim]
        error = terms[ERROR, off : off + dim]
        velocity = terms[VELOCITY, off : off + dim]
        if kind == TASK_COM_ANGLE:
            rows[0, :] = J_theta
            drift[0] = theta_terms[2]
            error[0] = theta_terms[0] - tg[0]
            velocity[0] = theta_terms[1] - tg[1]
            terms[FEEDFORWARD, off] = tg[2]
        elif kind == TASK_COM_RADIUS:
            com_radius_rows(
                J_com_body, com_body, com_vel, com_drift, tg, rows, drift, error, velocity
            )
        elif kind == TASK_EE_POSITION:
            f = slots[t]
            position_task_rows(
                frame_jac[f],
                J_tf_body,
                pattern,
                frame_vel[f],
                frame_acc[f],
                frame_pose[f],
                axle,
                tg,
                rows,
                drift,
                error,
                velocity,
            )
        elif kind == TASK_EE_ORIENTATION:
            f = slots[t]
            orientation_task_rows(
                frame_jac[f],
                J_tf_body,
                pattern,
                frame_vel[f],
                frame_acc[f],
                frame_pose[f],
                tg.reshape((3, 3)),
                rows,
                drift,
                error,
                velocity,
                scratch,
            )
        elif kind == TASK_POSTURE:  # J = diag(w) [0 | I], e = w (q - q_ref), ė = w q̇
            for r in range(dim):
                w = tg[dim + r]
                for j in range(rows.shape[1]):
                    rows[r, j] = w * (1.0 if j == r + 1 else 0.0)
                error[r] = (q_body[1 + r] - tg[r]) * w
                velocity[r] = w * qd_min[k + 1 + r]
        elif kind == TASK_REGULARIZATION:  # J = I, ė = q̇
            for r in range(dim):
                for j in range(rows.shape[1]):
                    rows[r, j] = 1.0 if j == r else 0.0
                velocity[r] = qd_min[k + r]


# `WeightedTaskQp`'s arena, in this order (consts: R, T, T², the unlimited |q̈| box, the
# Tikhonov weight, R / L).
QP_BUFFERS = (
    "H",
    "vec",
    "calA",
    "Gw",
    "L",
    "scratch",
    "gamma_lim",
    "joint_lo",
    "joint_hi",
    "tau_lim",
    "consts",
)


@njit(cache=True, error_model="numpy")
def low_level_tick(
    task_ints,
    task_ints_layout,
    task_floats,
    task_floats_layout,
    targets,
    data_buf,
    data_layout,
    qp_buf,
    qp_layout,
    qp_ints,
    qp_ints_layout,
    tau0,
    out,
):
    """The low-level QP of one tick in one call (the fused tick): the compiled tasks' rows
    (`task_rows`), eq 7 + the eq 8/16 cost + bounds (`build_qp`), the cost's minimizer checked
    against the bounds (`solve_unconstrained`) and, when it is the optimum, the residuals.
    Returns SOLVED / CONSTRAINED / NOT_POSITIVE_DEFINITE (then the caller solves the built
    problem with PIQP). Arenas (buffer, layout), as `qp.TaskStack` and `WeightedTaskQp` build
    them: the task table (ints: kinds, frame slots, meta; floats: J, terms, norms, gains),
    `WipData.arena`, the QP's buffers (QP_BUFFERS) and its ints ((n wheel coordinates,
    planar), the body and wheel actuators, J_tf's column pointers and rows); `targets`: each
    task's target vector."""
    kinds, slots = view1(task_ints, task_ints_layout, 0), view1(task_ints, task_ints_layout, 1)
    meta = view2(task_ints, task_ints_layout, 2)
    J, terms = view2(task_floats, task_floats_layout, 0), view2(task_floats, task_floats_layout, 1)
    norms, gains = (
        view2(task_floats, task_floats_layout, 2),
        view1(task_floats, task_floats_layout, 3),
    )
    error_norms, residual_norms = norms[0], norms[1]
    ints, act_body = view1(qp_ints, qp_ints_layout, 0), view1(qp_ints, qp_ints_layout, 1)
    act_wheels = view1(qp_ints, qp_ints_layout, 2)
    kin, (A, h, q_body, qd_min) = dynamics_layout.qp_inputs(data_buf, data_layout)
    H, vec, calA, Gw, L, scratch = (
        view2(qp_buf, qp_layout, 0),
        view2(qp_buf, qp_layout, 1),
        view2(qp_buf, qp_layout, 2),
        view2(qp_buf, qp_layout, 3),
        view2(qp_buf, qp_layout, 4),
        view1(qp_buf, qp_layout, 5),
    )
    gamma_lim, joint_lo, joint_hi = (
        view1(qp_buf, qp_layout, 6),
        view1(qp_buf, qp_layout, 7),
        view1(qp_buf, qp_layout, 8),
    )
    tau_lim, consts = view1(qp_buf, qp_layout, 9), view1(qp_buf, qp_layout, 10)
    R, T, T2, big, tikhonov, r_over_l = (
        consts[0],
        consts[1],
        consts[2],
        consts[3],
        consts[4],
        consts[5],
    )
    k, planar = ints[0], ints[1] != 0
    c, p, bounds = vec[0], vec[1], vec[2:]
    qdd, gamma, tau = out
    pattern = (view1(qp_ints, qp_ints_layout, 3), view1(qp_ints, qp_ints_layout, 4), k)
    task_rows(kinds, slots, targets, gains, meta, J, terms, kin, pattern, k, scratch)
    build_qp(
        A,
        h,
        k,
        R,
        tau0,
        gamma_lim,
        q_body,
        qd_min[k:],
        joint_lo,
        joint_hi,
        T,
        T2,
        big,
        J,
        terms,
        meta,
        gains,
        tikhonov,
        H,
        c,
        calA,
        p,
        bounds,
        Gw,
        error_norms,
    )
    code = solve_unconstrained(
        H,
        c,
        calA,
        p,
        bounds[0],
        bounds[1],
        bounds[2],
        bounds[3],
        tau0,
        r_over_l,
        planar,
        act_body,
        act_wheels,
        tau_lim,
        L,
        qdd,
        gamma,
        tau,
    )
    if code == SOLVED:
        task_residuals(J, terms, meta, gains, qdd, residual_norms)
    return code


@njit(cache=True, error_model="numpy")
def sample_rows(rows, steps) -> tuple[float, float, float, float]:
    """The MPC's prediction (`hierarchical.HighLevelTargets.rows`: θ, θ̇ of its N+1 states,
    θ̈_ref, τ0 of its N steps) `steps` = (t - t_s) / dt_s after its start (§IV): θ, θ̇ linear
    between the predicted states, θ̈_ref and τ0 those of the step, clamped to the prediction.
    Raises ValueError on a non-finite time."""
    if not math.isfinite(steps):
        raise ValueError("HighLevelTargets.at: the time is not finite")
    last = rows.shape[1] - 2  # the last control
    s = min(max(steps, 0.0), last + 1.0)  # (past the end: the last step's end, as unclamped)
    j = min(int(s), last)
    frac = min(s - j, 1.0)
    return (
        rows[0, j] + frac * (rows[0, j + 1] - rows[0, j]),
        rows[1, j] + frac * (rows[1, j + 1] - rows[1, j]),
        rows[2, j],
        rows[3, j],
    )


@njit(cache=True, error_model="numpy")
def clamp_tau0(tau0, planar, cap):
    """The MPC's τ0 with |τ0| <= cap, so that τ1 keeps room within the wheel limits (eq 5); 0
    on a planar robot. As Python's min(max(τ0, -cap), cap) picks it: NaN passes through."""
    if planar:
        return 0.0
    if -cap > tau0:
        return -cap
    if cap < tau0:
        return cap
    return tau0


@njit(cache=True, error_model="numpy")
def yaw_cap(tau0_cap, wheel_lim_min, tau1_prev, reserve, r_over_l):
    """Balance before yaw (eq 5): τ0's cap shrinks to what the previous tick's |τ1| leaves of
    the wheel limits, less `reserve` [N m] per wheel, never above `tau0_cap`. Both terms share
    each wheel's torque (-τ1/2 ∓ (R/L)τ0); when a push saturates τ1, balance claims the whole
    limit within a few ticks and the yaw waits, as clamping each wheel's torque does in the
    decoupled baseline. 0 on a planar robot (r_over_l = 0)."""
    if r_over_l == 0.0:
        return 0.0
    room = (wheel_lim_min - 0.5 * abs(tau1_prev) - reserve) / r_over_l
    return min(tau0_cap, max(room, 0.0))


@njit(cache=True, error_model="numpy")
def tau1_limit(tau0, planar, r_over_l, wheel_lim_min):
    """Largest |τ1| with both wheel torques -τ1/2 ∓ (R/L)τ0 within their limits (eq 5)."""
    if planar:
        return wheel_lim_min
    return 2.0 * (wheel_lim_min - abs(r_over_l * tau0))


@njit(cache=True, error_model="numpy")
def low_level_tick_following(
    rows,
    steps,
    com_target,
    task_ints,
    task_ints_layout,
    task_floats,
    task_floats_layout,
    targets,
    data_buf,
    data_layout,
    qp_buf,
    qp_layout,
    qp_ints,
    qp_ints_layout,
    out,
):
    """`low_level_tick` following the MPC's prediction, in one call: θ^d, θ̇^d, θ̈^d sampled
    from `rows` (`sample_rows`) into the CoM-angle task's targets (`com_target`, one of
    `targets`), the MPC's τ0 clamped so that τ1 keeps room within the wheel limits and |τ1|'s
    limit set from it (eq 5: `clamp_tau0`, `tau1_limit`), then the QP tick. Returns (code, θ^d,
    θ̇^d, θ̈^d, τ0 of the MPC, τ0 clamped)."""
    theta, theta_dot, theta_ddot, tau0_ref = sample_rows(rows, steps)
    com_target[0], com_target[1], com_target[2] = theta, theta_dot, theta_ddot
    planar, consts = view1(qp_ints, qp_ints_layout, 0)[1] != 0, view1(qp_buf, qp_layout, 10)
    r_over_l, wheel_lim_min = consts[5], consts[7]
    tau0 = clamp_tau0(
        tau0_ref, planar, yaw_cap(consts[6], wheel_lim_min, consts[9], consts[8], r_over_l)
    )
    # gamma_lim[0]: |τ1|'s limit
    view1(qp_buf, qp_layout, 6)[0] = tau1_limit(tau0, planar, r_over_l, wheel_lim_min)
    code = low_level_tick(
        task_ints,
        task_ints_layout,
        task_floats,
        task_floats_layout,
        targets,
        data_buf,
        data_layout,
        qp_buf,
        qp_layout,
        qp_ints,
        qp_ints_layout,
        tau0,
        out,
    )
    return code, theta, theta_dot, theta_ddot, tau0_ref, tau0
