"""`wheelie bridge`: the robot side of remote teleop (docs/protocol.md).

Runs on the robot's computer as two processes:

- this one, the *control process*: the controller at 1 kHz against a Backend (`sim`: the MuJoCo
  twin; `hardware`: real drivers, same interface) and the safety layer (server.safety) between
  the network and the controller. Its only I/O per tick: one non-blocking read of the record
  pipe and one memcpy of the telemetry frame into shared memory;
- the *I/O process* (server/bridge_io.py), spawned and re-spawned by this one: the Zenoh
  session, command decoding/validation, liveliness, the `config` queryable, and `status`
  (20 Hz) / `state` (100 Hz) built from the shared frame. It shares no GIL with the loop.

The watchdog and the lease stay here, on CLOCK_MONOTONIC (commands carry the child's receive
time on the same clock). The I/O process dying is an operator loss: balanced stop
(`io_lost`), then a fresh child; the robot stays latched until the leaseholder re-arms.

The 1 kHz loop is the bridge's own (`ControlLoop`), not server.loop.SimLoop: the bridge needs a
per-tick safety hook (watchdog, fall → zero torque) and deadline accounting that a viewer loop
with pause/speed does not have. Commands reuse `server.commands` validation (in the I/O child).

`wheelie bridge --router --zenoh-config config/zenoh/secure-router.json5` runs a bare Zenoh router
(the Python session in router mode) for multi-machine and secure setups.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import math
import os
import signal
import struct
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pinocchio as pin

from controllers.errors import ControllerError
from controllers.interface import PoseTarget, RobotState, Targets
from robots import Robot, RobotError, load_robot, quat_wxyz_to_matrix
from server import commands as sc
from server import protocol as proto
from server.backends import SimDivergedError, make_backend
from server.bridge_io import (
    CONTROL_REJECTS,
    DEFAULT_ENDPOINT,
    DEFAULT_ZENOH_CONFIG,
    IDENTITY_ADVISORY,
    PHASES,
    REPO,
    SCALARS,
    AliveRecord,
    CommandRecord,
    IoProcess,
    RecordReader,
    TelemetryFrame,
    TelemetryLayout,
    TelemetrySegment,
    TickProfile,
    zenoh_config,
)
from server.safety import SafetyParams, SafetySupervisor, apply_drive, apply_goal

__all__ = [
    "DEFAULT_ENDPOINT",
    "DEFAULT_ZENOH_CONFIG",
    "PHASES",
    "REPO",
    "BodyMetrics",
    "BridgeError",
    "ControlLoop",
    "IoSupervisor",
    "TickProfile",
    "zenoh_config",
]
DEFAULT_CONTROLLER = "controllers.hierarchical:HierarchicalController"
SCALARS_PACK = struct.Struct(f"<{len(SCALARS)}d")  # the frame's scalars, packed in place
FRAME_EVERY_TICKS = 100  # a telemetry frame at least this often, requested or not
RESYNC_SLOTS = 50  # this many ticks behind the schedule: resync (and the overrun policy acts)


class BridgeError(Exception):
    """Base of the bridge's errors (server package)."""


