"""Compiled rigid-body passes of the controller (paper eq 3's A_full, nle; III-B-2's CoM; eq 16's
frame terms), callable from other numba code.

The controller evaluated these with Pinocchio from Python (`controllers.dynamics.fill_dynamics`,
`_kinematics`, `controllers.tasks._FrameTask._frame_raw`); each binding call and the read-back of
its results costs microseconds of interpreter time. Here one compiled call does the whole pass,
on arrays extracted once from the `pin.Model` (`RbdModel.from_pin`) and preallocated scratch
(`RbdModel.workspace`). Pinocchio stays the oracle (tests/controllers/test_rbd_kernel.py).

    rbd = RbdModel.from_pin(pm, frame_ids, joint_ids)
    work = rbd.workspace()
    dynamics(rbd.arrays, work, q, v, M, nle)                       # crba (full) + nle
    kinematics(rbd.arrays, work, q, v, joint_pos, com, vcom, acom, Jcom, J_f, v_f, a_f, oMf)

Formulation. Every quantity is a *world* spatial vector taken at the world origin (linear part
first, Pinocchio's order): a dof's motion column S_d, a body's velocity v_i = v_λ + Σ S_d q̇_d,
its bias acceleration at q̈ = 0, a_i = a_λ + v_i × (Σ S_d q̇_d) (d/dt of a body-fixed column is
v_i × S_d), and its spatial inertia (m, h = m c, I_origin), which simply adds up over a subtree.
With one frame for all bodies the CRBA (M[e, d] = S_eᵀ Ic_i S_d for e on the support of d's
body i) and the RNEA (f_i = I_i (a_i - g) + v_i ×* I_i v_i, τ_d = S_dᵀ Σ_subtree f) need no
frame changes along the tree. The same model-independent quantities as Pinocchio's local-frame
passes, up to rounding.

Joints. Pinocchio joints are expanded into kernel *bodies*, each carrying one primitive joint:
a free flyer (q = p, quaternion xyzw; v = linear, angular in the local frame), a 1-dof revolute
or prismatic about/along a local axis, or a JointModelComposite of such 1-dof primitives, which
becomes a chain of massless bodies (its sub-joint placements) whose last one is the joint's
frame and carries its inertia. The composite's q-dependent motion subspace and bias (Ṡ q̇)
then come out of the chain itself. Anything else raises `ModelError`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numba import njit

from controllers.arena import view1, view2, view3
from controllers.errors import ModelError

FREE_FLYER, REVOLUTE, PRISMATIC = 0, 1, 2  # kernel body joint types
NO_BODY = -1  # the universe (a fixed frame)

_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}

# indices of `RbdModel.arrays` and of `RbdModel.workspace()` (documentation; the kernels unpack)
ARRAY_NAMES = (
    "parent",
    "jtype",
    "axis",
    "place_R",
    "place_p",
    "iq",
    "iv",
    "nv_body",
    "mass",
    "lever",
    "inertia_c",
    "gravity",
    "frame_body",
    "frame_R",
    "frame_p",
    "joint_body",
    "total_mass",
)
WORK_NAMES = ("oR", "op", "S", "vel", "acc", "m_sub", "h_sub", "Io_sub", "force", "F6", "R3")
# `RbdModel.constants`: which of the arrays go to the int64 arena, which to the float64 one
_INT_ARRAYS = (0, 1, 5, 6, 7, 12, 15)
_FLOAT_ARRAYS = (2, 3, 4, 8, 9, 10, 11, 13, 14)
_TOTAL_MASS = 16
N_INT_CONSTANTS, N_FLOAT_CONSTANTS = len(_INT_ARRAYS), len(_FLOAT_ARRAYS) + 1


@dataclass(frozen=True)
class _Body:
    """One kernel body while extracting: a primitive joint after a placement, in its parent."""

    parent: int
    jtype: int
    axis: tuple[float, float, float]
    placement: pin.SE3
    iq: int
    iv: int
    nv: int
    inertia: pin.Inertia


@dataclass(frozen=True)
class RbdModel:
    """The arrays the kernels need, extracted once from a `pin.Model`; never mutated.

    `frame_ids` pick the frames whose Jacobian / velocity / acceleration / placement
    `kinematics` writes (in that order); `joint_ids` the joints whose origins it writes.
    """

    nq: int
    nv: int
    n_frames: int
    n_joints_out: int
    n_bodies: int
    arrays: tuple = field(repr=False)

    @classmethod
    def from_pin(
        cls, pm: pin.Model, frame_ids: Sequence[int], joint_ids: Sequence[int]
    ) -> RbdModel:
        bodies, joint_body = _expand_joints(pm)
        frame_ids = [int(f) for f in frame_ids]
        joint_ids = [int(j) for j in joint_ids]
        bad_frames = [f for f in frame_ids if not 0 <= f < pm.nframes]
        bad_joints = [j for j in joint_ids if not 0 <= j < pm.njoints]
        if bad_frames or bad_joints:
            raise ModelError(
                "frame or joint id out of range",
                bad_frames=bad_frames,
                bad_joints=bad_joints,
                nframes=pm.nframes,
                njoints=pm.njoints,
            )
        arrays = _pack_bodies(bodies) + (
            np.array(pm.gravity.linear, dtype=float),
            *_pack_frames(pm, frame_ids, joint_body),
            np.array([joint_body[j] for j in joint_ids], dtype=np.int64),
            float(sum(b.inertia.mass for b in bodies)),
        )
        return cls(
            nq=pm.nq,
            nv=pm.nv,
            n_frames=len(frame_ids),
            n_joints_out=len(joint_ids),
            n_bodies=len(bodies),
            arrays=arrays,
        )

    def constants(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """`arrays` split for two arenas (controllers/arena.py): the int64 arrays, then the
        float64 ones with the total mass last (as a 1-vector); `unpack` takes them back."""
        a = self.arrays
        return (
            [a[i] for i in _INT_ARRAYS],
            [a[i] for i in _FLOAT_ARRAYS] + [np.array([a[_TOTAL_MASS]])],
        )

    def workspace(self) -> tuple:
        """Fresh scratch for one caller of the kernels (see WORK_NAMES)."""
        nb, nv = self.n_bodies, self.nv
        return (
            np.zeros((nb, 3, 3)),
            np.zeros((nb, 3)),
            np.zeros((nv, 6)),
            np.zeros((nb, 6)),
            np.zeros((nb, 6)),
            np.zeros(nb),
            np.zeros((nb, 3)),
            np.zeros((nb, 3, 3)),
            np.zeros((nb, 6)),
            np.zeros(6),
            np.zeros((3, 3)),
        )


# --- extraction from pin.Model --------------------------------------------------------------
def _expand_joints(pm: pin.Model) -> tuple[list[_Body], list[int]]:
    """Kernel bodies in Pinocchio's order (parents first) and each joint id's body
    (NO_BODY for the universe)."""
    bodies: list[_Body] = []
    joint_body = [NO_BODY]
    for j in range(1, pm.njoints):
        joint = pm.joints[j]
        parent = joint_body[pm.parents[j]]
        placement, inertia = pm.jointPlacements[j], pm.inertias[j]
        if joint.shortname() == "JointModelComposite":
            bodies.extend(_composite_bodies(pm, j, parent, len(bodies)))
            # the last body is the joint's frame: it carries the inertia
            bodies[-1] = _Body(**{**bodies[-1].__dict__, "inertia": inertia})
            # the composite's own placement precedes its first sub-joint's
            first = len(bodies) - pm.joints[j].extract().njoints
            bodies[first] = _Body(
                **{**bodies[first].__dict__, "placement": placement * bodies[first].placement}
            )
        else:
            jtype, axis = _primitive(joint, pm.names[j])
            bodies.append(
                _Body(parent, jtype, axis, placement, joint.idx_q, joint.idx_v, joint.nv, inertia)
            )
        joint_body.append(len(bodies) - 1)
    return bodies, joint_body


def _composite_bodies(pm: pin.Model, j: int, parent: int, first: int) -> list[_Body]:
    """A composite's sub-joints as a chain of massless bodies (P_0 M_0(q_0) P_1 M_1(q_1) ...)."""
    comp = pm.joints[j].extract()
    out: list[_Body] = []
    iq, iv = pm.joints[j].idx_q, pm.joints[j].idx_v
    for k in range(comp.njoints):
        sub = comp.joints[k]
        jtype, axis = _primitive(sub, f"{pm.names[j]}[{k}]")
        if jtype == FREE_FLYER:
            raise ModelError(
                "free flyer inside a composite joint is not supported",
                joint=pm.names[j],
                sub_joint=k,
            )
        out.append(
            _Body(
                parent if k == 0 else first + k - 1,
                jtype,
                axis,
                pin.SE3(comp.jointPlacements[k]),
                iq,
                iv,
                1,
                pin.Inertia.Zero(),
            )
        )
        iq, iv = iq + sub.nq, iv + sub.nv
    return out


