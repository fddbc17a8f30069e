"""The real-time sim loop: MuJoCo at 1 kHz with the controller in the loop, one thread.

    loop = SimLoop(robot, make_controller, scenario="cup-tray", recorder=rec)
    loop.start()
    loop.submit(SetDrive(v=0.3, omega=0.0))     # any thread; never blocks
    snap = loop.snapshot()                      # latest Snapshot (immutable, shared, no copy)
    unsubscribe = loop.subscribe(callback)      # callback(snap) from the publisher thread, >= 60 Hz
    loop.stop()

Threads. The loop thread owns the backend, the controller and the `Targets`: it drains the
mailbox (a `queue.SimpleQueue`) between ticks, then runs one tick: read state → controller.step
(the controller runs its MPC every 10 ms internally, paper Sec. III) → write torques → mj_step.
It paces to wall-clock deadlines (sim time / speed); when more than `MAX_LAG_S` behind it drops
the lag instead of catching up and counts an overrun. A separate publisher thread hands the latest
snapshot to subscribers at `publish_hz`, so a slow viewer can never stall the 1 kHz loop.

Commands are validated at construction (server.commands); what needs the robot or the controller
(task names, end-effector and body names, MPC parameter names) is checked here, and a bad command
is rejected — counted in `Snapshot.rejected_commands`, its reason in `Snapshot.last_rejection` and
the recording — never raised in the loop.

Compare mode (issue 5): a second SimBackend and a decoupled controller, started from the main
sim's state and stepped in lockstep with the same pushes; its qpos is `Snapshot.ghost_qpos`.

Views for the UI (issue 5), in every snapshot: the DDP plan's ground path (`plan_xy`, world
x, y; paper III-B-3) and the MPC prediction's (`mpc_pred_xy`, from `controller.last_mpc.X_pred`),
both rebuilt only when the controller holds a new plan / MPC result (object identity); the path
coordinate x and the plan's x at the same time (`x_m`, `x_plan_m`), the last torques and their
limits, the robot's CoM in the world, and the cup state (server.monitors.CupWatch).

Scenario switch: `LoadScenario(robot, scenario)` rebuilds robot, backend and controller (of the
current kind) between ticks; `Snapshot.scene_version` counts the switches so viewers know to
rebuild their scene. A recorder opened with `Recorder.open_session` is rotated: the new robot's
qpos has another length, so it gets its own file (`loop.recorder` is the current one).

Teleop safety: a non-zero drive expires `drive_timeout_s` (wall clock, default 0.5 s, like
ros2_control's cmd_vel_timeout) after the last SetDrive that set it; the loop then brakes to a
balanced stop (Drive(0, 0)), counts it in `Snapshot.drive_timeouts` and records it as a
`set_drive` command with `"source": "drive_timeout"`. Clients refresh a held speed at >= 10 Hz.

Recording: state and diagnostics at `RECORD_HZ` (100 Hz sim time, not 1 kHz: files stay small,
and 10 ms resolves the MPC rate), every command as it is drained.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from controllers import wipm
from controllers.interface import (
    Controller,
    ControlOutput,
    Drive,
    Goal,
    PoseTarget,
    Targets,
    TaskParams,
)
from robots import Robot, RobotError, list_robots, list_scenarios, load_robot
from robots.geometry import robot_nonwheel_geoms
from server import commands as cmds
from server.backends import BackendError, SimBackend, make_backend
from server.monitors import CupWatch
from server.scenarios import Scenario, ScenarioError, load_scenario

log = logging.getLogger(__name__)

ControllerFactory = Callable[[Robot, str], Controller]
SnapshotCallback = Callable[["Snapshot"], None]

FALL_ANGLE_RAD = 1.0  # CoM lean beyond which the robot counts as fallen (Upkie uses 1.0 rad)
MAX_LAG_S = 0.05  # behind real time by more than this: drop the lag (count an overrun)
SNAPSHOT_EVERY_TICKS = 8  # 125 Hz of fresh snapshots: 2x what viewers read; ~120 µs each
RECORD_HZ = 100.0
TICK_WINDOW = 1000  # ticks in the rolling tick-time median (1 s at 1 kHz)
CONTROLLER_KINDS = ("hierarchical", "decoupled")
DRIVE_TIMEOUT_S = 0.5  # a non-zero drive not refreshed for this long brakes to Drive(0, 0)
MAX_PATH_POINTS = 400  # ground paths in snapshots are decimated to this (the UI draws <= 400)


class LoopError(Exception):
    """Base of the loop's errors (server package)."""


class CommandRejectedError(LoopError):
    """A well-formed command the loop cannot apply; the message names the value and the choices."""


class ControllerUnavailableError(LoopError):
    def __init__(self, kind: str, reason: str):
        super().__init__(f"controller {kind!r} unavailable: {reason}")
        self.kind, self.reason = kind, reason


def make_controller(robot: Robot, kind: str) -> Controller:
    """The product's controller factory: imported lazily so the server starts (and reports a clear
    error) even where a controller module is missing. A controller that spreads its MPC solves
    over ticks (`stage_runner`) gets them run on a worker thread (server/mpc_thread.py: the same
    plans at the same ticks, off the loop's core)."""
    if kind == "hierarchical":
        module_name, class_name = "controllers.hierarchical", "HierarchicalController"
    elif kind == "decoupled":
        module_name, class_name = "controllers.decoupled", "DecoupledController"
    else:
        raise ControllerUnavailableError(kind, f"known kinds: {', '.join(CONTROLLER_KINDS)}")
    try:
        module = __import__(module_name, fromlist=[class_name])
        cls = getattr(module, class_name)
    except (ImportError, AttributeError) as exc:
        raise ControllerUnavailableError(kind, f"{module_name}.{class_name}: {exc}") from exc
    from server.mpc_thread import give_worker

    return give_worker(cls(robot))