# --- body figures for status and fall detection ------------------------------------------------
class BodyMetrics:
    """x, y, heading ψ, forward speed, yaw rate and base pitch (w.r.t. the initial keyframe's
    base orientation, positive forward) from a RobotState in Pinocchio conventions.

    Called every 1 kHz tick (fall detection, the stopped test): scalar math on Python floats,
    a few µs, where 3×3 numpy products cost ~12 µs on Krang."""

    def __init__(self, robot: Robot):
        self.planar = not robot.has_free_root
        q0, _ = robot.mj_to_pin(robot.initial_qpos(), np.zeros(robot.mj_model.nv))
        self._q0 = q0
        self._pitch0 = float(q0[2]) if self.planar else 0.0
        self._R0 = None if self.planar else _rot_xyzw(q0[3:7]).tolist()

    def __call__(self, state: RobotState) -> dict[str, float]:
        q, v = state.q, state.v
        if self.planar:  # composite root: x, z, pitch (slides/hinge in world axes)
            return {
                "x": float(q[0]),
                "y": 0.0,
                "psi": 0.0,
                "v": float(v[0]),
                "omega": 0.0,
                "pitch": float(q[2]) - self._pitch0,
            }
        x_m, y_m, _, qx, qy, qz, qw = q[:7].tolist()
        R = _rot_rows(qx, qy, qz, qw)
        R0 = self._R0
        assert R0 is not None  # (set unless planar)
        # base rotation since the keyframe, world frame: R_rel = R R0ᵀ (only the entries used)
        r00, r10 = _dot(R[0], R0[0]), _dot(R[1], R0[0])
        r02, r12, r22 = _dot(R[0], R0[2]), _dot(R[1], R0[2]), _dot(R[2], R0[2])
        psi = math.atan2(r10, r00)
        c, s = math.cos(psi), math.sin(psi)
        pitch = math.atan2(c * r02 + s * r12, r22)  # heading · up_now vs up_now.z
        vx, vy, vz, wx, wy, wz = v[:6].tolist()
        v_fwd = c * (R[0][0] * vx + R[0][1] * vy + R[0][2] * vz) + s * (
            R[1][0] * vx + R[1][1] * vy + R[1][2] * vz
        )
        omega_z = R[2][0] * wx + R[2][1] * wy + R[2][2] * wz
        return {"x": x_m, "y": y_m, "psi": psi, "v": v_fwd, "omega": omega_z, "pitch": pitch}


def _rot_rows(x: float, y: float, z: float, w: float) -> tuple[tuple[float, ...], ...]:
    """Rotation matrix rows of a unit quaternion (x, y, z, w)."""
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _rot_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    return quat_wxyz_to_matrix(np.array([quat_xyzw[3], *quat_xyzw[:3]]))


# --- the 1 kHz loop ---------------------------------------------------------------------------
@dataclass
class LoopStats:
    ticks: int = 0
    deadline_misses: int = 0  # ticks that ended after their slot on the 1 kHz schedule
    deadline_misses_mpc: int = 0  # ... of which in a late streak begun by a tick running the MPC
    mpc_ticks: int = 0  # ticks in which the controller ran its MPC (if it says: t_last_mpc)
    max_late_us: float = 0.0
    resyncs: int = 0
    overruns: int = 0  # ticks whose own compute took longer than dt
    overrun_streak_max: int = 0
    overrun_stops: int = 0  # balanced stops the overrun policy asked for
    controller_errors: int = 0
    io_losses: int = 0  # times the I/O process went away (each one: balanced stop)
    tick_us: float = 0.0
    tick_us_max: float = 0.0
    max_applied_delay_s: float = 0.0  # largest one-way delay excess of an applied command
    last_seq: int | None = None  # seq of the command behind safety.last_rx_s (status echoes it)


@dataclass
class Latest:
    """The last tick's state, torques, metrics and diagnostics (in-process tests read it)."""

    state: RobotState | None = None
    tau_nm: np.ndarray | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)