def _primitive(joint, name: str) -> tuple[int, tuple[float, float, float]]:
    """(type, local axis) of a free flyer or a 1-dof revolute / prismatic joint."""
    short = joint.shortname()
    if short == "JointModelFreeFlyer":
        return FREE_FLYER, (0.0, 0.0, 0.0)
    for prefix, jtype in (("JointModelR", REVOLUTE), ("JointModelP", PRISMATIC)):
        if short in (prefix + "X", prefix + "Y", prefix + "Z"):
            return jtype, _AXES[short[-1]]
    if short in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
        axis = np.asarray(joint.extract().axis, dtype=float)
        jtype = REVOLUTE if short.startswith("JointModelRevolute") else PRISMATIC
        return jtype, (float(axis[0]), float(axis[1]), float(axis[2]))
    raise ModelError("unsupported joint type", joint=name, type=short)


def _pack_bodies(bodies: list[_Body]) -> tuple:
    ints = lambda xs: np.array(xs, dtype=np.int64)  # noqa: E731
    return (
        ints([b.parent for b in bodies]),
        ints([b.jtype for b in bodies]),
        np.array([b.axis for b in bodies], dtype=float).reshape(-1, 3),
        np.array([b.placement.rotation for b in bodies], dtype=float).reshape(-1, 3, 3),
        np.array([b.placement.translation for b in bodies], dtype=float).reshape(-1, 3),
        ints([b.iq for b in bodies]),
        ints([b.iv for b in bodies]),
        ints([b.nv for b in bodies]),
        np.array([b.inertia.mass for b in bodies], dtype=float),
        np.array([b.inertia.lever for b in bodies], dtype=float).reshape(-1, 3),
        np.array([b.inertia.inertia for b in bodies], dtype=float).reshape(-1, 3, 3),
    )