@dataclass(frozen=True)
class Snapshot:
    """What viewers see of the loop at one instant. Immutable; arrays are read-only copies."""

    seq: int
    t_s: float
    qpos: np.ndarray  # MuJoCo qpos of the whole scene (robot first, then scene objects)
    qvel: np.ndarray
    paused: bool
    speed: float | None  # None: a remote bridge's (server/remote.py), which runs its own clock
    realtime_factor: float | None  # measured sim time / wall time over the last ~0.5 s
    tick_us_p50: float | None  # rolling median of one tick's compute (controller + mj_step) [µs]
    fallen: bool
    targets: dict[str, Any]  # goal {x,y,heading}|None, drive {v,omega}|None, ee, gaze
    task_params: dict[str, dict[str, Any]]
    mpc_params: dict[str, Any]
    diagnostics: dict[str, Any]  # from ControlOutput.diagnostics, JSON-able
    ghost_qpos: np.ndarray | None
    rejected_commands: int
    robot: str = ""
    controller_kind: str = "hierarchical"
    compare: bool = False
    tick_count: int = 0  # ticks run since start (pause-aware)
    overruns: int = 0
    accepted_commands: int = 0
    last_rejection: str | None = None
    scenario: str | None = None
    scene_version: int = 0  # +1 at every LoadScenario: viewers rebuild their scene
    plan_xy: np.ndarray | None = None  # (N, 2) DDP plan ground path, world x, y [m]
    mpc_pred_xy: np.ndarray | None = None  # (N+1, 2) MPC prediction ground path [m]
    x_m: float | None = None  # WIPM path coordinate x (paper eq 3) [m]
    x_plan_m: float | None = None  # the DDP plan's x at t_s [m]
    x_world_m: float | None = None  # the WIPM's world x (X0; planar: its x) [m]
    x_plan_world_m: float | None = None  # the DDP plan's world x at t_s [m]
    # the pushes acting now (scenario, API, UI): (body, force [N, world]), for viewers to draw
    pushes_world_n: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    tau_nm: np.ndarray | None = None  # last torques written, MJCF actuator order [N·m]
    tau_limit_nm: np.ndarray | None = None
    com_world_m: np.ndarray | None = None  # whole-robot CoM in the world [m]
    cup_on_tray: bool | None = None  # None: no cup in the scene
    drive_timeouts: int = 0
    drive_timeout_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (for /api/state and recordings): arrays become lists."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.tolist() if isinstance(value, np.ndarray) else copy.deepcopy(value)
        return out


def jsonable(value: Any) -> Any:
    """Diagnostics → JSON types: arrays to lists, numpy scalars to Python, non-finite to None."""
    if isinstance(value, Mapping):  # dicts, and the controllers' LazyDiagnostics
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):  # (an instance)
        return jsonable(dataclasses.asdict(value))
    return str(value)


def rpy_to_matrix(rpy_rad: tuple[float, float, float]) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (fixed-axis roll-pitch-yaw)."""
    r, p, y = rpy_rad
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass
class _Push:
    body: str
    force_world_n: np.ndarray
    t_end_s: float


def _sim_backend(kind: str, robot: Robot) -> SimBackend:
    """`make_backend`'s, which must be MuJoCo's: the loop copies its data, pushes its bodies."""
    backend = make_backend(kind, robot)
    if not isinstance(backend, SimBackend):
        raise BackendError(f"the sim loop needs a simulated backend, not {kind!r}")
    return backend


@dataclass
class _SimRig:
    """A backend with its controller (the main sim, or the compare ghost)."""

    backend: SimBackend
    controller: Controller
    kind: str
    last_output: ControlOutput | None = None
    last_tau: np.ndarray | None = None  # what was written (clamped)


class FallDetector:
    """Fallen: the CoM leans more than FALL_ANGLE_RAD from the vertical through the wheel-axle
    midpoint, or a robot geom other than a wheel touches a world geom (the floor)."""

    def __init__(self, robot: Robot):
        m = robot.mj_model
        self._base_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.frames["base_body"])
        self._wheel_ids = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in robot.frames["wheel_bodies"]
        ]
        self._is_world_geom = m.geom_bodyid == 0
        self._is_robot_nonwheel = robot_nonwheel_geoms(robot)

    def com_world_m(self, data: mujoco.MjData) -> np.ndarray:
        """Whole-robot CoM: the base body's subtree (the free cup is not in it)."""
        return data.subtree_com[self._base_id]

    def com_lean_rad(self, data: mujoco.MjData) -> float:
        com = data.subtree_com[self._base_id]
        axle = np.mean([data.xpos[i] for i in self._wheel_ids], axis=0)
        d = com - axle
        return float(math.atan2(math.hypot(d[0], d[1]), d[2]))

    def touches_world(self, data: mujoco.MjData) -> bool:
        """A robot geom other than a wheel in contact with a world geom (the contact arrays at
        once: a Python loop over the contacts cost ~0.2 ms per call)."""
        g1, g2 = data.contact.geom1, data.contact.geom2
        world, body = self._is_world_geom, self._is_robot_nonwheel
        return bool(((world[g1] & body[g2]) | (world[g2] & body[g1])).any())

    def fallen(self, data: mujoco.MjData) -> bool:
        return self.com_lean_rad(data) > FALL_ANGLE_RAD or self.touches_world(data)