class ControlLoop:
    """Controller against a Backend at 1/dt Hz; the safety supervisor picks its targets.

    Single-threaded by design: the loop thread alone touches the supervisor, the controller and
    the backend. Commands and token events come from `inbox` (the I/O child's record pipe,
    drained once per tick); a tick's figures go to `telemetry` (shared memory) when the I/O
    child asks for a frame (at its publish rates) and at least every 100 ticks.
    """

    def __init__(
        self,
        robot: Robot,
        backend,
        controller,
        safety: SafetySupervisor,
        fall_pitch_rad: float = 1.0,
        overrun_stop: bool = False,
        max_controller_errors: int = 50,
        telemetry: TelemetrySegment | None = None,
        cpus: list[int] | None = None,
        wait: str = "spin",
    ):
        if wait not in WAITS:
            raise BridgeError(f"unknown wait {wait!r}; known: {', '.join(WAITS)}")
        self.robot, self.backend, self.controller, self.safety = robot, backend, controller, safety
        self.wait = wait
        self.metrics = BodyMetrics(robot)
        self.fall_pitch_rad = fall_pitch_rad
        self.overrun_stop = overrun_stop  # docs/protocol.md "Deadline": on for real hardware
        self.max_controller_errors = max_controller_errors
        self.cpus = cpus  # the loop thread's CPU affinity (None: the process's)
        self.latest = Latest()
        self.stats = LoopStats()
        self.telemetry = telemetry
        self.profile = telemetry.profile if telemetry is not None else TickProfile()
        nu = robot.mj_model.nu
        self._frame = TelemetryFrame(
            telemetry.layout
            if telemetry is not None
            else TelemetryLayout(robot.pin_model.nq, robot.pin_model.nv, nu)
        )
        self._texts: tuple[str, ...] | None = None
        self._rejects_seen = -1
        self._frame_countdown = 0  # the first tick writes a frame
        self.inbox: RecordReader | None = None  # set by the main thread (IoSupervisor)
        self._overrun_streak = 0
        self._error_streak = 0
        self._late_streak_mpc: bool | None = None  # None: on schedule
        self._tick_mpc = math.nan
        self._last_tau = np.zeros(nu)
        self._reset_requested = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bridge-1khz", daemon=True)
        self._zero_tau = np.zeros(nu)

    def start(self) -> None:
        self._reset()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def drop_telemetry(self) -> None:
        """Let go of the telemetry segment and of its profile ring (views of its memory) before
        the segment closes: after `stop`."""
        self.telemetry = None
        del self.profile

    def request_reset(self) -> None:
        self._reset_requested = True  # done by the loop thread between ticks

    def _reset(self) -> None:
        self.backend.reset()
        self.controller.reset(self.backend.read(), self.safety.effective_targets())

    def _run(self) -> None:
        if self.cpus:
            os.sched_setaffinity(0, self.cpus)  # 0: this thread only (Linux)
        dt = self.backend.dt_s
        next_s = time.monotonic()
        while not self._stop.is_set():
            if self._reset_requested:
                self._reset_requested = False
                self._reset()
            start = time.perf_counter()
            self.tick()
            self._account(start, dt)
            next_s += dt
            late = time.monotonic() - next_s
            if late > 0:
                self._count_miss(late)
                if late > RESYNC_SLOTS * dt:  # hopelessly behind: start a fresh schedule
                    self._resync()
                    next_s = time.monotonic()
            else:
                self._late_streak_mpc = None  # on time: no late streak
                self._wait_until(next_s, -late)

    def _wait_until(self, deadline_s: float, remaining_s: float) -> None:
        """Until the next slot. "spin" keeps the core (and its caches) busy: on this 2-core VM a
        tick after a sleep runs ~1.6x slower than back to back (cold caches after the host
        parks the idle vCPU), spinning ~1.2x. "sleep" frees the core."""
        if self.wait == "sleep":
            time.sleep(remaining_s)
            return
        monotonic = time.monotonic
        while monotonic() < deadline_s:
            pass

    def _count_miss(self, late_s: float) -> None:
        """A late tick. Once behind, the following ticks stay late until the schedule is
        caught up: the whole late streak is attributed to the MPC when its first late tick ran
        the MPC (the MPC put the loop behind), to something else otherwise."""
        stats = self.stats
        stats.deadline_misses += 1
        stats.max_late_us = max(stats.max_late_us, late_s * 1e6)
        if self._late_streak_mpc is None:  # the streak starts here
            self._late_streak_mpc = self._tick_mpc == 1.0
        if self._late_streak_mpc:
            stats.deadline_misses_mpc += 1

    def _resync(self) -> None:
        """Sustained overrun: 50 ticks behind. A real robot's drivers held the previous torque
        meanwhile; with `overrun_stop` the supervisor brings the robot to a balanced stop."""
        self.stats.resyncs += 1
        if self.overrun_stop:
            before = self.safety.mode
            self.safety.on_overrun(time.monotonic())
            if self.safety.mode != before:
                self.stats.overrun_stops += 1

    def _account(self, start: float, dt: float) -> None:
        tick_s = time.perf_counter() - start
        stats = self.stats
        stats.ticks += 1
        stats.tick_us = tick_s * 1e6
        if stats.tick_us > stats.tick_us_max:
            stats.tick_us_max = stats.tick_us
        if tick_s > dt:
            stats.overruns += 1
            self._overrun_streak += 1
            if self._overrun_streak > stats.overrun_streak_max:
                stats.overrun_streak_max = self._overrun_streak
        else:
            self._overrun_streak = 0

    def tick(self) -> None:
        t0 = time.perf_counter()
        state = self.backend.read()
        t1 = time.perf_counter()
        now_s = time.monotonic()
        self.drain_inbox(now_s)
        t2 = time.perf_counter()
        metrics = self.metrics(state)
        safety = self.safety
        if abs(metrics["pitch"]) > self.fall_pitch_rad or not np.isfinite(state.q).all():
            safety.on_fall(now_s)
        safety.tick(now_s, metrics["v"], metrics["omega"])
        targets = safety.effective_targets()
        t3 = time.perf_counter()
        tau, diagnostics = self._control(state, targets, safety.zero_torque)
        t4 = time.perf_counter()
        self.backend.write(tau)
        try:
            self.backend.step()
        except SimDivergedError:
            safety.on_fall(now_s)
        t5 = time.perf_counter()
        telemetry = self.telemetry
        if telemetry is not None:
            self._frame_countdown -= 1
            if telemetry.request[0] or self._frame_countdown <= 0:  # asked for, or 10 Hz
                telemetry.request[0] = 0
                self._frame_countdown = FRAME_EVERY_TICKS
                self._write_telemetry(now_s, state, tau, metrics, diagnostics)
        t6 = time.perf_counter()
        self.profile.record(t0, t1, t2, t3, t4, t5, t6, self._tick_mpc)
        # outside the phases, as before the split: releasing the previous tick's diagnostics
        # (the controller's garbage) costs ~10 µs on Krang
        self.latest = Latest(state, tau, metrics, diagnostics)

    def _control(self, state: RobotState, targets: Targets, zero: bool):
        if zero:
            self._tick_mpc = 0.0
            return self._zero_tau, {}
        try:
            out = self.controller.step(state, targets)
            tau = np.asarray(out.tau, dtype=float)
        except Exception as exc:  # a controller must not raise; if it does, count and hold
            self._tick_mpc = math.nan
            return self._controller_failed(exc, state.t_s)
        self._tick_mpc = self._ran_mpc(state.t_s)
        self._error_streak = 0
        self._last_tau = tau
        return tau, out.diagnostics

    def _ran_mpc(self, t_s: float) -> float:
        """1.0 if the controller ran its MPC this tick (it stamps `t_last_mpc`), NaN if it does
        not say. For deadline attribution only (docs/protocol.md `deadline_misses_mpc`)."""
        t_last = getattr(self.controller, "t_last_mpc", None)
        if t_last is None:
            return math.nan
        if t_last == t_s:
            self.stats.mpc_ticks += 1
            return 1.0
        return 0.0

    def _controller_failed(self, exc: Exception, t_s: float):
        """Hold the previous torque (what motor drivers do between commands) for a few ticks;
        a controller that keeps failing cannot balance the robot: zero torque, `fallen`."""
        self.stats.controller_errors += 1
        self._error_streak += 1
        if self._error_streak >= self.max_controller_errors:
            self.safety.on_fall(time.monotonic(), reason="controller_failed")
            return self._zero_tau, {"error": repr(exc)[:200]}
        return self._last_tau, {"error": repr(exc)[:200], "held_previous_tau": True}

    # --- inputs: the I/O child's records ------------------------------------------------------
    def drain_inbox(self, now_s: float) -> None:
        """Apply every record waiting in the pipe (none most ticks). EOF: the I/O process is
        gone, so is every operator's link: balanced stop (`io_lost`)."""
        inbox = self.inbox
        if inbox is None:
            return
        for rec in inbox.drain():
            if isinstance(rec, CommandRecord):
                self.on_command(rec)
            elif isinstance(rec, AliveRecord):
                self.safety.on_liveliness(rec.operator, rec.alive, rec.rx_s)
        if inbox.eof:
            self.stats.io_losses += 1
            self.safety.on_io_lost(now_s)
            self.inbox = None  # the main thread sees it and spawns a fresh child

    def on_command(self, rec: CommandRecord) -> None:
        """Judge one validated command on the bridge's clock (its receive time in the child)."""
        safety = self.safety
        decision = safety.on_command(
            rec.kind, rec.operator, rec.seq, rec.t_sender_s, rec.rx_s, apply=_applier(rec)
        )
        if not decision.accepted:
            return
        if rec.kind != "estop":  # an e-stop does not feed the watchdog (last_rx_s) either
            self.stats.last_seq = rec.seq
        lease = safety.lease_min_delay_s()
        if lease is not None:
            excess = rec.rx_s - rec.t_sender_s - lease
            self.stats.max_applied_delay_s = max(self.stats.max_applied_delay_s, excess)
        if rec.kind == "reset":
            self.request_reset()
        elif rec.kind == "tasks":
            self._apply_tasks(rec)

    def _apply_tasks(self, rec: CommandRecord) -> None:
        params = getattr(self.controller, "task_params", {})
        for i, name in enumerate(rec.names):
            if name not in params:
                self.safety.on_reject("unknown_task")
                continue
            values = rec.floats[4 * i : 4 * i + 4]
            changed = {
                attr: bool(value) if attr == "enabled" else value
                for attr, value in zip(("weight", "kp", "kv", "enabled"), values, strict=True)
                if not math.isnan(value)
            }
            params[name] = dataclasses.replace(params[name], **changed)

    # --- outputs: the shared telemetry frame --------------------------------------------------
    def _write_telemetry(
        self,
        now_s: float,
        state: RobotState,
        tau: np.ndarray,
        m: dict[str, float],
        d: dict[str, Any],
    ) -> None:
        """One struct pack + three array copies into the staging frame, one memcpy into the
        seqlock (~5 µs on Krang); the I/O child does the rest at the publish rates."""
        telemetry = self.telemetry
        assert telemetry is not None  # (called with one)
        s, st, frame = self.safety, self.stats, self._frame
        lay, f = frame.layout, frame.f
        SCALARS_PACK.pack_into(
            frame.raw.data,
            0,
            state.t_s,
            now_s,
            proto.MODE_CODES[s.mode],
            s.operator is not None,
            _number(s.last_rx_s),
            _number(s.stop_since_s),
            s.accepted,
            m["x"],
            m["y"],
            m["psi"],
            m["v"],
            m["omega"],
            m["pitch"],
            _number(d.get("theta")),
            _number(d.get("theta_ref")),
            _number(d.get("qp_status")),
            _number(d.get("qp_solve_us")),
            _number(d.get("mpc_solve_ms")),
            st.ticks,
            st.deadline_misses,
            st.deadline_misses_mpc,
            st.mpc_ticks,
            st.max_late_us,
            st.tick_us,
            st.tick_us_max,
            st.resyncs,
            st.overruns,
            st.overrun_streak_max,
            st.overrun_stops,
            st.controller_errors,
            st.max_applied_delay_s,
            st.io_losses,
            s.estop_count,
            _number(st.last_seq),
        )
        f[lay.q] = state.q
        f[lay.v] = state.v
        f[lay.tau] = tau
        if s.reject_count != self._rejects_seen:  # counters change rarely: copy on change
            self._rejects_seen = s.reject_count
            f[lay.rejects] = _reject_vector(s.rejected)
        texts = (s.operator or "", s.stop_reason, s.last_estop_by)
        if texts != self._texts:
            self._texts = texts
            for i, text in enumerate(texts):
                frame.set_text(i, text)
        telemetry.seqlock.write(frame.raw)