def _pack_frames(pm: pin.Model, frame_ids: list[int], joint_body: list[int]) -> tuple:
    frames = [pm.frames[f] for f in frame_ids]
    return (
        np.array([joint_body[fr.parentJoint] for fr in frames], dtype=np.int64),
        np.array([fr.placement.rotation for fr in frames], dtype=float).reshape(-1, 3, 3),
        np.array([fr.placement.translation for fr in frames], dtype=float).reshape(-1, 3),
    )


@njit(cache=True, inline="always")
def unpack(ib, il, fb, fl):
    """`RbdModel.arrays` from the arenas of `RbdModel.constants` (views, no copy)."""
    return (
        view1(ib, il, 0),
        view1(ib, il, 1),
        view2(fb, fl, 0),
        view3(fb, fl, 1),
        view2(fb, fl, 2),
        view1(ib, il, 2),
        view1(ib, il, 3),
        view1(ib, il, 4),
        view1(fb, fl, 3),
        view2(fb, fl, 4),
        view3(fb, fl, 5),
        view1(fb, fl, 6),
        view1(ib, il, 5),
        view3(fb, fl, 7),
        view2(fb, fl, 8),
        view1(ib, il, 6),
        view1(fb, fl, 9)[0],
    )


# --- compiled passes ---------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _joint_transform(jtype, axis, q, iq, Rj, pj):
    """The primitive joint's own transform M_J(q) into Rj (3 × 3), pj (pj[:3])."""
    if jtype == FREE_FLYER:
        x, y, z, w = q[iq + 3], q[iq + 4], q[iq + 5], q[iq + 6]  # xyzw, unit (as Pinocchio)
        Rj[0, 0] = 1.0 - 2.0 * (y * y + z * z)
        Rj[0, 1] = 2.0 * (x * y - z * w)
        Rj[0, 2] = 2.0 * (x * z + y * w)
        Rj[1, 0] = 2.0 * (x * y + z * w)
        Rj[1, 1] = 1.0 - 2.0 * (x * x + z * z)
        Rj[1, 2] = 2.0 * (y * z - x * w)
        Rj[2, 0] = 2.0 * (x * z - y * w)
        Rj[2, 1] = 2.0 * (y * z + x * w)
        Rj[2, 2] = 1.0 - 2.0 * (x * x + y * y)
        pj[0], pj[1], pj[2] = q[iq], q[iq + 1], q[iq + 2]
        return
    if jtype == PRISMATIC:
        for r in range(3):
            for c in range(3):
                Rj[r, c] = 1.0 if r == c else 0.0
            pj[r] = axis[r] * q[iq]
        return
    # revolute (Rodrigues): R = cos I + sin [a]x + (1 - cos) a aᵀ, origin fixed
    c, s = np.cos(q[iq]), np.sin(q[iq])
    ax, ay, az = axis[0], axis[1], axis[2]
    t = 1.0 - c
    Rj[0, 0], Rj[0, 1], Rj[0, 2] = c + t * ax * ax, t * ax * ay - s * az, t * ax * az + s * ay
    Rj[1, 0], Rj[1, 1], Rj[1, 2] = t * ax * ay + s * az, c + t * ay * ay, t * ay * az - s * ax
    Rj[2, 0], Rj[2, 1], Rj[2, 2] = t * ax * az - s * ay, t * ay * az + s * ax, c + t * az * az
    pj[0] = pj[1] = pj[2] = 0.0


