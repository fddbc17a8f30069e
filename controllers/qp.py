"""The low-level weighted-task QP (paper III-A-2, eq 8 and 16) on the isolated manipulator
dynamics (eq 7), solved with PIQP.

Decision variables X = q̈ (body: q1..qn). Cost ½‖P X - b‖² with P, b stacked from the tasks
scaled by their weights (eq 8), plus a tiny Tikhonov term so the Hessian is always definite.
Torques are linear in q̈ through eq 7, Γ = 𝒜 q̈ + p (Γ = [τ1, τ2..τn]); wheel torques follow
from (τ0, τ1) by eq 5. So torque limits are linear inequalities on q̈ and joint position limits
become acceleration bounds. Building the problem (`build`) is separate from solving it.

Two code paths with the same answers: the compiled one (default; `controllers.qp_kernel` on
preallocated buffers, tasks writing their rows in place) and the readable numpy one
(`WeightedTaskQp(..., reference=True)`), kept as the oracle of the tests: the torques agree to
~1e-12 relative (only the summation order inside matrix products differs).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import piqp

from controllers import qp_kernel
from controllers.arena import Arena
from controllers.dynamics import WipData, WipModel, isolated_manipulator
from controllers.errors import all_finite
from controllers.interface import TaskParams
from controllers.tasks import Task, TaskRows

TIKHONOV = 1e-6
LIMIT_LOOKAHEAD_S = 0.1  # joint limits: stop within this horizon (acceleration bounds)
ACTIVE_TOL = 1e-3  # a torque within 0.1 % of its limit counts as active
ACC_BOUND_BIG = 1e4  # |q̈| box of unlimited joints (and of q1)
# Balance before yaw (`qp_kernel.yaw_cap`): the share of the wheel limit that τ0 always leaves
# to τ1 beyond the previous tick's |τ1|/2, so a saturating τ1 claims the whole limit in ~10 ticks.
YAW_YIELD_RESERVE = 0.1
_INACTIVE = (0.0, 0.0, 0.0, 0.0)  # a disabled task's gains row
# PIQP's settings for the low-level QP (bench/qp_bench.py measures them on recorded problems).
# One Ruiz pass, computed at setup and reused by every `update`: the problems of consecutive
# ticks have one structure and nearly one scaling, and PIQP's default (10 passes redone per
# update) costs ~10 µs and two more iterations here, without a more accurate optimum.
# tau 0.995 is IPOPT's fraction-to-boundary (PIQP's default is 0.99): one iteration fewer.
# On QPs recorded from Krang and wip7 runs the optima stay within 8.4e-9 / 2.7e-7 of a 1e-12
# solve, as close as with PIQP's defaults (1.7e-8 / 1.3e-7; docs/performance.md).
PIQP_SETTINGS = {
    "eps_abs": 1e-8,
    "eps_rel": 1e-9,
    "preconditioner_iter": 1,
    "preconditioner_reuse_on_update": True,
    "tau": 0.995,
}


class TaskStack:
    """The stacked task rows of one task list (compiled path): J (m × n) and the kernel's
    `terms` (drift, error, velocity, feedforward, b), one view per task (`TaskRows`).
    Its layout is fixed by the tasks and their dims; rows of a task are written only by it."""

    def __init__(self, tasks: list[tuple[Task, TaskParams]], n: int):
        self.tasks = [task for task, _ in tasks]  # (a task's dim is fixed at its construction)
        self.names = [task.name for task, _ in tasks]
        dims = [int(task.dim) for task, _ in tasks]
        offsets = np.concatenate([[0], np.cumsum(dims)]).astype(np.int64)
        m, k = int(offsets[-1]), len(tasks)
        meta = np.zeros((k, 2), dtype=np.int64)  # row offset, dim
        meta[:, 0], meta[:, 1] = offsets[:-1], dims
        # the fused tick's task table in two arenas (`qp_kernel.low_level_tick` reads them):
        # each task's compiled kind, frame slot and rows; the rows, norms and gains
        ints = Arena(
            [
                np.array([int(task.kind) for task, _ in tasks]),
                np.array([int(getattr(task, "slot", -1)) for task, _ in tasks]),
                meta,
            ],
            np.int64,
        )
        floats = Arena([*qp_kernel.empty_rows(m, n), np.zeros((2, k)), np.zeros(4 * k)])
        self.kinds, self.slots, self.meta = ints.views
        self.J, self.terms, self.norms, self.gains = floats.views
        self.table = (ints.buffer, ints.layout, floats.buffer, floats.layout)
        self.active = [False] * k
        self.prepared: list = []  # the (task, params) pairs the gains are of (`set_params`)
        self.params: tuple = ()  # their params alone, in task order
        self._active_now: tuple[list[str], list[int]] = ([], [])
        self.python_active: list[int] = []  # the active tasks that write their rows in Python
        self.error_norms, self.residual_norms = self.norms  # per task (one copy: `norms`)
        self.python_rows = [task.kind == qp_kernel.TASK_PYTHON for task, _ in tasks]
        # each task's targets, flat: its setters write them in place, so the tuple holds
        self.targets = tuple([task.target_vector for task, _ in tasks])
        t = self.terms
        self.rows = [
            TaskRows(
                self.J[o : o + d],
                t[qp_kernel.DRIFT, o : o + d],
                t[qp_kernel.ERROR, o : o + d],
                t[qp_kernel.VELOCITY, o : o + d],
                t[qp_kernel.FEEDFORWARD, o : o + d],
            )
            for o, d in zip(offsets[:-1].tolist(), dims, strict=True)
        ]

    def active_names(self) -> tuple[list[str], list[int]]:
        """The active tasks' names and indices."""
        return self._active_now

    def set_params(self, tasks: list[tuple[Task, TaskParams]]) -> None:
        """The gains and active tasks of these params (`prepared` until they change)."""
        gains: list[float] = []  # per task: active, w², kp, kv (written into the arena below)
        for i, (_, params) in enumerate(tasks):
            w = params.weight
            on = self.active[i] = params.enabled and w > 0.0
            gains += (1.0, w * w, params.kp, params.kv) if on else _INACTIVE  # (w*w == w**2)
        self.gains[:] = gains
        index = [i for i, on in enumerate(self.active) if on]
        self._active_now = ([self.names[i] for i in index], index)
        self.python_active = [i for i in index if self.python_rows[i]]
        self.prepared = list(tasks)
        self.params = tuple([params for _, params in tasks])

    def matches(self, tasks: list[tuple[Task, TaskParams]]) -> bool:
        return self.tasks == [task for task, _ in tasks]  # (list == tries `is` first)