def _reject_vector(rejected) -> list[float]:
    out = dict.fromkeys(CONTROL_REJECTS, 0.0)
    for reason, n in rejected.items():
        key = reason if reason in out else "other"
        out[key] += n
    return list(out.values())


# --- the I/O process, from the control process's main thread ----------------------------------
class IoSupervisor:
    """Keeps one I/O child running. The loop thread owns the child's pipe; when it sees EOF it
    stops the robot and drops the pipe, and this (the main thread) spawns a fresh child."""

    def __init__(self, loop: ControlLoop, spec: dict[str, Any], attempts: int = 5):
        self.loop, self.spec, self.attempts = loop, spec, attempts
        self.io: IoProcess | None = None
        self.restarts = 0

    def start(self) -> bool:
        return self._spawn()

    def _spawn(self) -> bool:
        for _ in range(self.attempts):  # a port still held by a dying child: try again
            io = IoProcess({**self.spec, "io_restarts": self.restarts})
            if io.spawn():
                self.io = io
                self.loop.inbox = io.reader
                return True
            time.sleep(0.5)
        return False

    def supervise(self) -> None:
        """Called every ~0.1 s: respawn once the loop has handled the previous child's EOF."""
        if self.loop.inbox is not None or self.io is None:
            return
        self.io.kill()  # reaps it (already gone: the pipe hit EOF)
        rc = self.io.proc.returncode if self.io.proc else None
        self.restarts += 1
        print(
            f"wheelie bridge: I/O process exited (rc {rc}); balanced stop, respawning",
            file=sys.stderr,
            flush=True,
        )
        if not self._spawn():
            print(
                "wheelie bridge: I/O process failed to restart; robot held",
                file=sys.stderr,
                flush=True,
            )

    def stop(self) -> None:
        if self.io is not None:
            self.io.terminate()
            self.io = None