@njit(cache=True, error_model="numpy")
def _placements(arrays, work, q):
    """oR, op of every body: oM_i = oM_λ · placement_i · M_J(q) (parents come first)."""
    parent, jtype, axis, place_R, place_p, iq = arrays[:6]
    oR, op, pj, Rj = work[0], work[1], work[9], work[10]
    for i in range(parent.shape[0]):
        _joint_transform(jtype[i], axis[i], q, iq[i], Rj, pj)
        lam = parent[i]
        for r in range(3):  # local: R_i = Rp Rj, p_i = pp + Rp pj
            for c in range(3):
                oR[i, r, c] = (
                    place_R[i, r, 0] * Rj[0, c]
                    + place_R[i, r, 1] * Rj[1, c]
                    + place_R[i, r, 2] * Rj[2, c]
                )
            op[i, r] = (
                place_p[i, r]
                + place_R[i, r, 0] * pj[0]
                + place_R[i, r, 1] * pj[1]
                + place_R[i, r, 2] * pj[2]
            )
        if lam == NO_BODY:
            continue
        for c in range(3):  # world: oR_i = oR_λ R_i (column by column, in place)
            x0, x1, x2 = oR[i, 0, c], oR[i, 1, c], oR[i, 2, c]
            for r in range(3):
                oR[i, r, c] = oR[lam, r, 0] * x0 + oR[lam, r, 1] * x1 + oR[lam, r, 2] * x2
        x0, x1, x2 = op[i, 0], op[i, 1], op[i, 2]  # op_i = op_λ + oR_λ p_i
        for r in range(3):
            op[i, r] = op[lam, r] + oR[lam, r, 0] * x0 + oR[lam, r, 1] * x1 + oR[lam, r, 2] * x2


@njit(cache=True, error_model="numpy")
def _set_column(S, d, lin0, lin1, lin2, ang0, ang1, ang2):
    S[d, 0], S[d, 1], S[d, 2], S[d, 3], S[d, 4], S[d, 5] = lin0, lin1, lin2, ang0, ang1, ang2


@njit(cache=True, error_model="numpy")
def _columns(arrays, work):
    """World motion columns S_d (at the world origin) of every dof, from oR, op."""
    jtype, axis, iv = arrays[1], arrays[2], arrays[6]
    oR, op, S = work[0], work[1], work[2]
    for i in range(jtype.shape[0]):
        d = iv[i]
        px, py, pz = op[i, 0], op[i, 1], op[i, 2]
        if jtype[i] == FREE_FLYER:  # S = I6 in the local frame: linear dofs, then angular
            for k in range(3):
                _set_column(S, d + k, oR[i, 0, k], oR[i, 1, k], oR[i, 2, k], 0.0, 0.0, 0.0)
            for k in range(3):
                wx, wy, wz = oR[i, 0, k], oR[i, 1, k], oR[i, 2, k]
                _set_column(
                    S,
                    d + 3 + k,
                    py * wz - pz * wy,
                    pz * wx - px * wz,
                    px * wy - py * wx,
                    wx,
                    wy,
                    wz,
                )
            continue
        ax, ay, az = axis[i, 0], axis[i, 1], axis[i, 2]
        wx = oR[i, 0, 0] * ax + oR[i, 0, 1] * ay + oR[i, 0, 2] * az
        wy = oR[i, 1, 0] * ax + oR[i, 1, 1] * ay + oR[i, 1, 2] * az
        wz = oR[i, 2, 0] * ax + oR[i, 2, 1] * ay + oR[i, 2, 2] * az
        if jtype[i] == PRISMATIC:
            _set_column(S, d, wx, wy, wz, 0.0, 0.0, 0.0)
        else:  # revolute about the axis through the body origin: linear part op × ω
            _set_column(S, d, py * wz - pz * wy, pz * wx - px * wz, px * wy - py * wx, wx, wy, wz)