@dataclass
class _Pacer:
    """Wall-clock deadlines for sim time at a speed factor, with bounded lag."""

    speed: float = 1.0
    anchor_wall_s: float = 0.0
    anchor_sim_s: float = 0.0
    overruns: int = 0

    def reanchor(self, sim_t_s: float) -> None:
        self.anchor_wall_s, self.anchor_sim_s = time.perf_counter(), sim_t_s

    def wait(self, sim_t_s: float) -> None:
        deadline = self.anchor_wall_s + (sim_t_s - self.anchor_sim_s) / self.speed
        now = time.perf_counter()
        if deadline > now:
            time.sleep(deadline - now)
        elif now - deadline > MAX_LAG_S:
            self.overruns += 1
            self.reanchor(sim_t_s)


class _RateMeter:
    """Sim time per wall time over a sliding window of (wall, sim) samples."""

    def __init__(self, window_s: float = 0.5):
        self._samples: deque[tuple[float, float]] = deque()
        self._window_s = window_s

    def add(self, sim_t_s: float) -> None:
        now = time.perf_counter()
        self._samples.append((now, sim_t_s))
        while self._samples and now - self._samples[0][0] > self._window_s:
            self._samples.popleft()

    def clear(self) -> None:
        self._samples.clear()

    def factor(self) -> float:
        if len(self._samples) < 2:
            return 0.0
        (w0, s0), (w1, s1) = self._samples[0], self._samples[-1]
        return (s1 - s0) / (w1 - w0) if w1 > w0 else 0.0


def decimated(points: np.ndarray, max_points: int = MAX_PATH_POINTS) -> np.ndarray:
    """Every k-th row so that at most max_points remain; the last row (the goal) is kept."""
    if len(points) <= max_points:
        return points
    stride = int(math.ceil((len(points) - 1) / (max_points - 1)))
    picked = points[::stride]
    return (
        picked
        if picked.shape[0] and np.array_equal(picked[-1], points[-1])
        else np.vstack([picked, points[-1:]])
    )


def mpc_ground_path(result: Any) -> np.ndarray | None:
    """The MPC prediction's ground path: 8-state [x, ψ, θ, ẋ, ψ̇, θ̇, X0, Y0] → (X0, Y0);
    planar [θ, θ̇, x, ẋ] → (x, 0) (controllers.wipm state orders)."""
    X = getattr(result, "X_pred", None)
    if X is None:
        return None
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[0] < 2:
        return None
    spatial = bool(getattr(result, "spatial", X.shape[1] == 8))
    if spatial:
        return X[:, [wipm.SP_X0, wipm.SP_Y0]]
    return np.column_stack([X[:, wipm.PL_X], np.zeros(len(X))])


class _ControllerViews:
    """What the UI draws of a controller, rebuilt only when it holds a new plan or MPC result
    (compared by identity with `controller.plan` / `controller.last_mpc`)."""

    def __init__(self):
        self._controller: Any = None
        self._plan: Any = None
        self._mpc: Any = None
        self.plan_xy: np.ndarray | None = None
        self.mpc_pred_xy: np.ndarray | None = None

    def update(self, controller: Any) -> None:
        plan = getattr(controller, "plan", None)
        if controller is not self._controller or plan is not self._plan:
            self._plan = plan
            xy = controller.plan_xy() if callable(getattr(controller, "plan_xy", None)) else None
            self.plan_xy = _frozen_or_none(None if xy is None else decimated(np.asarray(xy)))
        result = getattr(controller, "last_mpc", None)
        if controller is not self._controller or result is not self._mpc:
            self._mpc = result
            self.mpc_pred_xy = _frozen_or_none(mpc_ground_path(result))
        self._controller = controller


def x_and_plan_m(controller: Any, t_s: float) -> tuple[float | None, ...]:
    """(path x, its plan's, world x, its plan's) [m] now and in the DDP plan at t_s, from the
    controller's public views `wipm_state()` and `plan_state_at(t_s)`. The path coordinate x
    (paper eq 3; spatial SP_X, planar PL_X) and the world x (spatial SP_X0; planar PL_X, which
    is world x): plots compare the robot and its plan in one frame."""
    wipm_state = getattr(controller, "wipm_state", None)
    if not callable(wipm_state):
        return None, None, None, None
    x_now = np.asarray(wipm_state(), dtype=float)
    spatial = len(x_now) == 8
    plan_at = getattr(controller, "plan_state_at", None)
    plan = plan_at(t_s) if callable(plan_at) else None
    return tuple(
        v
        for index in ((wipm.SP_X, wipm.SP_X0) if spatial else (wipm.PL_X, wipm.PL_X))
        for v in (_finite(x_now[index]), None if plan is None else _finite(plan[index]))
    )


class SnapshotPublisher:
    """Calls subscribers with the latest snapshot at `hz` from its own thread, when it changed.
    Decouples viewers from the producer: a slow callback delays only the next publication."""

    def __init__(self, get_snapshot: Callable[[], Any], hz: float = 60.0):
        self._get = get_snapshot
        self._period_s = 1.0 / hz
        self._subscribers: list[SnapshotCallback] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def subscribe(self, callback: SnapshotCallback) -> Callable[[], None]:
        with self._lock:
            self._subscribers.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subscribers:
                    self._subscribers.remove(callback)

        return unsubscribe

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run, name="snapshot-publisher", daemon=True
            )
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _run(self) -> None:
        last_seq = -1
        next_t = time.perf_counter()
        while not self._stop.is_set():
            snap = self._get()
            if snap.seq != last_seq:
                last_seq = snap.seq
                with self._lock:
                    subscribers = list(self._subscribers)
                for callback in subscribers:
                    try:
                        callback(snap)
                    except Exception:  # noqa: BLE001 — one bad viewer must not stop the others
                        log.exception("snapshot subscriber %r failed", callback)
            next_t += self._period_s
            delay = next_t - time.perf_counter()
            if delay < 0:
                next_t = time.perf_counter()  # late: don't burst to catch up
            else:
                self._stop.wait(delay)