def _number(value: Any) -> float:
    if value is None:  # the common "not available": no exception on the 1 kHz path
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _applier(rec: CommandRecord) -> Callable[[Targets], Targets] | None:
    """How an accepted command changes the operator's targets (None: nothing to change)."""
    f = rec.floats
    if rec.kind == "drive":
        return apply_drive(f[0], f[1])
    if rec.kind == "goal":
        return apply_goal(f[0], f[1], None if math.isnan(f[2]) else f[2])
    if rec.kind == "ee-target":
        pose, name = PoseTarget(np.array(f[0:3]), _rpy_matrix(f[3:6])), rec.names[0]
        return lambda t: _with(t, ee={**t.ee, name: pose})
    if rec.kind == "gaze":
        point = np.array(f[0:3])
        return lambda t: _with(t, gaze_point_world_m=point)
    return None


def _with(targets: Targets, **changes) -> Targets:
    return replace(targets, **changes)


def _rpy_matrix(rpy) -> np.ndarray:
    return pin.rpy.rpyToMatrix(*rpy)


# --- wiring -----------------------------------------------------------------------------------
def load_controller(spec: str, robot: Robot):
    """`module:Class` → Class(robot). The default is the hierarchical controller (its MPC's
    spread solves on a worker thread, as in the app: `server.mpc_thread.give_worker`)."""
    module_name, _, class_name = spec.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise BridgeError(f"controller {spec!r} not importable: {exc}") from exc
    from server.mpc_thread import give_worker

    return give_worker(cls(robot))