@njit(cache=True, error_model="numpy")
def _motion(arrays, work, v):
    """Body velocities v_i = v_λ + v_J and bias accelerations a_i = a_λ + v_i × v_J (q̈ = 0,
    no gravity), v_J = Σ S_d q̇_d; world spatial vectors at the origin."""
    parent, iv, nv_body = arrays[0], arrays[6], arrays[7]
    S, vel, acc, vj = work[2], work[3], work[4], work[9]
    for i in range(parent.shape[0]):
        for k in range(6):
            vj[k] = 0.0
        for d in range(iv[i], iv[i] + nv_body[i]):
            for k in range(6):
                vj[k] += S[d, k] * v[d]
        lam = parent[i]
        for k in range(6):
            vel[i, k] = vj[k] + (vel[lam, k] if lam != NO_BODY else 0.0)
            acc[i, k] = acc[lam, k] if lam != NO_BODY else 0.0
        # a += v_i × v_J, motion cross (lin first): (ω × m_l + v_l × m_ω, ω × m_ω)
        vl0, vl1, vl2, w0, w1, w2 = vel[i, 0], vel[i, 1], vel[i, 2], vel[i, 3], vel[i, 4], vel[i, 5]
        acc[i, 0] += w1 * vj[2] - w2 * vj[1] + vl1 * vj[5] - vl2 * vj[4]
        acc[i, 1] += w2 * vj[0] - w0 * vj[2] + vl2 * vj[3] - vl0 * vj[5]
        acc[i, 2] += w0 * vj[1] - w1 * vj[0] + vl0 * vj[4] - vl1 * vj[3]
        acc[i, 3] += w1 * vj[5] - w2 * vj[4]
        acc[i, 4] += w2 * vj[3] - w0 * vj[5]
        acc[i, 5] += w0 * vj[4] - w1 * vj[3]


@njit(cache=True, error_model="numpy")
def _forward(arrays, work, q, v):
    _placements(arrays, work, q)
    _columns(arrays, work)
    _motion(arrays, work, v)


@njit(cache=True, error_model="numpy")
def _world_inertias(arrays, work):
    """Each body's own spatial inertia at the world origin into (m_sub, h_sub, Io_sub):
    h = m c, I_origin = oR I_c oRᵀ + m (|c|² I - c cᵀ), c the world CoM."""
    mass, lever, inertia_c = arrays[8], arrays[9], arrays[10]
    oR, op, m_sub, h_sub, Io_sub, RI = work[0], work[1], work[5], work[6], work[7], work[10]
    for i in range(mass.shape[0]):
        m = mass[i]
        c0 = (
            op[i, 0]
            + oR[i, 0, 0] * lever[i, 0]
            + oR[i, 0, 1] * lever[i, 1]
            + oR[i, 0, 2] * lever[i, 2]
        )
        c1 = (
            op[i, 1]
            + oR[i, 1, 0] * lever[i, 0]
            + oR[i, 1, 1] * lever[i, 1]
            + oR[i, 1, 2] * lever[i, 2]
        )
        c2 = (
            op[i, 2]
            + oR[i, 2, 0] * lever[i, 0]
            + oR[i, 2, 1] * lever[i, 1]
            + oR[i, 2, 2] * lever[i, 2]
        )
        m_sub[i] = m
        h_sub[i, 0], h_sub[i, 1], h_sub[i, 2] = m * c0, m * c1, m * c2
        for r in range(3):  # RI = oR I_c
            for c in range(3):
                RI[r, c] = (
                    oR[i, r, 0] * inertia_c[i, 0, c]
                    + oR[i, r, 1] * inertia_c[i, 1, c]
                    + oR[i, r, 2] * inertia_c[i, 2, c]
                )
        cc = c0 * c0 + c1 * c1 + c2 * c2
        for r in range(3):
            cr = c0 if r == 0 else (c1 if r == 1 else c2)
            for c in range(3):
                cc_ = c0 if c == 0 else (c1 if c == 1 else c2)
                Io_sub[i, r, c] = (
                    RI[r, 0] * oR[i, c, 0]
                    + RI[r, 1] * oR[i, c, 1]
                    + RI[r, 2] * oR[i, c, 2]
                    + m * ((cc if r == c else 0.0) - cr * cc_)
                )


@njit(cache=True, error_model="numpy")
def _inertia_times(m_sub, h_sub, Io_sub, i, ml0, ml1, ml2, mw0, mw1, mw2, out, k):
    """out[k, :] = I_i m for a motion m (lin, ang): (m m_l - h × m_ω, h × m_l + I_o m_ω)."""
    m, h0, h1, h2 = m_sub[i], h_sub[i, 0], h_sub[i, 1], h_sub[i, 2]
    out[k, 0] = m * ml0 - (h1 * mw2 - h2 * mw1)
    out[k, 1] = m * ml1 - (h2 * mw0 - h0 * mw2)
    out[k, 2] = m * ml2 - (h0 * mw1 - h1 * mw0)
    for r in range(3):
        out[k, 3 + r] = Io_sub[i, r, 0] * mw0 + Io_sub[i, r, 1] * mw1 + Io_sub[i, r, 2] * mw2
    out[k, 3] += h1 * ml2 - h2 * ml1
    out[k, 4] += h2 * ml0 - h0 * ml2
    out[k, 5] += h0 * ml1 - h1 * ml0


