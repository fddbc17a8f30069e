"""Where `WipData`'s compiled-path arrays lie in its arena (controllers/arena.py): the order and
dimensions that `WipData` packs them in and that the kernels reading them (dynamics_kernel's
compute, qp_kernel's low-level tick) take their views back in."""

from __future__ import annotations

from numba import njit

from controllers import rbd_kernel
from controllers.arena import view1, view2, view3

# The WipData arrays `compute` reads and writes, in the arena in this order (their number of
# dimensions in BUFFER_NDIMS), then the rigid-body passes' workspace (rbd_kernel.WORK_NAMES,
# WORK_NDIMS). `data_views` / `rbd_work_views` take the views back in the same order.
BUFFERS = (
    "J_tf",
    "J_tf_body",
    "q_h",
    "q_body",
    "qd_min",
    "v_full",
    "v_body",
    "M_sym",
    "nle",
    "MJ",
    "force_nv",
    "A",
    "h",
    "wheel_origins",
    "com_total",
    "Jc_total",
    "frame_jac",
    "frame_vel",
    "frame_acc",
    "frame_pose",
    "axle_in_world_m",
    "J_com_body",
    "com_body_in_heading_m",
    "com_body_vel_in_heading",
    "com_body_drift",
    "J_theta",
    "theta_terms",
)
BUFFER_NDIMS = (2, 2, 1, 1, 1, 1, 1, 2, 1, 2, 1, 2, 1, 2, 2, 2, 3, 2, 2, 3, 1, 2, 1, 1, 1, 1, 1)
WORK_NDIMS = (3, 2, 2, 2, 2, 1, 2, 3, 2, 1, 2)


@njit(cache=True, inline="always")
def data_views(b, lay):
    return (
        view2(b, lay, 0),
        view2(b, lay, 1),
        view1(b, lay, 2),
        view1(b, lay, 3),
        view1(b, lay, 4),
        view1(b, lay, 5),
        view1(b, lay, 6),
        view2(b, lay, 7),
        view1(b, lay, 8),
        view2(b, lay, 9),
        view1(b, lay, 10),
        view2(b, lay, 11),
        view1(b, lay, 12),
        view2(b, lay, 13),
        view2(b, lay, 14),
        view2(b, lay, 15),
        view3(b, lay, 16),
        view2(b, lay, 17),
        view2(b, lay, 18),
        view3(b, lay, 19),
        view1(b, lay, 20),
        view2(b, lay, 21),
        view1(b, lay, 22),
        view1(b, lay, 23),
        view1(b, lay, 24),
        view1(b, lay, 25),
        view1(b, lay, 26),
    )


# `WipData.kernel_consts`, two arenas: the rigid-body model's int64 arrays
# (`RbdModel.constants`), then iq_body, iv_body, the J_tf column pointers and rows, [planar];
# its float64 arrays, then damping, [com_scale]. `constants` takes them back in that order.


@njit(cache=True, inline="always")
def constants(ib, il, fb, fl):
    """(planar, iq_body, iv_body, col_ptr, rows, damping, com_scale), `RbdModel.arrays`."""
    k, kf = rbd_kernel.N_INT_CONSTANTS, rbd_kernel.N_FLOAT_CONSTANTS
    return (
        (
            view1(ib, il, k + 4)[0] != 0,
            view1(ib, il, k),
            view1(ib, il, k + 1),
            view1(ib, il, k + 2),
            view1(ib, il, k + 3),
            view1(fb, fl, kf),
            view1(fb, fl, kf + 1)[0],
        ),
        rbd_kernel.unpack(ib, il, fb, fl),
    )


@njit(cache=True, inline="always")
def rbd_work_views(b, lay, k):
    return (
        view3(b, lay, k),
        view2(b, lay, k + 1),
        view2(b, lay, k + 2),
        view2(b, lay, k + 3),
        view2(b, lay, k + 4),
        view1(b, lay, k + 5),
        view2(b, lay, k + 6),
        view3(b, lay, k + 7),
        view2(b, lay, k + 8),
        view1(b, lay, k + 9),
        view2(b, lay, k + 10),
    )


@njit(cache=True, inline="always")
def qp_inputs(b, lay):
    """What the low-level QP tick reads of WipData: (the task rows' kinematics, in
    `qp_kernel.task_rows`'s order; the dynamics of `build_qp`)."""
    (
        _,
        J_tf_body,
        _,
        q_body,
        qd_min,
        _,
        _,
        _,
        _,
        _,
        _,
        A,
        h,
        _,
        _,
        _,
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
    ) = data_views(b, lay)
    return (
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
        ),
        (A, h, q_body, qd_min),
    )