def build_info(args, robot: Robot, dt_s: float) -> dict[str, Any]:
    return {
        "version": proto.PROTOCOL_VERSION,
        "robot": robot.name,
        "robot_id": args.robot_id,
        "backend": args.backend,
        "controller": args.controller,
        "dt_s": dt_s,
        "status_hz": args.status_hz,
        "state_hz": args.state_hz,
        "watchdog_ms": args.watchdog_ms,
        "fall_pitch_rad": args.fall_pitch_rad,
        "overrun_stop": args.overrun_stop,
        "nq": robot.pin_model.nq,
        "nv": robot.pin_model.nv,
        "actuators": robot.actuator_names,
        "torque_limits_nm": robot.torque_limits_nm.tolist(),
        "diag_names": list(proto.DIAG_NAMES),
        "modes": list(proto.MODES),
        "cmd_kinds": list(proto.CMD_KINDS),
        "limits": {"v_mps": sc.MAX_DRIVE_V_MPS, "omega_radps": sc.MAX_DRIVE_OMEGA_RADPS},
        "capabilities": {"reset": args.backend == "sim"},
    }


WAITS = ("spin", "sleep")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="krang")
    parser.add_argument("--robot-id", default="krang-01")
    parser.add_argument("--backend", default="sim", help="'sim' (MuJoCo twin) or 'hardware'")
    parser.add_argument("--zenoh-config", default=None, help="JSON5 profile (config/zenoh/)")
    parser.add_argument(
        "--listen",
        action="append",
        default=None,
        help=f"Zenoh endpoint to listen on (default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--connect", action="append", default=None, help="Zenoh endpoint to connect to (a router)"
    )
    parser.add_argument("--controller", default=DEFAULT_CONTROLLER, help="module:Class")
    parser.add_argument("--watchdog-ms", type=float, default=200.0)
    parser.add_argument("--max-delay-ms", type=float, default=100.0)
    parser.add_argument("--fall-pitch-rad", type=float, default=1.0)
    parser.add_argument(
        "--overrun-stop",
        choices=("auto", "on", "off"),
        default="auto",
        help="balanced stop when the loop falls 50 ticks behind its deadline "
        "(auto: on for hardware, off for the sim twin, whose time waits)",
    )
    parser.add_argument("--status-hz", type=float, default=20.0)
    parser.add_argument("--state-hz", type=float, default=100.0)
    parser.add_argument(
        "--control-cpus",
        default=None,
        type=_cpus,
        help="pin the 1 kHz loop thread to these CPUs, e.g. '1' or '2,3'",
    )
    parser.add_argument(
        "--io-cpus",
        default=None,
        type=_cpus,
        help="pin the I/O process (Zenoh, status/state) to these CPUs",
    )
    parser.add_argument(
        "--wait",
        choices=WAITS,
        default="spin",
        help="between ticks: spin (a core busy, steadier ticks) or sleep",
    )
    parser.add_argument("--no-tray", action="store_true")
    parser.add_argument("--duration-s", type=float, default=None, help="exit after this long")
    parser.add_argument(
        "--router",
        action="store_true",
        help="run only a Zenoh router with --zenoh-config (no robot)",
    )