@njit(cache=True, error_model="numpy")
def _body_forces(arrays, work):
    """RNEA's forward forces f_i = I_i (a_i - g) + v_i ×* (I_i v_i) (own inertia)."""
    gravity = arrays[11]
    vel, acc, m_sub, h_sub, Io_sub, force, Iv = (
        work[3],
        work[4],
        work[5],
        work[6],
        work[7],
        work[8],
        work[9],
    )
    Iv2 = Iv.reshape((1, 6))
    for i in range(vel.shape[0]):
        _inertia_times(
            m_sub,
            h_sub,
            Io_sub,
            i,
            acc[i, 0] - gravity[0],
            acc[i, 1] - gravity[1],
            acc[i, 2] - gravity[2],
            acc[i, 3],
            acc[i, 4],
            acc[i, 5],
            force,
            i,
        )
        _inertia_times(
            m_sub,
            h_sub,
            Io_sub,
            i,
            vel[i, 0],
            vel[i, 1],
            vel[i, 2],
            vel[i, 3],
            vel[i, 4],
            vel[i, 5],
            Iv2,
            0,
        )
        # force cross (lin first): v ×* f = (ω × f_l, v_l × f_l + ω × n)
        vl0, vl1, vl2, w0, w1, w2 = vel[i, 0], vel[i, 1], vel[i, 2], vel[i, 3], vel[i, 4], vel[i, 5]
        f0, f1, f2, n0, n1, n2 = Iv[0], Iv[1], Iv[2], Iv[3], Iv[4], Iv[5]
        force[i, 0] += w1 * f2 - w2 * f1
        force[i, 1] += w2 * f0 - w0 * f2
        force[i, 2] += w0 * f1 - w1 * f0
        force[i, 3] += vl1 * f2 - vl2 * f1 + w1 * n2 - w2 * n1
        force[i, 4] += vl2 * f0 - vl0 * f2 + w2 * n0 - w0 * n2
        force[i, 5] += vl0 * f1 - vl1 * f0 + w0 * n1 - w1 * n0


@njit(cache=True, error_model="numpy")
def _dot6(S, d, F, k):
    return (
        S[d, 0] * F[k, 0]
        + S[d, 1] * F[k, 1]
        + S[d, 2] * F[k, 2]
        + S[d, 3] * F[k, 3]
        + S[d, 4] * F[k, 4]
        + S[d, 5] * F[k, 5]
    )


@njit(cache=True, error_model="numpy")
def _backward(arrays, work, M_out, nle_out):
    """Leaves to root: τ_d = S_dᵀ f_i and CRBA M[e, d] = S_eᵀ (Ic_i S_d) along the support,
    then Ic_i and f_i are added to the parent's (subtrees complete when a body is reached)."""
    parent, iv, nv_body = arrays[0], arrays[6], arrays[7]
    S, m_sub, h_sub, Io_sub, force, F = work[2], work[5], work[6], work[7], work[8], work[9]
    F2 = F.reshape((1, 6))
    for i in range(parent.shape[0] - 1, -1, -1):
        for d in range(iv[i], iv[i] + nv_body[i]):
            nle_out[d] = _dot6(S, d, force, i)
            _inertia_times(
                m_sub, h_sub, Io_sub, i, S[d, 0], S[d, 1], S[d, 2], S[d, 3], S[d, 4], S[d, 5], F2, 0
            )
            j = i
            while j != NO_BODY:
                for e in range(iv[j], iv[j] + nv_body[j]):
                    val = _dot6(S, e, F2, 0)
                    M_out[e, d] = val
                    M_out[d, e] = val
                j = parent[j]
        lam = parent[i]
        if lam == NO_BODY:
            continue
        m_sub[lam] += m_sub[i]
        for r in range(3):
            h_sub[lam, r] += h_sub[i, r]
            for c in range(3):
                Io_sub[lam, r, c] += Io_sub[i, r, c]
        for k in range(6):
            force[lam, k] += force[i, k]


@njit(cache=True, error_model="numpy")
def dynamics(arrays, work, q, v, M_out, nle_out):
    """M(q) (full symmetric, == pin.crba mirrored) and nle(q, v) = C(q, v) v + g(q) (== pin.nle:
    RNEA at q̈ = 0 with the model's gravity): eq 3's A_full and the bias that h projects
    (h = J_tfᵀ (A_full J̇_tf q̇ + nle + D v), eq 3 and 6)."""
    _forward(arrays, work, q, v)
    _world_inertias(arrays, work)
    _body_forces(arrays, work)
    for r in range(M_out.shape[0]):
        for c in range(M_out.shape[1]):
            M_out[r, c] = 0.0  # dofs on different branches stay zero
    _backward(arrays, work, M_out, nle_out)