@dataclass
class QpProblem:
    """One tick's QP. Built by the compiled path, its arrays are the QP's buffers: valid until
    the next `build` (copy them to keep them)."""

    H: np.ndarray
    c: np.ndarray
    G: np.ndarray  # rows: Γ = 𝒜 q̈ + p
    g_lo: np.ndarray
    g_hi: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    p: np.ndarray
    tau0: float
    task_rows: list  # (name, weight, P, b, terms) for residuals (reference path)
    stack: TaskStack | None = None  # the task rows of the compiled path


@dataclass
class QpSolution:
    qdd: np.ndarray
    gamma: np.ndarray  # [τ1, τ2..τn]
    tau: np.ndarray  # actuator order
    status: str
    iterations: int
    solve_us: float
    fallback: bool
    residuals_computed: bool = False  # the fused tick filled the stack's residual norms


class WeightedTaskQp:
    """Builds and solves the QP; keeps the PIQP solver between ticks (update, warm start)."""

    def __init__(
        self, wip: WipModel, joint_lo: np.ndarray, joint_hi: np.ndarray, reference: bool = False
    ):
        self.wip = wip
        self.reference = reference  # the numpy code path (the tests' oracle)
        # the base pitch q1 and the body joints q2..qn (±inf if none)
        self.joint_lo = np.asarray(joint_lo, dtype=float)
        self.joint_hi = np.asarray(joint_hi, dtype=float)
        self.solver: piqp.DenseSolver | None = None
        self.prev_qdd = np.zeros(wip.n_body)
        limits = wip.torque_limits_nm
        self.act_body = np.array(wip.act_body, dtype=np.intp)
        self.act_wheels = np.array(wip.act_wheels, dtype=np.intp)
        self.tau_body_lim = limits[self.act_body]
        self.tau_wheel_lim = limits[self.act_wheels]
        # Per-tick constants, computed once (the tick path avoids numpy calls on scalars).
        self._wheel_lim_min = float(self.tau_wheel_lim.min())
        self._r_over_l = 0.0 if wip.planar else wip.wheel_radius_m / wip.track_width_m
        self._tau0_cap = 0.0 if wip.planar else 0.5 * self._wheel_lim_min / self._r_over_l
        self._gamma_lim = np.concatenate([[0.0], self.tau_body_lim])  # [|τ1|max, body limits]
        self._active_lim = limits * (1 - ACTIVE_TOL)
        self._status_names: dict[object, str] = {}  # PIQP's status (an enum) -> its name
        self._H0 = TIKHONOV * np.eye(wip.n_body)
        self._init_buffers()

    def _init_buffers(self) -> None:
        """Preallocated workspaces of the compiled path (the problem's arrays are views), all
        in one arena (`qp_kernel.QP_BUFFERS`' order) with the tick's constants:
        `low_level_tick` unboxes a few arrays, not ~35."""
        wip, n = self.wip, self.wip.n_body
        self._T2 = LIMIT_LOOKAHEAD_S**2
        consts = [
            wip.wheel_radius_m,
            LIMIT_LOOKAHEAD_S,
            self._T2,
            ACC_BOUND_BIG,
            TIKHONOV,
            self._r_over_l,
            self._tau0_cap,
            self._wheel_lim_min,
            YAW_YIELD_RESERVE * self._wheel_lim_min,
            0.0,  # |τ1| of the previous solution (`_keep`)
        ]
        arena = Arena(
            [
                np.zeros((n, n)),
                np.zeros((6, n)),
                np.zeros((n, n)),
                np.zeros((n, 2)),
                np.zeros((n, n)),
                np.zeros(12),
                self._gamma_lim,
                self.joint_lo,
                self.joint_hi,
                wip.torque_limits_nm,
                np.array(consts),
            ]
        )
        (
            self._H,
            self._vec,
            self._calA,
            self._Gw,
            self._L,
            _,
            self._gamma_lim,
            self.joint_lo,
            self.joint_hi,
            self._tau_lim,
            self._consts,
        ) = arena.views
        self._c, self._p, self._g_lo, self._g_hi, self._x_lo, self._x_hi = self._vec
        self._bounds = self._vec[2:]
        self._stack: TaskStack | None = None
        self._problem_of_stack: QpProblem | None = None  # `_problem`'s
        # the fused tick's other arguments (`qp_kernel.low_level_tick`)
        ints = Arena(
            [
                np.array([wip.n_wheel_coords, int(wip.planar)]),
                self.act_body,
                self.act_wheels,
                *wip.transform_jacobian_pattern(),
            ],
            np.int64,
        )
        self._fused = (arena.buffer, arena.layout, ints.buffer, ints.layout)

    # --- the fused tick ------------------------------------------------------------------
    def build_solve(
        self, data: WipData, tasks: list[tuple[Task, TaskParams]], tau0: float
    ) -> tuple[QpProblem, QpSolution]:
        """`build` then `solve` in one compiled call (`qp_kernel.low_level_tick`): the rows of
        the compiled task kinds, the QP, its fast-path solve and the residuals; PIQP (through
        `solve`'s fallbacks) when a limit binds. The same problem and solution as `build` +
        `solve`, to the last bit (tests/controllers/test_qp_kernel.py). Needs the compiled
        `WipModel.compute` (or `compute_reference`) on `data`."""
        if self.reference:
            problem = self.build_reference(data, tasks, tau0)
            return problem, self.solve(problem)
        t0 = time.perf_counter()
        tau0, stack, _ = self._prepare(data, tasks, tau0, python_rows_only=True)
        n, wip = self.wip.n_body, self.wip
        out = (np.empty(n), np.empty(n), np.zeros(wip.n_act))
        code = qp_kernel.low_level_tick(
            *stack.table,
            stack.targets,
            data.arena.buffer,
            data.arena.layout,
            *self._fused,
            tau0,
            out,
        )
        return self._tick_result(code, out, tau0, stack, t0)

    def prepared_stack(self, params: tuple[TaskParams, ...]) -> TaskStack | None:
        """The task stack of the last build when its gains are of these params (in its task
        order) and `qp_kernel` writes every active task's rows: what `build_solve_following`
        takes. None otherwise (`build_solve` prepares the stack first)."""
        stack = self._stack
        if stack is None or self.reference or stack.python_active or params != stack.params:
            return None
        return stack

    def build_solve_following(
        self, data: WipData, stack: TaskStack, rows: np.ndarray, steps: float, com_index: int
    ) -> tuple[QpProblem, QpSolution, tuple]:
        """`build_solve` with the CoM-angle task's references and τ0 sampled from the MPC's
        prediction `rows` at `steps` after its start, in the same compiled call
        (`qp_kernel.low_level_tick_following`; `stack` from `prepared_stack`, `com_index` the
        CoM-angle task's place in it). The same problem and solution as sampling with
        `HighLevelTargets.at`, setting the task's references and `build_solve`, to the last
        bit. Also returns the sample (θ^d, θ̇^d, θ̈^d, τ0)."""
        t0 = time.perf_counter()
        n, wip = self.wip.n_body, self.wip
        out = (np.empty(n), np.empty(n), np.zeros(wip.n_act))
        code, *refs, tau0 = qp_kernel.low_level_tick_following(
            rows,
            steps,
            stack.targets[com_index],
            *stack.table,
            stack.targets,
            data.arena.buffer,
            data.arena.layout,
            *self._fused,
            out,
        )
        return (*self._tick_result(code, out, tau0, stack, t0), tuple(refs))

    def _tick_result(
        self,
        code: int,
        out: tuple[np.ndarray, np.ndarray, np.ndarray],
        tau0: float,
        stack: TaskStack,
        t0: float,
    ) -> tuple[QpProblem, QpSolution]:
        """The fused tick's problem and solution: `out` (q̈, Γ, τ) when the kernel solved it,
        else PIQP's turn (`_solve_after`)."""
        problem = self._problem(tau0, stack)
        if code == qp_kernel.SOLVED:
            sol = QpSolution(*out, "solved", 0, 1e6 * (time.perf_counter() - t0), False, True)
            self._keep(sol.qdd, sol.gamma)
            return problem, sol
        return problem, self._solve_after(problem, code, t0)

    def _prepare(
        self,
        data: WipData,
        tasks: list[tuple[Task, TaskParams]],
        tau0: float,
        python_rows_only: bool,
    ) -> tuple[float, TaskStack, np.ndarray]:
        """What both compiled builds start with: τ0 clamped (eq 5) and |τ1|'s limit set from
        it, the task stack of this task list and this tick's gains; the tasks write their rows
        (all of them, or with `python_rows_only` those `qp_kernel.task_rows` cannot)."""
        tau0 = self.clamp_tau0(tau0)
        self._gamma_lim[0] = self.tau1_limit(tau0)
        stack = self._stack
        # the pairs compare by identity first, then by value (TaskParams is frozen): gains
        # are computed again only when some params changed
        if stack is None or tasks != stack.prepared:
            if stack is None or not stack.matches(tasks):
                stack = self._stack = TaskStack(tasks, self.wip.n_body)
            stack.set_params(tasks)
        rows = stack.rows
        for i in stack.python_active if python_rows_only else stack.active_names()[1]:
            tasks[i][0].write_terms(self.wip, data, rows[i])
        return tau0, stack, stack.gains

    def _problem(self, tau0: float, stack: TaskStack) -> QpProblem:
        """The compiled builds' problem: views of the QP's buffers, in one object per task
        stack whose τ0 each build sets (a problem is valid until the next build anyway)."""
        problem = self._problem_of_stack
        if problem is None or problem.stack is not stack:
            problem = self._problem_of_stack = QpProblem(
                self._H,
                self._c,
                self._calA,
                self._g_lo,
                self._g_hi,
                self._x_lo,
                self._x_hi,
                self._p,
                tau0,
                [],
                stack,
            )
        problem.tau0 = tau0
        return problem

    # --- build ---------------------------------------------------------------------------
    def build(self, data: WipData, tasks: list[tuple[Task, TaskParams]], tau0: float) -> QpProblem:
        """Eq 7 + the weighted task cost (eq 8, 16) + bounds for this tick."""
        if self.reference:
            return self.build_reference(data, tasks, tau0)
        wip = self.wip
        tau0, stack, gains = self._prepare(data, tasks, tau0, python_rows_only=False)
        k = wip.n_wheel_coords
        qp_kernel.build_qp(
            data.A,
            data.h,
            k,
            wip.wheel_radius_m,
            tau0,
            self._gamma_lim,
            data.q_body,
            data.qd_min[k:],
            self.joint_lo,
            self.joint_hi,
            LIMIT_LOOKAHEAD_S,
            self._T2,
            ACC_BOUND_BIG,
            stack.J,
            stack.terms,
            stack.meta,
            gains,
            TIKHONOV,
            self._H,
            self._c,
            self._calA,
            self._p,
            self._bounds,
            self._Gw,
            stack.error_norms,
        )
        return self._problem(tau0, stack)

    def build_reference(
        self, data: WipData, tasks: list[tuple[Task, TaskParams]], tau0: float
    ) -> QpProblem:
        """`build` in readable numpy (new arrays per tick): the oracle of the compiled path."""
        wip = self.wip
        tau0 = self.clamp_tau0(tau0)
        calA, p = isolated_manipulator(wip, data.A, data.h, tau0)
        H = self._H0.copy()
        c = np.zeros(wip.n_body)
        rows = []
        for task, params in tasks:
            if not params.enabled or params.weight <= 0.0:
                continue
            P, b, terms = task.rows(wip, data, params)
            w2_Pt = params.weight**2 * P.T  # eq 8 scales the rows by w
            H += w2_Pt @ P  # == w2 * P.T @ P (numpy evaluates (w2 * P.T) @ P)
            c -= w2_Pt @ b
            rows.append((task.name, params.weight, P, b, terms))
        lim = self._gamma_lim
        lim[0] = self.tau1_limit(tau0)
        g_hi = lim - p
        g_lo = -lim - p
        x_lo, x_hi = self.acceleration_bounds(data)
        return QpProblem(H, c, calA, g_lo, g_hi, x_lo, x_hi, p, tau0, rows)

    def clamp_tau0(self, tau0: float) -> float:
        """|τ0| must leave room for τ1 within the wheel limits, balance first (eq 5:
        `qp_kernel.clamp_tau0` with `qp_kernel.yaw_cap`, as the compiled tick does)."""
        c = self._consts
        cap = qp_kernel.yaw_cap(self._tau0_cap, self._wheel_lim_min, c[9], c[8], self._r_over_l)
        return qp_kernel.clamp_tau0(float(tau0), self.wip.planar, cap)

    def _keep(self, qdd: np.ndarray, gamma: np.ndarray) -> None:
        """The solution the next tick starts from: q̈ (the fallback's) and |τ1| (`yaw_cap`)."""
        self.prev_qdd = qdd
        self._consts[9] = abs(gamma[0])

    def reset_warm_start(self) -> None:
        self.prev_qdd[:] = 0.0
        self._consts[9] = 0.0

    def tau1_limit(self, tau0: float) -> float:
        """Largest |τ1| with both wheel torques -τ1/2 ∓ (R/L)τ0 within their limits (eq 5:
        `qp_kernel.tau1_limit`)."""
        return qp_kernel.tau1_limit(
            float(tau0), self.wip.planar, self._r_over_l, self._wheel_lim_min
        )

    def acceleration_bounds(self, data: WipData) -> tuple[np.ndarray, np.ndarray]:
        """q̈ that stops the base pitch and each limited joint before its range ends within
        LIMIT_LOOKAHEAD_S."""
        n, k = self.wip.n_body, self.wip.n_wheel_coords
        q, qd = data.q_body, data.qd_min[k:]
        T = LIMIT_LOOKAHEAD_S
        qd_T = qd * T
        lo_b = 2.0 * (self.joint_lo - q - qd_T) / T**2
        hi_b = 2.0 * (self.joint_hi - q - qd_T) / T**2
        big = ACC_BOUND_BIG
        lo, hi = np.empty(n), np.empty(n)
        # Already past a limit (or nearly): allow at least braking, never an empty box.
        # np.clip(x, -big, big) as its two ufuncs (np.clip's wrapper costs more than both)
        np.minimum(np.maximum(np.minimum(lo_b, np.maximum(hi_b, 0.0)), -big), big, out=lo)
        np.minimum(np.maximum(np.maximum(hi_b, lo_b), -big), big, out=hi)
        return lo, hi

    # --- solve ---------------------------------------------------------------------------
    def solve(self, problem: QpProblem) -> QpSolution:
        t0 = time.perf_counter()
        if self.reference:
            status, iterations, qdd = self._unconstrained(problem)
        else:
            return self._solve_compiled(problem, t0)
        return self._finish_solve(problem, status, iterations, qdd, t0)

    def _solve_after(self, pb: QpProblem, code: int, t0: float) -> QpSolution:
        """`solve` after the compiled fast path returned `code` (not SOLVED) on `pb`: a
        Hessian the Cholesky rejects goes to the numpy path's own verdict (LU) first, then
        PIQP."""
        if code == qp_kernel.NOT_POSITIVE_DEFINITE:
            status, iterations, qdd = self._unconstrained(pb)
            if status == "solved":
                gamma = pb.G @ qdd + pb.p
                tau = self.actuator_torques(gamma, pb.tau0)
                self._keep(qdd, gamma)
                return QpSolution(
                    qdd, gamma, tau, status, iterations, 1e6 * (time.perf_counter() - t0), False
                )
        return self._finish_solve(pb, "constrained", 0, self.prev_qdd, t0)

    def _finish_solve(
        self, problem: QpProblem, status: str, iterations: int, qdd: np.ndarray, t0: float
    ) -> QpSolution:
        """PIQP unless the fast path solved it; the damped previous solution if all failed."""
        if status != "solved":
            status, iterations, qdd = self._piqp(problem)
        fallback = status != "solved" or not all_finite(qdd)
        if fallback:
            qdd = 0.5 * self.prev_qdd  # the previous solution, damped
        gamma = problem.G @ qdd + problem.p
        tau = self.actuator_torques(gamma, problem.tau0)
        self._keep(qdd, gamma)
        return QpSolution(
            qdd, gamma, tau, status, iterations, 1e6 * (time.perf_counter() - t0), fallback
        )

    def _solve_compiled(self, pb: QpProblem, t0: float) -> QpSolution:
        """The fast path compiled (Cholesky, bound check, Γ, torques in one kernel) when no
        limit binds, else `_solve_after` (PIQP's turn)."""
        n, wip = self.wip.n_body, self.wip
        qdd, gamma, tau = np.empty(n), np.empty(n), np.zeros(wip.n_act)
        code = qp_kernel.solve_unconstrained(
            pb.H,
            pb.c,
            pb.G,
            pb.p,
            pb.g_lo,
            pb.g_hi,
            pb.x_lo,
            pb.x_hi,
            pb.tau0,
            self._r_over_l,
            wip.planar,
            self.act_body,
            self.act_wheels,
            self._tau_lim,
            self._L,
            qdd,
            gamma,
            tau,
        )
        if code != qp_kernel.SOLVED:
            return self._solve_after(pb, code, t0)
        self._keep(qdd, gamma)
        return QpSolution(qdd, gamma, tau, "solved", 0, 1e6 * (time.perf_counter() - t0), False)

    def _unconstrained(self, pb: QpProblem) -> tuple[str, int, np.ndarray]:
        """Fast path: the minimizer of the (strictly convex) cost alone. When it satisfies every
        torque and acceleration bound it IS the QP's optimum (no constraint is active), so the
        interior-point solver is only called when a limit binds."""
        try:
            qdd = np.linalg.solve(pb.H, -pb.c)
        except np.linalg.LinAlgError:
            return "singular", 0, self.prev_qdd
        g = pb.G @ qdd
        inside = (
            np.all(g >= pb.g_lo)
            and np.all(g <= pb.g_hi)
            and np.all(qdd >= pb.x_lo)
            and np.all(qdd <= pb.x_hi)
        )
        return ("solved", 0, qdd) if inside and all_finite(qdd) else ("constrained", 0, qdd)

    def _piqp(self, pb: QpProblem) -> tuple[str, int, np.ndarray]:
        H, G = np.asfortranarray(pb.H), np.asfortranarray(pb.G)
        try:
            if self.solver is None:
                self.solver = piqp.DenseSolver()
                for setting, value in PIQP_SETTINGS.items():
                    setattr(self.solver.settings, setting, value)
                self.solver.setup(H, pb.c, None, None, G, pb.g_lo, pb.g_hi, pb.x_lo, pb.x_hi)
            else:
                self.solver.update(
                    P=H, c=pb.c, G=G, h_l=pb.g_lo, h_u=pb.g_hi, x_l=pb.x_lo, x_u=pb.x_hi
                )
            status = self.solver.solve()
        except (RuntimeError, ValueError) as exc:  # PIQP rejects malformed data
            self.solver = None
            return f"error: {exc}", 0, self.prev_qdd
        result = self.solver.result
        name = self._status_names.get(status)
        if name is None:
            name = str(status).split(".")[-1].lower().replace("piqp_", "")
            self._status_names[status] = name
        return name, int(result.info.iter), np.array(result.x)

    def actuator_torques(self, gamma: np.ndarray, tau0: float) -> np.ndarray:
        """Γ and τ0 → actuator torques: body joints from Γ[1:], wheels from eq 5, clamped."""
        wip = self.wip
        tau = np.zeros(wip.n_act)
        tau[self.act_body] = gamma[1:]
        tau[self.act_wheels] = wip.wheels_from_tau01(tau0, float(gamma[0]))
        return np.clip(tau, -wip.torque_limits_nm, wip.torque_limits_nm)

    def active_limits(self, tau: np.ndarray, names: list[str]) -> list[str]:
        if len(names) != len(tau):
            raise ValueError(f"{len(names)} actuator names for {len(tau)} torques")
        if not self.reference and isinstance(tau, np.ndarray) and tau.dtype == np.float64:
            hits = qp_kernel.active_limits(tau, self._active_lim)
        else:
            hits = np.flatnonzero(np.abs(tau) >= self._active_lim)
        return [names[i] for i in hits.tolist()]


