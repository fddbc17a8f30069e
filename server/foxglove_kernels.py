"""Compiled parts of the recordings' hot path (server.foxglove_messages): numba.

The recorder's writer thread shares the GIL with the 1 kHz loop, whose own kernels keep it, so
every microsecond of the writer's Python is a microsecond the loop can wait. These kernels do
the per-sample arithmetic (bodies' poses in their parents' frames, joint values, quantization,
writing doubles into a message's bytes) in one call each instead of ~20 numpy calls. They keep
the GIL (no `nogil`): they take 1-3 µs, and releasing the GIL hands it to the waiting loop and
costs the writer a wait of up to a tick to get it back (measured: 5x the kernel's time).
Compiled on first use and cached (`cache=True`, like the controllers' kernels).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# keep 28 of the 52 mantissa bits (server.foxglove_messages.MANTISSA_BITS_DROPPED = 24)
MANTISSA_MASK = np.uint64(0xFFFFFFFFFF000000)


@njit(cache=True)
def relative_poses(xpos, xquat, xmat, parents, base, origin_z_m, planar, out):
    """out[b - 1] = (x, y, z, qw, qx, qy, qz) of body b >= 1 in its parent's frame (the world
    body is the identity: roots come out in world); with base >= 0 a last row, the heading
    frame in the world: origin on the base at height origin_z_m, yaw of the base's x axis
    (0 for a planar robot)."""
    n = xpos.shape[0]
    for b in range(1, n):
        p = parents[b]
        dx = xpos[b, 0] - xpos[p, 0]
        dy = xpos[b, 1] - xpos[p, 1]
        dz = xpos[b, 2] - xpos[p, 2]
        for i in range(3):  # R_pᵀ (x_b - x_p): column i of R_p
            out[b - 1, i] = xmat[p, i] * dx + xmat[p, 3 + i] * dy + xmat[p, 6 + i] * dz
        aw, ax, ay, az = xquat[p, 0], -xquat[p, 1], -xquat[p, 2], -xquat[p, 3]  # conj(q_p)
        bw, bx, by, bz = xquat[b, 0], xquat[b, 1], xquat[b, 2], xquat[b, 3]
        out[b - 1, 3] = aw * bw - ax * bx - ay * by - az * bz
        out[b - 1, 4] = aw * bx + ax * bw + ay * bz - az * by
        out[b - 1, 5] = aw * by - ax * bz + ay * bw + az * bx
        out[b - 1, 6] = aw * bz + ax * by - ay * bx + az * bw
    if base >= 0:
        w, x, y, z = xquat[base, 0], xquat[base, 1], xquat[base, 2], xquat[base, 3]
        yaw = 0.0 if planar else np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        out[n - 1, 0] = xpos[base, 0]
        out[n - 1, 1] = xpos[base, 1]
        out[n - 1, 2] = origin_z_m
        out[n - 1, 3] = np.cos(yaw / 2.0)
        out[n - 1, 4] = 0.0
        out[n - 1, 5] = 0.0
        out[n - 1, 6] = np.sin(yaw / 2.0)


@njit(cache=True)
def joint_values(flat, position_at, velocity_at, effort_map, tau_start, with_effort, out):
    """out[j] = (position, velocity[, effort]) of joint j from a state sample's flat buffer
    (qpos, qvel, tau); effort = effort_map @ tau."""
    for j in range(out.shape[0]):
        out[j, 0] = flat[position_at[j]]
        out[j, 1] = flat[velocity_at[j]]
        if with_effort:
            effort = 0.0
            for a in range(effort_map.shape[1]):
                effort += effort_map[j, a] * flat[tau_start + a]
            out[j, 2] = effort


@njit(cache=True)
def fill(template, slots, values, suffix, suffix_at):
    """Write values[i, k] (quantized, little-endian) at byte slots[i, k] of template, and the
    suffix bytes at suffix_at[i] of every element i."""
    bits = values.view(np.uint64)
    for i in range(slots.shape[0]):
        for k in range(slots.shape[1]):
            word = bits[i, k] & MANTISSA_MASK
            at = slots[i, k]
            for byte in range(8):
                template[at + byte] = (word >> np.uint64(8 * byte)) & np.uint64(0xFF)
        for byte in range(suffix.shape[0]):
            template[suffix_at[i] + byte] = suffix[byte]


@njit(cache=True)
def joint_values_batch(flats, position_at, velocity_at, effort_map, tau_start, with_effort, out):
    """joint_values of each row of flats (one sample each): out (samples, joints, 3)."""
    for i in range(flats.shape[0]):
        joint_values(flats[i], position_at, velocity_at, effort_map, tau_start, with_effort, out[i])


@njit(cache=True)
def fill_rows(template, slots, values, exact, out):
    """out[i] = template with values[i, k] written (little-endian) at byte slots[k]: quantized,
    unless exact[k] (sim time)."""
    bits = values.view(np.uint64)
    for i in range(values.shape[0]):
        out[i, :] = template
        for k in range(slots.shape[0]):
            word = bits[i, k] if exact[k] else bits[i, k] & MANTISSA_MASK
            at = slots[k]
            for byte in range(8):
                out[i, at + byte] = (word >> np.uint64(8 * byte)) & np.uint64(0xFF)