def _cpus(text: str) -> list[int]:
    """`1`, `0,2`, `0-2,5` → sorted CPU numbers (the taskset/cpuset list syntax)."""
    cpus: set[int] = set()
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            first, _, last = part.partition("-")
            cpus.update(range(int(first), int(last or first) + 1))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"CPU list {text!r}: {exc}") from exc
    if not cpus:
        raise argparse.ArgumentTypeError(f"CPU list {text!r} is empty")
    return sorted(cpus)


def main(args: argparse.Namespace) -> int:
    if args.router:
        return _run_router(args)
    tray = False if args.no_tray else None
    try:
        robot = load_robot(args.robot, tray=tray)
        backend = make_backend(args.backend, robot)
        controller = load_controller(args.controller, robot)
    except (RobotError, ControllerError) as exc:  # a robot.toml the loader or limits reject
        print(f"wheelie bridge: {exc}", file=sys.stderr)
        return 2
    params = SafetyParams(watchdog_s=args.watchdog_ms / 1e3, max_delay_s=args.max_delay_ms / 1e3)
    overrun_stop = args.overrun_stop == "on" or (
        args.overrun_stop == "auto" and args.backend != "sim"
    )
    segment = TelemetrySegment.create(
        TelemetryLayout(robot.pin_model.nq, robot.pin_model.nv, robot.mj_model.nu)
    )
    loop = ControlLoop(
        robot,
        backend,
        controller,
        SafetySupervisor(params),
        args.fall_pitch_rad,
        overrun_stop=overrun_stop,
        telemetry=segment,
        cpus=args.control_cpus,
        wait=args.wait,
    )
    boot_id = uuid.uuid4().hex[:12]
    io = IoSupervisor(loop, io_spec(args, robot, backend.dt_s, tray, boot_id, segment))
    loop.start()
    try:
        if not io.start():
            raise BridgeError(
                f"the I/O process did not start (zenoh {args.listen or ''} "
                f"{args.connect or ''}); see its messages above"
            )
        child = io.io
        assert child is not None  # (started)
        print(
            f"wheelie bridge: {robot.name} as {args.robot_id}, boot {boot_id}, "
            f"zenoh {child.zid}, io pid {child.pid}, identity {child.identity}",
            flush=True,
        )
        if child.identity == IDENTITY_ADVISORY:
            print(
                "warning: identity is advisory with this Zenoh profile: any session that "
                "reaches the bridge may command under any operator name (development only; "
                "the secure profile binds names to credentials, docs/protocol.md)",
                file=sys.stderr,
                flush=True,
            )
        _wait(args.duration_s, io.supervise)
    finally:
        io.stop()
        loop.stop()
        loop.drop_telemetry()
        segment.close()
    return 0