@njit(cache=True, error_model="numpy")
def _center_of_mass(arrays, work, com_out, vcom_out, acom_out, Jcom_out):
    """CoM c = Σ m c_i / m_tot, its velocity and its acceleration at q̈ = 0 (J_com q̇ and
    J̇_com q̇, III-B-2), and J_com columns (m_sub S_l + S_ω × h_sub) / m_tot."""
    parent, iv, nv_body, mass, lever, total = (
        arrays[0],
        arrays[6],
        arrays[7],
        arrays[8],
        arrays[9],
        arrays[16],
    )
    oR, op, S, vel, acc, m_sub, h_sub = (
        work[0],
        work[1],
        work[2],
        work[3],
        work[4],
        work[5],
        work[6],
    )
    for k in range(3):
        com_out[k] = vcom_out[k] = acom_out[k] = 0.0
    for i in range(parent.shape[0]):
        m = mass[i]
        m_sub[i] = m
        for r in range(3):
            h_sub[i, r] = m * (
                op[i, r]
                + oR[i, r, 0] * lever[i, 0]
                + oR[i, r, 1] * lever[i, 1]
                + oR[i, r, 2] * lever[i, 2]
            )
        h0, h1, h2 = h_sub[i, 0], h_sub[i, 1], h_sub[i, 2]
        w0, w1, w2 = vel[i, 3], vel[i, 4], vel[i, 5]
        # m v_c = m v_o + ω × h; m a_c = m a_o + α × h + ω × (m v_c)
        mv0 = m * vel[i, 0] + w1 * h2 - w2 * h1
        mv1 = m * vel[i, 1] + w2 * h0 - w0 * h2
        mv2 = m * vel[i, 2] + w0 * h1 - w1 * h0
        com_out[0] += h0
        com_out[1] += h1
        com_out[2] += h2
        vcom_out[0] += mv0
        vcom_out[1] += mv1
        vcom_out[2] += mv2
        acom_out[0] += m * acc[i, 0] + acc[i, 4] * h2 - acc[i, 5] * h1 + w1 * mv2 - w2 * mv1
        acom_out[1] += m * acc[i, 1] + acc[i, 5] * h0 - acc[i, 3] * h2 + w2 * mv0 - w0 * mv2
        acom_out[2] += m * acc[i, 2] + acc[i, 3] * h1 - acc[i, 4] * h0 + w0 * mv1 - w1 * mv0
    for k in range(3):
        com_out[k] /= total
        vcom_out[k] /= total
        acom_out[k] /= total
    for i in range(parent.shape[0] - 1, -1, -1):
        for d in range(iv[i], iv[i] + nv_body[i]):
            h0, h1, h2 = h_sub[i, 0], h_sub[i, 1], h_sub[i, 2]
            Jcom_out[0, d] = (m_sub[i] * S[d, 0] + S[d, 4] * h2 - S[d, 5] * h1) / total
            Jcom_out[1, d] = (m_sub[i] * S[d, 1] + S[d, 5] * h0 - S[d, 3] * h2) / total
            Jcom_out[2, d] = (m_sub[i] * S[d, 2] + S[d, 3] * h1 - S[d, 4] * h0) / total
        lam = parent[i]
        if lam != NO_BODY:
            m_sub[lam] += m_sub[i]
            for r in range(3):
                h_sub[lam, r] += h_sub[i, r]


