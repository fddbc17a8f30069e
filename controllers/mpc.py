"""Receding-horizon control of the WIPM (paper §III-B3 "Receding Horizon Control", §IV).

Every T_s = 10 ms the MPC re-solves a DDP over a 1 s horizon (N = 100 steps, §IV: "a horizon of
1 sec") on the WIPM with λ(q) refreshed from the full robot, tracking a window of the DDP plan
(L_i^mpc = (X_i - X_i^traj)ᵀ G_mpc (X_i - X_i^traj) + g_mpc u_i²) plus terminal weights
("terminal weights ... provide better tracking and stability"). Its first control u0
(θ̈_ref, and τ0 in 3D) and the predicted θ, θ̇ of the next step are the low level's targets.

Warm start: the previous solution shifted by one step (last control repeated), from internal
memory (`reset()` forgets it) or an explicit `warm_start`. Workspaces are allocated once per
horizon length. Default weights: the authors' 46_mpc_params.cfg / 13b cfg MPC penalties.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from controllers import ddp, wipm
from controllers.errors import InvalidParameterError

# The authors' MPC weights, order [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0].
MPC_STATE_8 = (0.0, 10.0, 10.0, 0.1, 0.1, 0.1, 10.0, 10.0)
MPC_CONTROL_8 = (0.01, 0.01)
# The authors' terminal weights (0, 1e5, 1e5, 1e4, 1e4, 1e4, 1e5, 1e5) on the path (ẋ, X0,
# Y0) ask the robot to be back on the plan within the 1 s horizon: after a push that cannot be
# done within the lean limits, and the solve trades the limits for it (the robot fell from
# ~1000 N on Krang). 100x lower on X0, Y0 and 10x on ẋ, the MPC rolls with a push and comes
# back over several horizons, as the decoupled LQR does; the lean, heading and rates keep the
# authors' weights. The nominal scenarios still meet their criteria (docs/reproduction.md).
MPC_TERMINAL_8 = (0.0, 1e5, 1e5, 1e3, 1e4, 1e4, 1e3, 1e3)


def _pick(values: tuple[float, ...], spatial: bool) -> np.ndarray:
    if spatial:
        return np.array(values, dtype=float)
    return np.array([values[i] for i in ddp.PLANAR_FROM_SPATIAL], dtype=float)


@dataclass
class MpcParams:
    """Live-tunable MPC settings; weights are diagonals (or full matrices) in model order.

    Changing `horizon_steps` reallocates the workspace at the next solve.
    """

    horizon_steps: int = 100
    dt: float = 0.01
    Q: np.ndarray = field(default_factory=lambda: _pick(MPC_STATE_8, True))
    R: np.ndarray = field(default_factory=lambda: np.array(MPC_CONTROL_8))
    Qf: np.ndarray = field(default_factory=lambda: _pick(MPC_TERMINAL_8, True))
    max_iter: int = 3
    tol_rel: float = 1e-4
    # Stages (rollout | backward pass | line search) of a re-solve run per control tick: 1
    # spreads a solve over the ~4-6 ticks after it starts so that no tick carries a whole one
    # (docs/performance.md: p99 tick ~2.5× the median instead of ~4.5×); 0: the whole solve in
    # the tick that starts it (the paper's timing).
    stages_per_tick: int = 1
    # Bounds on the lean θ, θ̇ in the horizon (a penalty in the DDP cost: `ddp.LeanLimits`);
    # None: unbounded (the paper's MPC).
    lean: ddp.LeanLimits | None = None

    @classmethod
    def default(cls, spatial: bool, **overrides) -> MpcParams:
        """The authors' MPC weights for the 8-state or the 4-state [θ, θ̇, x, ẋ] model."""
        base = cls(
            Q=_pick(MPC_STATE_8, spatial),
            R=np.array(MPC_CONTROL_8[: 2 if spatial else 1]),
            Qf=_pick(MPC_TERMINAL_8, spatial),
        )
        for name, value in overrides.items():
            setattr(base, name, value)
        return base


@dataclass
class MpcResult:
    """u0 to apply now, predicted states X_pred (N+1, nx) and controls U (N, nu)."""

    u0: np.ndarray
    X_pred: np.ndarray
    U: np.ndarray
    cost: float
    iterations: int
    solve_ms: float
    status: str
    spatial: bool

    @property
    def ok(self) -> bool:
        return self.status in ("converged", "max_iter")

    @property
    def theta_next_rad(self) -> float:
        """Predicted θ at the next step: the low level's θ^d (§IV)."""
        return float(self.X_pred[1, wipm.SP_THETA if self.spatial else wipm.PL_THETA])

    @property
    def theta_dot_next_radps(self) -> float:
        """Predicted θ̇ at the next step: the low level's θ̇^d (§IV)."""
        return float(self.X_pred[1, wipm.SP_THETA_DOT if self.spatial else wipm.PL_THETA_DOT])


