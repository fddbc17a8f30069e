"""`controllers.dynamics.WipModel.compute` compiled (eq 2-3, III-B-2), on preallocated buffers.

`compute` is the whole of it in one call; its parts:

- `minimal_state`: (ψ, q1) from the base quaternion, q_body, qd_min (eq 2 inverted), the
  q1-dependent entries of J_tf, the heading-frame configuration q_h, v = J_tf qd_min and the
  body-rates-only v of the kinematics pass.
- the rigid-body passes of `controllers.rbd_kernel` (M, nle; CoM, frames, wheel origins), which
  the numpy reference gets from Pinocchio.
- `project_dynamics`: J̇_tf qd and eq 3's A = J_tfᵀ M J_tf,
  h = J_tfᵀ (M J̇_tf qd + nle + D v), the products over J_tf's structural nonzeros (CSC).
- `qp_kernel.body_com_theta`: the body CoM and θ.

`controllers.dynamics.compute_reference` keeps the Pinocchio + numpy code they replace; the
kernels do the same floating-point operations per entry except inside the rigid-body passes
and the matrix products' summation order (tests/controllers/test_dynamics.py: 1e-12 relative).

numba's `error_model="numpy"`: a zero divisor gives inf/NaN instead of raising.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers import qp_kernel, rbd_kernel
from controllers.dynamics_layout import BUFFERS, constants, data_views, rbd_work_views
from controllers.errors import all_finite_flat


@njit(cache=True, error_model="numpy")
def heading_pitch(q, planar):
    """(ψ, q1) of the base, R_base = Rz(ψ) Ry(q1): `WipModel.heading_pitch_from_q`."""
    if planar:
        return 0.0, q[2]
    x, y, z, w = q[3], q[4], q[5], q[6]
    tx, ty, tz = 2.0 * x, 2.0 * y, 2.0 * z
    txx, tzz = tx * x, tz * z
    r01 = ty * x - tz * w
    r11 = 1.0 - (txx + tzz)
    r02 = tz * x + ty * w
    r12 = tz * y - tx * w
    r22 = 1.0 - (txx + ty * y)
    psi = math.atan2(-r01, r11)
    c, s = math.cos(psi), math.sin(psi)
    return psi, math.atan2(r02 * c + r12 * s, r22)


@njit(cache=True, error_model="numpy")
def minimal_state(
    q, v, planar, iq_body, iv_body, J_tf, J_tf_body, q_h, q_body, qd_min, v_full, v_body
):
    """`fill_minimal_state_reference` in place, plus v_full = J_tf qd_min and v_body = J_tf_body
    qd_min[k:] (eq 2); returns (ψ, q1, X0, Y0), the ground pose."""
    psi, q1 = heading_pitch(q, planar)
    k = 1 if planar else 2
    q_body[0] = q1
    for i in range(iq_body.shape[0]):
        q_body[1 + i] = q[iq_body[i]]
    c, s = math.cos(q1), math.sin(q1)
    if planar:
        qd_min[0] = v[0]
        qd_min[1] = v[2]
    else:
        J_tf[0, 0], J_tf[2, 0] = c, s
        J_tf[3, 1], J_tf[5, 1] = -s, c
        qd_min[0] = c * v[0] + s * v[2]  # forward speed: v_local · (cos q1, 0, sin q1)
        qd_min[1] = -s * v[3] + c * v[5]  # yaw rate: ω_local · (-sin q1, 0, cos q1)
        qd_min[2] = v[4]
    for i in range(iv_body.shape[0]):
        qd_min[k + 1 + i] = v[iv_body[i]]
    for i in range(q.shape[0]):
        q_h[i] = q[i]
    if planar:
        q_h[0], q_h[1], q_h[2] = 0.0, 0.0, q1
    else:
        q_h[0] = q_h[1] = q_h[2] = 0.0
        q_h[3], q_h[4], q_h[5], q_h[6] = 0.0, math.sin(q1 / 2), 0.0, math.cos(q1 / 2)
    nv, n_min = J_tf.shape
    for r in range(nv):
        s_full = 0.0
        for j in range(n_min):
            s_full += J_tf[r, j] * qd_min[j]
        v_full[r] = s_full
        s_body = 0.0
        for j in range(n_min - k):
            s_body += J_tf_body[r, j] * qd_min[k + j]
        v_body[r] = s_body
    return psi, q1, q[0], (0.0 if planar else q[1])


@njit(cache=True, error_model="numpy")
def project_dynamics(
    M_sym, nle, J_tf, col_ptr, rows, damping, v_full, qd_min, q1, planar, MJ, f, A, h
):
    """Eq 3 in place from the full (symmetric) mass matrix: f = M J̇_tf qd + nle + D v,
    MJ = M J_tf, A = J_tfᵀ MJ, h = J_tfᵀ f. Column j of J_tf has its nonzeros at
    rows[col_ptr[j] : col_ptr[j + 1]]."""
    nv, n_min = J_tf.shape
    # J̇_tf qd (`WipModel.transform_jacobian_dot_v`): nonzero at 0, 2, 3, 5 in 3D only
    for i in range(nv):
        f[i] = 0.0
    if not planar:
        c, s = math.cos(q1), math.sin(q1)
        xd, psid, q1d = qd_min[0], qd_min[1], qd_min[2]
        j0, j2, j3, j5 = -s * xd * q1d, c * xd * q1d, -c * psid * q1d, -s * psid * q1d
        for i in range(nv):
            f[i] = M_sym[i, 0] * j0 + M_sym[i, 2] * j2 + M_sym[i, 3] * j3 + M_sym[i, 5] * j5
    for i in range(nv):
        f[i] = f[i] + nle[i] + damping[i] * v_full[i]
    # Each entry is the sum over J_tf's nonzeros of its column in order; the loops are ordered
    # so that the innermost runs along contiguous memory (M_sym's row rows[p] is its column,
    # bit for bit: the rigid-body pass writes both triangles with one value), which leaves
    # every entry's operations as they were.
    for i in range(nv):
        for j in range(n_min):
            MJ[i, j] = 0.0
    for j in range(n_min):
        for p in range(col_ptr[j], col_ptr[j + 1]):
            r, b = rows[p], J_tf[rows[p], j]
            for i in range(nv):
                MJ[i, j] += M_sym[r, i] * b
    for i in range(n_min):
        s_h = 0.0
        for j in range(n_min):
            A[i, j] = 0.0
        for p in range(col_ptr[i], col_ptr[i + 1]):
            r, a = rows[p], J_tf[rows[p], i]
            s_h += a * f[r]
            for j in range(n_min):
                A[i, j] += a * MJ[r, j]
        h[i] = s_h


@njit(cache=True, error_model="numpy")
def compute(q, v, int_consts, int_layout, float_consts, float_layout, buf, layout):
    """`WipModel.compute` in one call: the minimal state (eq 2), M and nle of the
    heading-frame configuration (`rbd_kernel.dynamics`), eq 3's A, h, the kinematics pass at
    the body rates (`rbd_kernel.kinematics_same_q`: CoM, task frames, wheel origins), the axle
    midpoint and the body CoM's θ (III-B-2). The constants: `WipData.kernel_consts`, its int64
    and float64 arenas (`dynamics_layout.constants`); `buf`, `layout`: `WipData.arena` (the
    BUFFERS, then the rigid-body passes' workspace). Returns
    (ψ, q1, X0, Y0, θ, θ̇, J̇_θ q̇); the last three are also written into `theta_terms` (the
    fused QP tick reads them there). A q or v that is not finite: (nan,) * 7 and nothing
    written (`WipModel.compute` raises)."""
    if not (all_finite_flat(q) and all_finite_flat(v)):
        nan = math.nan
        return nan, nan, nan, nan, nan, nan, nan
    consts, rbd_arrays = constants(int_consts, int_layout, float_consts, float_layout)
    planar, iq_body, iv_body, col_ptr, rows, damping, com_scale = consts
    (
        J_tf,
        J_tf_body,
        q_h,
        q_body,
        qd_min,
        v_full,
        v_body,
        M,
        nle,
        MJ,
        force,
        A,
        h,
        wheel_pos,
        com_total,
        Jc,
        frame_jac,
        frame_vel,
        frame_acc,
        frame_pose,
        axle,
        J_com_body,
        com_body,
        com_vel,
        com_drift,
        J_theta,
        theta_terms,
    ) = data_views(buf, layout)
    com, vcom, acom = com_total[0], com_total[1], com_total[2]
    rbd_work = rbd_work_views(buf, layout, len(BUFFERS))
    psi, q1, X0, Y0 = minimal_state(
        q, v, planar, iq_body, iv_body, J_tf, J_tf_body, q_h, q_body, qd_min, v_full, v_body
    )
    rbd_kernel.dynamics(rbd_arrays, rbd_work, q_h, v_full, M, nle)
    project_dynamics(
        M, nle, J_tf, col_ptr, rows, damping, v_full, qd_min, q1, planar, MJ, force, A, h
    )
    rbd_kernel.kinematics_same_q(
        rbd_arrays,
        rbd_work,
        v_body,
        wheel_pos,
        com,
        vcom,
        acom,
        Jc,
        frame_jac,
        frame_vel,
        frame_acc,
        frame_pose,
    )
    n_wheels = wheel_pos.shape[0]
    for r in range(3):  # the axle midpoint: the mean of the wheel origins
        if n_wheels == 2:
            axle[r] = (wheel_pos[0, r] + wheel_pos[1, r]) / 2.0
        else:
            total = 0.0
            for w in range(n_wheels):
                total += wheel_pos[w, r]
            axle[r] = total / n_wheels
    theta, theta_dot, theta_drift = qp_kernel.body_com_theta(
        Jc,
        J_tf_body,
        (col_ptr, rows, 1 if planar else 2),
        com,
        vcom,
        acom,
        axle,
        com_scale,
        J_com_body,
        com_body,
        com_vel,
        com_drift,
        J_theta,
    )
    theta_terms[0], theta_terms[1], theta_terms[2] = theta, theta_dot, theta_drift
    return psi, q1, X0, Y0, theta, theta_dot, theta_drift


def csc_pattern(J_pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(col_ptr, rows) of a matrix's nonzeros, column by column."""
    nz = [np.flatnonzero(J_pattern[:, j]) for j in range(J_pattern.shape[1])]
    col_ptr = np.zeros(len(nz) + 1, dtype=np.int64)
    col_ptr[1:] = np.cumsum([len(r) for r in nz])
    rows = np.concatenate(nz).astype(np.int64) if nz else np.zeros(0, dtype=np.int64)
    return col_ptr, rows