class SimLoop:
    """One sim + controller at 1 kHz, paced to real time × speed. See the module docstring."""

    def __init__(
        self,
        robot: Robot,
        controller_factory: ControllerFactory = make_controller,
        backend_kind: str = "sim",
        scenario: str | Scenario | None = None,
        recorder: Any | None = None,
        controller_kind: str = "hierarchical",
        publish_hz: float = 60.0,
        drive_timeout_s: float | None = DRIVE_TIMEOUT_S,
    ):
        self._robot = robot
        self._factory = controller_factory
        self._backend_kind = backend_kind
        if isinstance(scenario, str):
            scenario = load_scenario(robot.name, scenario)
        self._scenario: Scenario | None = scenario
        self._recorder = recorder
        self._owns_recorder = False  # True once rotated: the loop opened it, the loop closes it
        self._drive_timeout_s = drive_timeout_s
        self._drive_deadline_s = math.inf
        self._drive_timeouts = 0
        self._scene_version = 0
        self._views = _ControllerViews()
        self._mailbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._publisher = SnapshotPublisher(self.snapshot, publish_hz)
        self._wake = threading.Condition()

        backend = _sim_backend(backend_kind, robot)
        self._main = _SimRig(
            backend, self._scenario_controller(robot, controller_kind, scenario), controller_kind
        )
        self._ghost: _SimRig | None = None
        self._fall = FallDetector(robot)
        self._cup = CupWatch(robot.mj_model)
        self._tau_limit_nm = _frozen(robot.torque_limits_nm)
        self._targets = self._initial_targets()
        self._pushes: list[_Push] = []
        self._scheduled_pushes: list[Any] = []  # server.scenarios.Push, by t_s
        self._paused = False
        self._pending_steps = 0
        self._fallen = False
        self._pacer = _Pacer()
        self._rate = _RateMeter()
        self._tick_us: deque[float] = deque(maxlen=TICK_WINDOW)
        self._tick_us_p50 = 0.0
        self._tick_count = 0
        self._rejected = 0
        self._accepted = 0
        self._last_rejection: str | None = None
        self._seq = 0
        self._next_record_t_s = 0.0
        self._diag_extra: dict[str, Any] = {}
        self._reset_rig_state()
        self._snapshot = self._make_snapshot()

    # --- public API -------------------------------------------------------------------
    @property
    def robot(self) -> Robot:
        return self._robot

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def speed(self) -> float:
        return self._pacer.speed

    @property
    def scenario(self) -> Scenario | None:
        return self._scenario

    @property
    def recorder(self) -> Any | None:
        """The current recorder (a scenario switch opens a new file)."""
        return self._recorder

    def start(self) -> None:
        if self._threads:
            return
        self._stop.clear()
        self._threads = [threading.Thread(target=self._run, name="sim-loop", daemon=True)]
        self._threads[0].start()
        self._publisher.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for thread in self._threads:
            thread.join(timeout_s)
        self._threads = []
        self._publisher.stop(timeout_s)
        if self._owns_recorder and self._recorder is not None:
            self._recorder.close()

    def submit(self, cmd: cmds.Command) -> None:
        """Queue a command for the loop (thread-safe, never blocks, never raises)."""
        self._mailbox.put(cmd)
        with self._wake:
            self._wake.notify_all()

    def snapshot(self) -> Snapshot:
        return self._snapshot  # a reference swap is atomic: readers never see a torn snapshot

    def subscribe(self, callback: SnapshotCallback) -> Callable[[], None]:
        """callback(snapshot) from the publisher thread on every new snapshot, at publish_hz.
        Keep it short (hand the data to your own thread if needed). Returns `unsubscribe`."""
        return self._publisher.subscribe(callback)

    # --- loop thread ------------------------------------------------------------------
    def _run(self) -> None:
        self._pacer.reanchor(self._main.backend.t_s)
        while not self._stop.is_set():
            try:
                self._iterate()
            except Exception as exc:  # noqa: BLE001 — keep the thread (and the API) alive
                log.exception("sim loop iteration failed; pausing")
                self._paused, self._pending_steps = True, 0
                self._diag_extra["loop_error"] = f"{type(exc).__name__}: {exc}"
                self._publish_snapshot()

    def _iterate(self) -> None:
        """Drain the mailbox, then one tick (paced), one pending single step, or an idle wait."""
        changed = self._drain()
        changed = self._expire_drive() or changed
        if self._paused and self._pending_steps == 0:
            if changed:
                self._publish_snapshot()
            self._idle_wait()
            return
        self._tick()
        if self._pending_steps > 0:
            self._pending_steps -= 1
            if self._pending_steps == 0:
                self._publish_snapshot()
            return  # single steps run as fast as they compute
        self._pacer.wait(self._main.backend.t_s)

    def _idle_wait(self) -> None:
        with self._wake:
            if self._mailbox.empty() and not self._stop.is_set():
                self._wake.wait(0.05)

    def _tick(self) -> None:
        t0 = time.perf_counter()
        main = self._main
        t_s = main.backend.t_s
        self._apply_pushes(t_s)
        try:
            self._step_rig(main)
        except BackendError as exc:  # MuJoCo diverged: stop, keep the evidence, wait for reset
            self._paused, self._pending_steps, self._fallen = True, 0, True
            self._diag_extra["sim_error"] = str(exc)
            log.warning("sim loop paused: %s", exc)
        if self._ghost is not None:
            try:
                self._step_rig(self._ghost)
            except BackendError as exc:
                self._ghost = None
                self._diag_extra["ghost_error"] = str(exc)
        self._tick_us.append((time.perf_counter() - t0) * 1e6)
        self._tick_count += 1
        self._rate.add(main.backend.t_s)
        if self._tick_count % SNAPSHOT_EVERY_TICKS == 0:
            self._fallen = self._fallen or self._fall.fallen(main.backend.data)
            self._cup.observe(main.backend.data)
            self._publish_snapshot()
        self._maybe_record()

    def _step_rig(self, rig: _SimRig) -> None:
        state = rig.backend.read()
        try:
            out = rig.controller.step(state, self._targets)
            tau = np.asarray(out.tau, dtype=float)
            if tau.shape != (self._robot.mj_model.nu,) or not np.isfinite(tau).all():
                raise ValueError(f"controller returned tau {tau!r}")
        except Exception as exc:  # noqa: BLE001 — step must never kill the loop: zero torque
            tau = np.zeros(self._robot.mj_model.nu)
            out = ControlOutput(tau, {"controller_error": f"{type(exc).__name__}: {exc}"})
        rig.last_output = out
        rig.last_tau = np.clip(tau, -self._tau_limit_nm, self._tau_limit_nm)
        rig.backend.write(rig.last_tau)
        rig.backend.step()

    def _apply_pushes(self, t_s: float) -> None:
        while self._scheduled_pushes and self._scheduled_pushes[0].t_s <= t_s + 1e-9:
            p = self._scheduled_pushes.pop(0)  # the scenario's pushes fire in sessions too
            self._start_push(p.body, np.asarray(p.force_n, float), p.duration_s)
        if not self._pushes:
            return
        forces: dict[str, np.ndarray] = {p.body: np.zeros(3) for p in self._pushes}
        active = [p for p in self._pushes if t_s < p.t_end_s]
        for p in active:
            forces[p.body] = forces[p.body] + p.force_world_n
        for body, force in forces.items():
            for rig in self._rigs():
                rig.backend.apply_force(body, force)
        self._pushes = active

    def _start_push(self, body: str, force_world_n: np.ndarray, duration_s: float) -> None:
        t_end = self._main.backend.t_s + duration_s
        self._pushes.append(_Push(body, force_world_n, t_end))

    def _rigs(self) -> list[_SimRig]:
        return [self._main] + ([self._ghost] if self._ghost is not None else [])

    # --- commands ---------------------------------------------------------------------
    def _drain(self) -> bool:
        return drain_mailbox(self._mailbox, self._handle)

    def _handle(self, cmd: Any) -> None:
        handler = self._handlers().get(type(cmd))
        reason = None
        try:
            if handler is None:
                what = (
                    "not supported by the live loop"
                    if isinstance(cmd, cmds._Command)
                    else "not a server.commands command"
                )
                raise CommandRejectedError(f"{type(cmd).__name__}: {what}")
            handler(cmd)
            self._accepted += 1
        except CommandRejectedError as exc:
            reason = str(exc)
        except Exception as exc:  # noqa: BLE001 — a command must never kill the loop
            reason = f"{type(exc).__name__}: {exc}"
            log.exception("command %r failed", cmd)
        if reason is not None:
            self._rejected += 1
            self._last_rejection = reason
        self._record_command(cmd, reason)

    def _handlers(self) -> dict[type, Callable[[Any], None]]:
        return {
            cmds.SetTask: self._on_set_task,
            cmds.SetGoal: self._on_set_goal,
            cmds.SetEeTarget: self._on_set_ee_target,
            cmds.SetGaze: self._on_set_gaze,
            cmds.SetDrive: self._on_set_drive,
            cmds.ClearDrive: self._on_clear_drive,
            cmds.SetMpc: self._on_set_mpc,
            cmds.Reset: lambda cmd: self._reset(),
            cmds.Pause: lambda cmd: self._set_paused(True),
            cmds.Resume: lambda cmd: self._set_paused(False),
            cmds.Step: self._on_step,
            cmds.SetSpeed: self._on_set_speed,
            cmds.Push: self._on_push,
            cmds.SetController: self._on_set_controller,
            cmds.SetCompare: self._on_set_compare,
            cmds.LoadScenario: self._on_load_scenario,
        }

    def _on_set_task(self, cmd: cmds.SetTask) -> None:
        params = self._main.controller.task_params
        if cmd.name not in params:
            raise CommandRejectedError(f"unknown task {cmd.name!r}; known: {', '.join(params)}")
        old = params[cmd.name]
        params[cmd.name] = TaskParams(
            weight=old.weight if cmd.weight is None else cmd.weight,
            kp=old.kp if cmd.kp is None else cmd.kp,
            kv=old.kv if cmd.kv is None else cmd.kv,
            enabled=old.enabled if cmd.enabled is None else cmd.enabled,
        )

    def _on_set_goal(self, cmd: cmds.SetGoal) -> None:
        self._targets.goal = Goal(cmd.x, cmd.y, cmd.heading)  # a new object: the controller replans
        self._targets.drive = None  # the goal drives the wheels again
        self._drive_deadline_s = math.inf

    def _on_set_ee_target(self, cmd: cmds.SetEeTarget) -> None:
        known = dict(self._robot.frames.get("end_effectors", {}))
        if cmd.name not in known:
            raise CommandRejectedError(
                f"unknown end-effector {cmd.name!r}; known: {', '.join(known)}"
            )
        self._targets.ee[cmd.name] = PoseTarget(np.array(cmd.position), rpy_to_matrix(cmd.rpy))

    def _on_set_gaze(self, cmd: cmds.SetGaze) -> None:
        if not self._robot.frames.get("gaze_site"):
            raise CommandRejectedError(f"{self._robot.name} has no gaze site")
        self._targets.gaze_point_world_m = np.array(cmd.point)

    def _on_set_drive(self, cmd: cmds.SetDrive) -> None:
        self._targets.drive = Drive(cmd.v, cmd.omega)
        moving = cmd.v != 0.0 or cmd.omega != 0.0
        timeout_s = self._drive_timeout_s
        expires = moving and timeout_s is not None
        self._drive_deadline_s = (
            time.perf_counter() + timeout_s if expires and timeout_s is not None else math.inf
        )

    def _on_clear_drive(self, cmd: cmds.ClearDrive) -> None:
        self._targets.drive = None if self._targets.goal is not None else Drive()
        self._drive_deadline_s = math.inf

    def _expire_drive(self) -> bool:
        """A non-zero drive not refreshed within drive_timeout_s: balanced stop (Drive(0, 0))."""
        if time.perf_counter() <= self._drive_deadline_s:
            return False
        self._drive_deadline_s = math.inf
        self._targets.drive = Drive(0.0, 0.0)
        self._drive_timeouts += 1
        if self._recorder is not None:
            self._recorder.record_command(
                self._main.backend.t_s,
                {"type": "set_drive", "v": 0.0, "omega": 0.0, "source": "drive_timeout"},
                None,
            )
        return True

    def _on_set_mpc(self, cmd: cmds.SetMpc) -> None:
        """Checks every value against the current one (name, scalar vs array, length) before
        writing any, so a command applies whole or not at all."""
        mpc = getattr(self._main.controller, "mpc_params", None)
        if mpc is None:
            raise CommandRejectedError(f"the {self._main.kind} controller has no MPC parameters")
        updates: dict[str, Any] = dict(cmd.weights)
        if "dt" in updates:  # the MPC's step is its 10 ms period and the plan's Δt
            raise CommandRejectedError("dt is fixed by the MPC period; not tunable")
        if cmd.horizon_steps is not None:
            updates["horizon_steps"] = cmd.horizon_steps
        converted = {name: _mpc_value(mpc, name, value) for name, value in updates.items()}
        for name, value in converted.items():
            setattr(mpc, name, value)

    def _on_step(self, cmd: cmds.Step) -> None:
        self._set_paused(True)
        self._pending_steps += cmd.n

    def _on_set_speed(self, cmd: cmds.SetSpeed) -> None:
        self._pacer.speed = cmd.factor
        self._pacer.reanchor(self._main.backend.t_s)
        self._rate.clear()

    def _on_push(self, cmd: cmds.Push) -> None:
        if mujoco.mj_name2id(self._robot.mj_model, mujoco.mjtObj.mjOBJ_BODY, cmd.body) < 0:
            raise CommandRejectedError(f"no body {cmd.body!r} in {self._robot.name}")
        self._start_push(cmd.body, np.array(cmd.force), cmd.duration_s)

    def _on_set_controller(self, cmd: cmds.SetController) -> None:
        if cmd.kind == self._main.kind:
            return
        controller = self._new_controller(cmd.kind)
        old_params = self._main.controller.task_params
        for name, params in old_params.items():  # keep tuned values for tasks both share
            if name in controller.task_params:
                controller.task_params[name] = dataclasses.replace(params)
        controller.reset(self._main.backend.read(), self._targets)
        self._main = _SimRig(self._main.backend, controller, cmd.kind)

    def _on_set_compare(self, cmd: cmds.SetCompare) -> None:
        if not cmd.enabled:
            self._ghost = None
            return
        if self._ghost is not None:
            return
        controller = self._new_controller("decoupled")
        backend = SimBackend(self._robot)
        _copy_state(self._main.backend.data, backend.data, self._robot.mj_model)
        controller.reset(backend.read(), self._targets)
        self._ghost = _SimRig(backend, controller, "decoupled")

    def _on_load_scenario(self, cmd: cmds.LoadScenario) -> None:
        """Rebuild robot, backend and controller (same kind) for another robot / scenario; the
        pause state and the speed stay, compare mode is rebuilt on the new robot."""
        robot, scenario = _load_robot_scenario(cmd.robot, cmd.scenario)
        try:
            controller = self._scenario_controller(robot, self._main.kind, scenario)
            backend = _sim_backend(self._backend_kind, robot)
        except (ControllerUnavailableError, BackendError) as exc:
            raise CommandRejectedError(f"load_scenario {cmd.robot}/{cmd.scenario}: {exc}") from exc
        compare = self._ghost is not None
        self._robot, self._scenario, self._ghost = robot, scenario, None
        self._main = _SimRig(backend, controller, self._main.kind)
        self._fall = FallDetector(robot)
        self._cup = CupWatch(robot.mj_model)
        self._tau_limit_nm = _frozen(robot.torque_limits_nm)
        self._targets = self._initial_targets()
        self._drive_deadline_s = math.inf
        self._reset_rig_state()
        self._rotate_recorder()
        self._scene_version += 1
        if compare:
            self._on_set_compare(cmds.SetCompare(enabled=True))
        self._pacer.reanchor(backend.t_s)
        self._rate.clear()

    def _rotate_recorder(self) -> None:
        """A new session file for the new robot (its qpos has another length). Only a recorder
        with `open_session` and a `path` (server.recording.Recorder) is rotated."""
        old = self._recorder
        open_session = getattr(type(old), "open_session", None)
        path = getattr(old, "path", None)
        if old is None or open_session is None or path is None:
            return
        robot, scenario = self._robot, self._scenario
        self._recorder = open_session(
            robot.name,
            None if scenario is None else scenario.name,
            Path(path).parent,
            tray=robot.scene.tray,
            cup=robot.scene.cup,
            controller=self._main.kind,
        )
        old.close()
        self._owns_recorder = True

    def _new_controller(self, kind: str) -> Controller:
        try:
            return self._scenario_controller(self._robot, kind, self._scenario)
        except ControllerUnavailableError as exc:
            raise CommandRejectedError(str(exc)) from exc

    def _scenario_controller(
        self, robot: Robot, kind: str, scenario: Scenario | None
    ) -> Controller:
        """A controller of the factory with the scenario's task settings."""
        controller = self._factory(robot, kind)
        if scenario is not None:
            scenario.apply_tasks(controller)
        return controller

    def _set_paused(self, paused: bool) -> None:
        if not paused:
            self._pending_steps = 0
            self._pacer.reanchor(self._main.backend.t_s)
            self._rate.clear()
        self._paused = paused

    def _reset(self) -> None:
        self._main.backend.reset()
        self._targets = self._initial_targets()
        self._drive_deadline_s = math.inf
        self._reset_rig_state()
        if self._ghost is not None:
            _copy_state(self._main.backend.data, self._ghost.backend.data, self._robot.mj_model)
            self._ghost.controller.reset(self._ghost.backend.read(), self._targets)
        self._pacer.reanchor(self._main.backend.t_s)
        self._rate.clear()

    def _reset_rig_state(self) -> None:
        """Back to t=0 bookkeeping and a controller replan (controller.reset) from the state."""
        self._pushes = []
        pushes = self._scenario.pushes if self._scenario is not None else ()
        self._scheduled_pushes = sorted(pushes, key=lambda p: p.t_s)
        self._fallen = False
        self._cup.reset()
        self._pending_steps = 0
        self._diag_extra = {}
        self._next_record_t_s = 0.0
        self._main.last_output = None
        self._main.last_tau = None
        self._main.controller.reset(self._main.backend.read(), self._targets)

    def _initial_targets(self) -> Targets:
        if self._scenario is None:
            return Targets(drive=Drive())  # no scenario: hold position
        goal = self._scenario.goal
        return Targets(goal=Goal(goal.x_m, goal.y_m, goal.heading_rad, goal.mean_speed_mps))

    # --- snapshots, publishing, recording --------------------------------------------
    def _publish_snapshot(self) -> None:
        self._snapshot = self._make_snapshot()

    def _make_snapshot(self) -> Snapshot:
        data = self._main.backend.data
        controller = self._main.controller
        self._seq += 1
        self._views.update(controller)
        x_m, x_plan_m, x_world_m, x_plan_world_m = x_and_plan_m(controller, float(data.time))
        diagnostics = dict(self._main.last_output.diagnostics) if self._main.last_output else {}
        diagnostics.update(self._diag_extra)
        if self._ghost is not None and self._ghost.last_output is not None:
            diagnostics["ghost"] = self._ghost.last_output.diagnostics
        return Snapshot(
            seq=self._seq,
            t_s=float(data.time),
            qpos=_frozen(data.qpos),
            qvel=_frozen(data.qvel),
            paused=self._paused,
            speed=self._pacer.speed,
            realtime_factor=0.0 if self._paused else self._rate.factor(),
            tick_us_p50=self._tick_us_median(),
            fallen=self._fallen,
            targets=self._targets_summary(),
            task_params={
                k: dataclasses.asdict(v) for k, v in self._main.controller.task_params.items()
            },
            mpc_params=_mpc_dict(getattr(self._main.controller, "mpc_params", None)),
            diagnostics=jsonable(diagnostics),
            ghost_qpos=None if self._ghost is None else _frozen(self._ghost.backend.data.qpos),
            rejected_commands=self._rejected,
            robot=self._robot.name,
            controller_kind=self._main.kind,
            compare=self._ghost is not None,
            tick_count=self._tick_count,
            overruns=self._pacer.overruns,
            accepted_commands=self._accepted,
            last_rejection=self._last_rejection,
            scenario=None if self._scenario is None else self._scenario.name,
            scene_version=self._scene_version,
            plan_xy=self._views.plan_xy,
            mpc_pred_xy=self._views.mpc_pred_xy,
            x_m=x_m,
            x_plan_m=x_plan_m,
            x_world_m=x_world_m,
            x_plan_world_m=x_plan_world_m,
            pushes_world_n=tuple((p.body, _float3(p.force_world_n)) for p in self._pushes),
            tau_nm=_frozen_or_none(self._main.last_tau),
            tau_limit_nm=self._tau_limit_nm,
            com_world_m=_frozen(self._fall.com_world_m(data)),
            cup_on_tray=self._cup.on_tray,
            drive_timeouts=self._drive_timeouts,
            drive_timeout_s=self._drive_timeout_s,
        )

    def _tick_us_median(self) -> float:
        """Recomputed every 50 snapshots (~0.4 s): a median of 1000 values costs ~30 µs."""
        if self._seq % 50 == 1 or self._tick_us_p50 == 0.0:
            self._tick_us_p50 = float(np.median(self._tick_us)) if self._tick_us else 0.0
        return self._tick_us_p50

    def _targets_summary(self) -> dict[str, Any]:
        t = self._targets
        return {
            "goal": None
            if t.goal is None
            else {"x": t.goal.x_m, "y": t.goal.y_m, "heading": t.goal.heading_rad},
            "drive": None
            if t.drive is None
            else {"v": t.drive.v_mps, "omega": t.drive.omega_radps},
            "ee": {
                name: {"position": p.position_m.tolist(), "rotation": p.rotation.tolist()}
                for name, p in t.ee.items()
            },
            "gaze": None if t.gaze_point_world_m is None else t.gaze_point_world_m.tolist(),
        }

    def _maybe_record(self) -> None:
        if self._recorder is None:
            return
        data = self._main.backend.data
        if data.time + 1e-9 < self._next_record_t_s:
            return
        # the recorder's own rate (`--record-rate`, up to the control rate) paces it
        self._next_record_t_s = data.time + 1.0 / getattr(self._recorder, "rate_hz", RECORD_HZ)
        self._recorder.record_state(float(data.time), data.qpos, data.qvel, self._main.last_tau)
        diag = dict(self._main.last_output.diagnostics) if self._main.last_output else {}
        diag.update(self._diag_extra)
        diag["drive_timeouts"] = self._drive_timeouts
        if self._cup.active:
            diag["cup_on_tray"] = self._cup.on_tray
        self._recorder.record_diagnostics(float(data.time), jsonable(diag))

    def _record_command(self, cmd: Any, reason: str | None) -> None:
        if self._recorder is None:
            return
        if isinstance(cmd, cmds._Command):
            payload = cmds.command_to_dict(cmd)
        else:
            payload = {"type": repr(cmd)}
        self._recorder.record_command(self._main.backend.t_s, payload, reason)


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=float)
    out.flags.writeable = False
    return out