class Mpc:
    """One MPC loop (planar or 3D WIPM); call `solve` every T_s."""

    def __init__(
        self, spatial: bool, params: MpcParams | None = None, options: ddp.DdpOptions | None = None
    ) -> None:
        self.spatial = spatial
        self.params = params or MpcParams.default(spatial)
        self.nx = wipm.SPATIAL_NX if spatial else wipm.PLANAR_NX
        self.nu = wipm.SPATIAL_NU if spatial else wipm.PLANAR_NU
        self._options = options or ddp.DdpOptions()
        self._workspace: ddp.DdpWorkspace | None = None
        self._U_prev: np.ndarray | None = None
        self._weights_key: tuple | None = None  # the weights `_weights` last converted
        self._weights: tuple = ()
        self._parts: tuple | None = None  # (workspace, weights, settings) → `_job_parts`
        self._ensure_workspace()

    def _ensure_workspace(self) -> ddp.DdpWorkspace:
        N = int(self.params.horizon_steps)
        if N < 1:
            raise InvalidParameterError("horizon must have at least one step", horizon_steps=N)
        if self._workspace is None or self._workspace.N != N:
            self._workspace = ddp.DdpWorkspace(N, self.nx, self.nu)
            self._U_prev = None
        return self._workspace

    def reset(self) -> None:
        """Forget the warm start (next solve starts cold)."""
        self._U_prev = None

    def shifted_warm_start(self) -> np.ndarray | None:
        """The previous plan shifted one step, last control repeated (None after reset)."""
        if self._U_prev is None:
            return None
        U = np.empty_like(self._U_prev)
        U[:-1] = self._U_prev[1:]
        U[-1] = self._U_prev[-1]
        return U

    def solve(
        self,
        x0: np.ndarray,
        params: wipm.WipmParams,
        ref_X: np.ndarray,
        ref_U: np.ndarray | None = None,
        warm_start: np.ndarray | None = None,
    ) -> MpcResult:
        """Track ref_X (N+1, nx) from x0 on the WIPM `params`. Raises ControllerError subclasses
        on non-finite or diverging inputs; a returned result is a finite plan."""
        return self.finish(self.start(x0, params, ref_X, ref_U, warm_start).run())

    def start(
        self,
        x0: np.ndarray,
        params: wipm.WipmParams,
        ref_X: np.ndarray,
        ref_U: np.ndarray | None = None,
        warm_start: np.ndarray | None = None,
    ) -> ddp.DdpJob:
        """`solve` in three steps: start (validate, load the workspace; raises on bad inputs),
        `job.run()` or `job.advance(n)` (the compiled solve, whole or a few stages at a time),
        `finish(job)`. One job at a time: the workspace (inputs included) is the Mpc's."""
        return self.start_packed(x0, params.packed_for(self.spatial), ref_X, ref_U, warm_start)

    def start_packed(
        self,
        x0: np.ndarray,
        packed,
        ref_X: np.ndarray,
        ref_U: np.ndarray | None = None,
        warm_start: np.ndarray | None = None,
    ) -> ddp.DdpJob:
        """`start` from the WIPM's kernel vector (`WipmParams.packed_for`, or
        `wipm.packed_checked` of λ(q)'s values: a controller's re-solve builds no WipmParams).
        The job's arguments are built once per workspace, weights and settings; each start
        loads its inputs into them in one compiled call (`ddp.load`)."""
        t_start = time.perf_counter()
        ws = self._ensure_workspace()
        dynamics, args, cost_log = self._job_parts(ws)
        x0, ref_X = ddp.state_inputs(ws, x0, ref_X)
        U_ref = ws.Uref_zero if ref_U is None else ddp.control_input(ws, ref_U, "U_ref")
        shift = warm_start is None and self._U_prev is not None
        if warm_start is not None:
            U_init = ddp.control_input(ws, warm_start, "U_init")
        else:  # the previous plan, shifted one step in the load (`shifted_warm_start`)
            U_init = self._U_prev if shift and self._U_prev is not None else U_ref
        dynamics.packed[:] = packed
        ddp.load(ws, dynamics.packed, x0, U_init, shift, ref_X, U_ref, cost_log)
        # the solve time counts this wrapper too
        return ddp.DdpJob(dynamics, ws.x0, ws, cost_log, args, time.perf_counter() - t_start)

    def _job_parts(self, ws: ddp.DdpWorkspace) -> tuple:
        """(dynamics, kernel arguments, cost log) of this workspace, weights and settings,
        built again only when one of them changes (the dynamics' parameter vector is a buffer
        that each start refills)."""
        weights = self._weight_matrices()
        p, options = self.params, self._options
        options.max_iter, options.tol_rel = int(p.max_iter), float(p.tol_rel)
        key = (
            float(p.dt),
            options.max_iter,
            options.tol_rel,
            options.tol_grad,
            options.mu_init,
            options.mu_min,
            options.mu_max,
            options.line_search_steps,
            options.accept_ratio,
            p.lean,
        )
        parts = self._parts
        if parts is None or parts[0] is not ws or parts[1] is not weights or parts[2] != key:
            dynamics = ddp.Dynamics.wipm_packed(
                np.zeros(wipm.N_PACKED), self.spatial, key[0], p.lean
            )
            cost_log = np.empty(options.max_iter + 1)
            parts = (
                ws,
                weights,
                key,
                dynamics,
                ddp.job_args(dynamics, ws, weights, options, cost_log),
                cost_log,
            )
            self._parts = parts
        return parts[3:]

    def _weight_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Q, R, Qf as the kernel's matrices, converted again only when their values change
        (they are live-tunable: compared by value, so in-place edits count too)."""
        p = self.params
        key = (_value_key(p.Q), _value_key(p.R), _value_key(p.Qf))
        if key != self._weights_key:
            self._weights = (
                ddp.weight_matrix(p.Q, self.nx, "Q"),
                ddp.weight_matrix(p.R, self.nu, "R"),
                ddp.weight_matrix(p.Qf, self.nx, "Q_f"),
            )
            self._weights_key = key
        return self._weights

    def finish(self, job: ddp.DdpJob) -> MpcResult:
        """The result of a job that has run; it becomes the next warm start."""
        result = ddp.finish_ddp(job, gains=False)
        self._U_prev = result.U
        return MpcResult(
            u0=result.U[0].copy(),
            X_pred=result.X,
            U=result.U,
            cost=result.cost,
            iterations=result.iterations,
            solve_ms=result.solve_ms,
            status=result.status,
            spatial=self.spatial,
        )


_FLOAT64 = np.dtype(np.float64)


def _value_key(w) -> tuple:
    """A weight's shape and values as float64 bytes (what `_weight_matrices` compares; a
    float64 array's own bytes, without a conversion)."""
    if type(w) is np.ndarray and w.dtype is _FLOAT64:
        return w.shape, w.tobytes()
    return np.shape(w), np.asarray(w, dtype=float).tobytes()