def io_spec(
    args, robot: Robot, dt_s: float, tray: bool | None, boot_id: str, segment: TelemetrySegment
) -> dict[str, Any]:
    """What the I/O child needs (JSON on its stdin): keys, Zenoh profile, rates, the shared
    segment and its sizes, the robot (for the state frame's CoM) and the config answer."""
    return {
        "robot": robot.name,
        "tray": tray,
        "robot_id": args.robot_id,
        "zenoh_config": args.zenoh_config,
        "listen": args.listen,
        "connect": args.connect,
        "status_hz": args.status_hz,
        "state_hz": args.state_hz,
        "boot_id": boot_id,
        "cpus": args.io_cpus,
        "shm": segment.name,
        "sizes": [segment.layout.nq, segment.layout.nv, segment.layout.nu],
        "info": build_info(args, robot, dt_s),
    }


def _run_router(args: argparse.Namespace) -> int:
    import zenoh

    session = zenoh.open(zenoh_config(args.zenoh_config, mode="router", listen=args.listen))
    print(f"wheelie bridge --router: zenoh {session.zid()}", flush=True)
    _wait(args.duration_s)
    session.close()
    return 0


def _wait(duration_s: float | None, every_100ms: Callable[[], None] | None = None) -> None:
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    end_s = math.inf if duration_s is None else time.monotonic() + duration_s
    while not done.wait(min(0.1, max(0.0, end_s - time.monotonic()))):
        if time.monotonic() >= end_s:
            return
        if every_100ms is not None:
            every_100ms()


if __name__ == "__main__":
    from server.cli import main as cli_main

    sys.exit(cli_main(["bridge", *sys.argv[1:]]))