def _frozen_or_none(array: np.ndarray | None) -> np.ndarray | None:
    return None if array is None else _frozen(array)


def _finite(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _load_robot_scenario(
    robot_name: str, scenario_name: str | None
) -> tuple[Robot, Scenario | None]:
    """The robot (with the scenario's scene options) and scenario a LoadScenario names."""
    robots = list_robots()
    if robot_name not in robots:
        raise CommandRejectedError(f"unknown robot {robot_name!r}; known: {', '.join(robots)}")
    known = list_scenarios(robot_name)
    if scenario_name is not None and scenario_name not in known:
        raise CommandRejectedError(
            f"unknown scenario {scenario_name!r} of {robot_name}; known: "
            f"{', '.join(known) or '(none)'}"
        )
    try:
        if scenario_name is None:
            return load_robot(robot_name), None
        scenario = load_scenario(robot_name, scenario_name)
        return load_robot(robot_name, tray=scenario.tray, cup=scenario.cup), scenario
    except (RobotError, ScenarioError) as exc:
        raise CommandRejectedError(f"load_scenario {robot_name}/{scenario_name}: {exc}") from exc


def _copy_state(src: mujoco.MjData, dst: mujoco.MjData, model: mujoco.MjModel) -> None:
    dst.time = src.time
    dst.qpos[:] = src.qpos
    dst.qvel[:] = src.qvel
    dst.act[:] = src.act
    mujoco.mj_forward(model, dst)


def _mpc_value(mpc: Any, name: str, value: Any) -> Any:
    """`value` in the type and shape of `mpc.<name>`, or CommandRejectedError saying why."""
    if name.startswith("_") or not hasattr(mpc, name):
        raise CommandRejectedError(
            f"unknown MPC parameter {name!r}; known: {', '.join(_mpc_dict(mpc))}"
        )
    current = getattr(mpc, name)
    if isinstance(current, np.ndarray):
        new = np.asarray(value, dtype=float)
        if new.ndim == 0 and current.ndim == 1:
            new = np.full(current.shape, float(new))  # a scalar sets every entry
        if new.shape != current.shape:
            raise CommandRejectedError(
                f"MPC {name}: shape {list(new.shape)} != {list(current.shape)} (value {value!r})"
            )
        return new
    if isinstance(value, list):
        raise CommandRejectedError(f"MPC {name} is a scalar; got {value!r}")
    if isinstance(current, bool) or not isinstance(current, (int, float)):
        raise CommandRejectedError(f"MPC {name} ({type(current).__name__}) is not tunable")
    return int(value) if isinstance(current, int) else float(value)


def _mpc_dict(mpc: Any) -> dict[str, Any]:
    if mpc is None:
        return {}
    if dataclasses.is_dataclass(mpc) and not isinstance(mpc, type):  # (an instance)
        return jsonable(dataclasses.asdict(mpc))
    return jsonable({k: v for k, v in vars(mpc).items() if not k.startswith("_")})


__all__ = [
    "CommandRejectedError",
    "ControllerUnavailableError",
    "FallDetector",
    "LoopError",
    "SimLoop",
    "SnapshotPublisher",
    "Snapshot",
    "decimated",
    "make_controller",
    "mpc_ground_path",
    "x_and_plan_m",
]


def _float3(v: np.ndarray) -> tuple[float, float, float]:
    x, y, z = v
    return float(x), float(y), float(z)


def drain_mailbox(mailbox: queue.Queue | queue.SimpleQueue, apply) -> bool:
    """Apply every queued command (between ticks); True when there was any."""
    changed = False
    while True:
        try:
            cmd = mailbox.get_nowait()
        except queue.Empty:
            return changed
        changed = True
        apply(cmd)