def plan_window(X_traj: np.ndarray, start: int, N: int) -> np.ndarray:
    """Rows start..start+N of a plan (N+1, nx), padded with its last state past the end
    (a read-only view of the plan while the window lies inside it)."""
    if start >= 0 and start + N + 1 <= X_traj.shape[0]:
        window = X_traj[start : start + N + 1]
        window.flags.writeable = False
        return window
    idx = np.minimum(np.arange(start, start + N + 1), X_traj.shape[0] - 1)
    return X_traj[idx]


def drive_reference(
    x0_state: np.ndarray, v_mps: float, omega_radps: float, N: int, dt: float
) -> np.ndarray:
    """Teleop reference (N+1, nx): upright, constant v and ω from the current state.

    v = ω = 0 is the balanced stop/hold at the current position. The planar model ignores ω.
    """
    x0_state = np.asarray(x0_state, dtype=float)
    t = dt * np.arange(N + 1)
    ref = np.zeros((N + 1, x0_state.shape[0]))
    if not wipm.is_spatial(x0_state):
        ref[:, wipm.PL_X] = x0_state[wipm.PL_X] + v_mps * t
        ref[:, wipm.PL_X_DOT] = v_mps
        return ref
    psi0 = x0_state[wipm.SP_PSI]
    psi = psi0 + omega_radps * t
    ref[:, wipm.SP_X] = x0_state[wipm.SP_X] + v_mps * t
    ref[:, wipm.SP_PSI] = psi
    ref[:, wipm.SP_X_DOT] = v_mps
    ref[:, wipm.SP_PSI_DOT] = omega_radps
    if abs(omega_radps) > 1e-9:
        # exact arc of Ẋ0 = v cosψ, Ẏ0 = v sinψ
        ref[:, wipm.SP_X0] = x0_state[wipm.SP_X0] + v_mps / omega_radps * (
            np.sin(psi) - math.sin(psi0)
        )
        ref[:, wipm.SP_Y0] = x0_state[wipm.SP_Y0] - v_mps / omega_radps * (
            np.cos(psi) - math.cos(psi0)
        )
    else:
        ref[:, wipm.SP_X0] = x0_state[wipm.SP_X0] + v_mps * t * math.cos(psi0)
        ref[:, wipm.SP_Y0] = x0_state[wipm.SP_Y0] + v_mps * t * math.sin(psi0)
    return ref