def _norm(x: np.ndarray) -> float:
    """np.linalg.norm of a vector (it computes sqrt(x·x) too), without its overhead."""
    return math.sqrt(float(x.dot(x)))


class TaskNorms(NamedTuple):
    """One tick's per-task norms, copied out of the QP's buffers (the next build overwrites
    them): `norms[0]` ‖x_t - x^d‖ and `norms[1]` ‖J q̈ - b‖ (how far each task is from its
    reference acceleration), of the active tasks: `names[i]`'s are column `columns[i]`.
    (A named tuple of one array copy: it is made every tick, its dicts only when read.)"""

    names: list[str]
    columns: list[int]  # (not `index`: a tuple's method)
    norms: np.ndarray  # (2, tasks)

    def residual_dict(self) -> dict[str, float]:
        return self._dict(1)

    def error_dict(self) -> dict[str, float]:
        return self._dict(0)

    def _dict(self, row: int) -> dict[str, float]:
        values = self.norms[row].tolist()
        return {name: values[i] for name, i in zip(self.names, self.columns, strict=True)}


def task_norms(problem: QpProblem, sol: QpSolution) -> TaskNorms:
    """The norms of `problem`'s tasks at `sol` (the fused tick has computed them already when
    it solved)."""
    st, qdd = problem.stack, sol.qdd
    if st is None:
        rows = problem.task_rows
        return TaskNorms(
            [name for name, *_ in rows],
            list(range(len(rows))),
            np.array(
                [
                    list(task_errors(problem).values()),
                    [_norm(P @ qdd - b) for _, _, P, b, _ in rows],
                ]
            ),
        )
    if not sol.residuals_computed:
        qp_kernel.task_residuals(
            st.J,
            st.terms,
            st.meta,
            st.gains,
            np.ascontiguousarray(qdd, dtype=float),
            st.residual_norms,
        )
    return TaskNorms(*st.active_names(), st.norms.copy())


def task_residuals(problem: QpProblem, sol: QpSolution) -> dict[str, float]:
    """‖J q̈ - b‖ per active task."""
    return task_norms(problem, sol).residual_dict()


def task_errors(problem: QpProblem) -> dict[str, float]:
    """‖x_t - x^d‖ per active task (computed by the compiled build when there is a stack)."""
    st = problem.stack
    if st is None:
        return {name: _norm(terms.error) for name, *_, terms in problem.task_rows}
    return TaskNorms(*st.active_names(), st.norms).error_dict()