@njit(cache=True, error_model="numpy")
def _frames(arrays, work, J_frames_out, v_frames_out, a_frames_out, oMf_out):
    """Per frame, LOCAL_WORLD_ALIGNED (origin at the frame, world axes): J (support columns
    S_l + S_ω × p, zero elsewhere), spatial velocity, classical acceleration at q̈ = 0
    (a_l + α × p + ω × v_p, eq 16's J̇ q̇) and oMf = oM_body · placement."""
    parent, iv, nv_body, frame_body, frame_R, frame_p = (
        arrays[0],
        arrays[6],
        arrays[7],
        arrays[12],
        arrays[13],
        arrays[14],
    )
    oR, op, S, vel, acc = work[0], work[1], work[2], work[3], work[4]
    for f in range(frame_body.shape[0]):
        b = frame_body[f]
        T = oMf_out[f]
        for r in range(3):
            for c in range(3):
                T[r, c] = (
                    frame_R[f, r, c]
                    if b == NO_BODY
                    else (
                        oR[b, r, 0] * frame_R[f, 0, c]
                        + oR[b, r, 1] * frame_R[f, 1, c]
                        + oR[b, r, 2] * frame_R[f, 2, c]
                    )
                )
            T[r, 3] = (
                frame_p[f, r]
                if b == NO_BODY
                else (
                    op[b, r]
                    + oR[b, r, 0] * frame_p[f, 0]
                    + oR[b, r, 1] * frame_p[f, 1]
                    + oR[b, r, 2] * frame_p[f, 2]
                )
            )
        T[3, 0] = T[3, 1] = T[3, 2] = 0.0
        T[3, 3] = 1.0
        J = J_frames_out[f]
        for r in range(6):
            v_frames_out[f, r] = a_frames_out[f, r] = 0.0
            for c in range(J.shape[1]):
                J[r, c] = 0.0
        if b == NO_BODY:
            continue
        px, py, pz = T[0, 3], T[1, 3], T[2, 3]
        j = b
        while j != NO_BODY:
            for d in range(iv[j], iv[j] + nv_body[j]):
                J[0, d] = S[d, 0] + S[d, 4] * pz - S[d, 5] * py
                J[1, d] = S[d, 1] + S[d, 5] * px - S[d, 3] * pz
                J[2, d] = S[d, 2] + S[d, 3] * py - S[d, 4] * px
                J[3, d], J[4, d], J[5, d] = S[d, 3], S[d, 4], S[d, 5]
            j = parent[j]
        w0, w1, w2 = vel[b, 3], vel[b, 4], vel[b, 5]
        vp0 = vel[b, 0] + w1 * pz - w2 * py
        vp1 = vel[b, 1] + w2 * px - w0 * pz
        vp2 = vel[b, 2] + w0 * py - w1 * px
        v_frames_out[f, 0], v_frames_out[f, 1], v_frames_out[f, 2] = vp0, vp1, vp2
        v_frames_out[f, 3], v_frames_out[f, 4], v_frames_out[f, 5] = w0, w1, w2
        a_frames_out[f, 0] = acc[b, 0] + acc[b, 4] * pz - acc[b, 5] * py + w1 * vp2 - w2 * vp1
        a_frames_out[f, 1] = acc[b, 1] + acc[b, 5] * px - acc[b, 3] * pz + w2 * vp0 - w0 * vp2
        a_frames_out[f, 2] = acc[b, 2] + acc[b, 3] * py - acc[b, 4] * px + w0 * vp1 - w1 * vp0
        a_frames_out[f, 3], a_frames_out[f, 4], a_frames_out[f, 5] = acc[b, 3], acc[b, 4], acc[b, 5]


@njit(cache=True, error_model="numpy")
def kinematics(
    arrays,
    work,
    q,
    v,
    joint_pos_out,
    com_out,
    vcom_out,
    acom_out,
    Jcom_out,
    J_frames_out,
    v_frames_out,
    a_frames_out,
    oMf_out,
):
    """The kinematics pass at (q, v, q̈ = 0) of `controllers.dynamics._kinematics` and the
    tasks' frame terms: joint origins (oMi translations of `joint_ids`), CoM, its velocity,
    drift and Jacobian (III-B-2), and per frame of `frame_ids` J, v, classical a (LWA, linear
    then angular) and oMf (eq 16's r_ee, φ_ee rows)."""
    _placements(arrays, work, q)
    _columns(arrays, work)
    kinematics_same_q(
        arrays,
        work,
        v,
        joint_pos_out,
        com_out,
        vcom_out,
        acom_out,
        Jcom_out,
        J_frames_out,
        v_frames_out,
        a_frames_out,
        oMf_out,
    )


@njit(cache=True, error_model="numpy")
def kinematics_same_q(
    arrays,
    work,
    v,
    joint_pos_out,
    com_out,
    vcom_out,
    acom_out,
    Jcom_out,
    J_frames_out,
    v_frames_out,
    a_frames_out,
    oMf_out,
):
    """`kinematics` right after `dynamics` (or `kinematics`) at the same q, at another v: the
    body placements and motion columns depend on q only, so they are reused from `work`."""
    _motion(arrays, work, v)
    joint_body, op = arrays[15], work[1]
    for k in range(joint_body.shape[0]):
        b = joint_body[k]
        for r in range(3):
            joint_pos_out[k, r] = 0.0 if b == NO_BODY else op[b, r]
    _center_of_mass(arrays, work, com_out, vcom_out, acom_out, Jcom_out)
    _frames(arrays, work, J_frames_out, v_frames_out, a_frames_out, oMf_out)
