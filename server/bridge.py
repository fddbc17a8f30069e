"""`wheelie bridge`: the robot side of remote teleop (docs/protocol.md).

Runs on the robot's computer: the controller at 1 kHz against a Backend (`sim`: the MuJoCo twin;
`hardware`: real drivers, same interface), the safety layer (server.safety) between the network
and the controller, and a Zenoh adapter that validates commands, publishes `status` (20 Hz) and
`state` (100 Hz), answers `config` queries and declares `wheelie/<id>/alive/bridge`.

The 1 kHz loop is the bridge's own (`ControlLoop`), not server.loop.SimLoop: the bridge needs a
per-tick safety hook (watchdog, fall → zero torque) and deadline accounting that a viewer loop
with pause/speed does not have. Commands reuse `server.commands` validation.

`wheelie bridge --router --zenoh-config config/zenoh/secure-router.json5` runs a bare Zenoh router
(the Python session in router mode) for multi-machine and secure setups.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import signal
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import zenoh

from controllers.interface import PoseTarget, RobotState, Targets
from robots import Robot, load_robot, quat_wxyz_to_matrix
from server import commands as sc
from server import protocol as proto
from server.backends import SimDivergedError, make_backend
from server.safety import SafetyParams, SafetySupervisor, apply_drive, apply_goal

REPO = Path(__file__).resolve().parent.parent
DEFAULT_ZENOH_CONFIG = REPO / "config" / "zenoh" / "default.json5"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_CONTROLLER = "controllers.hierarchical:HierarchicalController"
RESYNC_SLOTS = 50  # this many ticks behind the schedule: resync (and the overrun policy acts)


class BridgeError(Exception):
    """Base of the bridge's errors (server package)."""


# --- zenoh configuration ----------------------------------------------------------------------
def zenoh_config(path: str | Path | None, *, mode: str | None = None,
                 listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Config:
    """Load a JSON5 profile and override mode/endpoints (tests use free ports)."""
    config = zenoh.Config.from_file(str(path or DEFAULT_ZENOH_CONFIG))
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    return config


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
            return {"x": float(q[0]), "y": 0.0, "psi": 0.0, "v": float(v[0]), "omega": 0.0,
                    "pitch": float(q[2]) - self._pitch0}
        x_m, y_m, _, qx, qy, qz, qw = q[:7].tolist()
        R = _rot_rows(qx, qy, qz, qw)
        R0 = self._R0
        # base rotation since the keyframe, world frame: R_rel = R R0ᵀ (only the entries used)
        r00, r10 = _dot(R[0], R0[0]), _dot(R[1], R0[0])
        r02, r12, r22 = _dot(R[0], R0[2]), _dot(R[1], R0[2]), _dot(R[2], R0[2])
        psi = math.atan2(r10, r00)
        c, s = math.cos(psi), math.sin(psi)
        pitch = math.atan2(c * r02 + s * r12, r22)  # heading · up_now vs up_now.z
        vx, vy, vz, wx, wy, wz = v[:6].tolist()
        v_fwd = c * (R[0][0] * vx + R[0][1] * vy + R[0][2] * vz) + s * (
            R[1][0] * vx + R[1][1] * vy + R[1][2] * vz)
        omega_z = R[2][0] * wx + R[2][1] * wy + R[2][2] * wz
        return {"x": x_m, "y": y_m, "psi": psi, "v": v_fwd, "omega": omega_z, "pitch": pitch}


def _rot_rows(x: float, y: float, z: float, w: float) -> tuple[tuple[float, ...], ...]:
    """Rotation matrix rows of a unit quaternion (x, y, z, w)."""
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
            (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
            (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _rot_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    return quat_wxyz_to_matrix(np.array([quat_xyzw[3], *quat_xyzw[:3]]))


# --- the 1 kHz loop ---------------------------------------------------------------------------
@dataclass
class LoopStats:
    ticks: int = 0
    deadline_misses: int = 0  # ticks that ended after their slot on the 1 kHz schedule
    max_late_us: float = 0.0
    resyncs: int = 0
    overruns: int = 0  # ticks whose own compute took longer than dt
    overrun_streak_max: int = 0
    overrun_stops: int = 0  # balanced stops the overrun policy asked for
    controller_errors: int = 0
    tick_us: float = 0.0
    tick_us_max: float = 0.0


PHASES = ("read", "safety", "control", "step", "tick")  # tick = the whole of one tick


class TickProfile:
    """Where one tick's time goes: per-phase µs of the last `n` ticks in preallocated rings
    (written by the 1 kHz thread without allocating, summarised by the publisher at 20 Hz)."""

    def __init__(self, n: int = 1000):
        self._us = np.zeros((len(PHASES), n))
        self._n, self._i, self._filled = n, 0, 0

    def record(self, t0: float, t1: float, t2: float, t3: float, t4: float) -> None:
        """perf_counter stamps: start, after read, after safety, after control, after step."""
        i, us = self._i, self._us
        us[0, i] = (t1 - t0) * 1e6
        us[1, i] = (t2 - t1) * 1e6
        us[2, i] = (t3 - t2) * 1e6
        us[3, i] = (t4 - t3) * 1e6
        us[4, i] = (t4 - t0) * 1e6
        self._i = (i + 1) % self._n
        self._filled = min(self._filled + 1, self._n)

    def summary(self) -> dict[str, dict[str, float]]:
        window = self._us[:, : self._filled].copy()  # the loop keeps writing meanwhile
        if window.shape[1] == 0:
            return {}
        p50, p99 = np.percentile(window, [50, 99], axis=1)
        peak = window.max(axis=1)
        return {name: {"p50": round(float(p50[k]), 1), "p99": round(float(p99[k]), 1),
                       "max": round(float(peak[k]), 1)} for k, name in enumerate(PHASES)}


@dataclass
class Latest:
    """What the publishers read: the last tick's state, torques, metrics and diagnostics."""

    state: RobotState | None = None
    tau_nm: np.ndarray | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)


class ControlLoop:
    """Controller against a Backend at 1/dt Hz; the safety supervisor picks its targets.

    `lock` guards the supervisor and `latest`; zenoh callbacks take it for microseconds.
    """

    def __init__(self, robot: Robot, backend, controller, safety: SafetySupervisor,
                 fall_pitch_rad: float = 1.0, overrun_stop: bool = False,
                 max_controller_errors: int = 50):
        self.robot, self.backend, self.controller, self.safety = robot, backend, controller, safety
        self.metrics = BodyMetrics(robot)
        self.fall_pitch_rad = fall_pitch_rad
        self.overrun_stop = overrun_stop  # docs/protocol.md "Deadline": on for real hardware
        self.max_controller_errors = max_controller_errors
        self.lock = threading.Lock()
        self.latest = Latest()
        self.stats = LoopStats()
        self.profile = TickProfile()
        self._overrun_streak = 0
        self._error_streak = 0
        self._last_tau = np.zeros(robot.mj_model.nu)
        self._reset_requested = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bridge-1khz", daemon=True)
        self._zero_tau = np.zeros(robot.mj_model.nu)

    def start(self) -> None:
        self._reset()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def request_reset(self) -> None:
        self._reset_requested = True  # done by the loop thread between ticks

    def _reset(self) -> None:
        self.backend.reset()
        with self.lock:
            targets = self.safety.effective_targets()
        self.controller.reset(self.backend.read(), targets)

    def _run(self) -> None:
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
                self.stats.deadline_misses += 1
                self.stats.max_late_us = max(self.stats.max_late_us, late * 1e6)
                if late > RESYNC_SLOTS * dt:  # hopelessly behind: start a fresh schedule
                    self._resync()
                    next_s = time.monotonic()
            else:
                time.sleep(-late)

    def _resync(self) -> None:
        """Sustained overrun: 50 ticks behind. A real robot's drivers held the previous torque
        meanwhile; with `overrun_stop` the supervisor brings the robot to a balanced stop."""
        self.stats.resyncs += 1
        if self.overrun_stop:
            with self.lock:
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
        metrics = self.metrics(state)
        now_s = time.monotonic()
        with self.lock:
            if abs(metrics["pitch"]) > self.fall_pitch_rad or not np.isfinite(state.q).all():
                self.safety.on_fall(now_s)
            self.safety.tick(now_s, metrics["v"], metrics["omega"])
            targets = self.safety.effective_targets()
            zero = self.safety.zero_torque
        t2 = time.perf_counter()
        tau, diagnostics = self._control(state, targets, zero)
        t3 = time.perf_counter()
        self.backend.write(tau)
        try:
            self.backend.step()
        except SimDivergedError:
            with self.lock:
                self.safety.on_fall(now_s)
        t4 = time.perf_counter()
        self.profile.record(t0, t1, t2, t3, t4)
        latest = Latest(state, tau, metrics, diagnostics)
        with self.lock:
            self.latest = latest

    def _control(self, state: RobotState, targets: Targets, zero: bool):
        if zero:
            return self._zero_tau, {}
        try:
            out = self.controller.step(state, targets)
            tau = np.asarray(out.tau, dtype=float)
        except Exception as exc:  # a controller must not raise; if it does, count and hold
            return self._controller_failed(exc, state.t_s)
        self._error_streak = 0
        self._last_tau = tau
        return tau, out.diagnostics

    def _controller_failed(self, exc: Exception, t_s: float):
        """Hold the previous torque (what motor drivers do between commands) for a few ticks;
        a controller that keeps failing cannot balance the robot: zero torque, `fallen`."""
        self.stats.controller_errors += 1
        self._error_streak += 1
        if self._error_streak >= self.max_controller_errors:
            with self.lock:
                self.safety.on_fall(time.monotonic(), reason="controller_failed")
            return self._zero_tau, {"error": repr(exc)[:200]}
        return self._last_tau, {"error": repr(exc)[:200], "held_previous_tau": True}


# --- the Zenoh adapter ------------------------------------------------------------------------
class ZenohBridge:
    """Subscribers that validate and judge commands, publishers of status/state, the config
    queryable and the bridge's liveliness token."""

    def __init__(self, loop: ControlLoop, robot_id: str, session: zenoh.Session,
                 info: dict[str, Any], status_hz: float = 20.0, state_hz: float = 100.0):
        self.loop, self.session, self.keys = loop, session, proto.Keys(robot_id)
        self.info = info
        self.boot_id = uuid.uuid4().hex[:12]
        self.status_period_s, self.state_period_s = 1.0 / status_hz, 1.0 / state_hz
        self._pin_data = loop.robot.pin_model.createData()
        model = loop.robot.pin_model
        self._encoder = proto.StateEncoder(model.nq, model.nv, loop.robot.mj_model.nu)
        self._publish_us = {"publish_state": 0.0, "publish_status": 0.0}  # last, µs
        self._publish_us_max = dict(self._publish_us)
        self._seq = 0
        self._max_applied_delay_s = 0.0
        self._stop = threading.Event()
        self._entities: list[Any] = []
        self._thread = threading.Thread(target=self._publish_loop, name="bridge-pub", daemon=True)

    def start(self) -> None:
        s, k = self.session, self.keys
        drop = zenoh.CongestionControl.DROP
        self._status_pub = s.declare_publisher(k.status, congestion_control=drop)
        self._state_pub = s.declare_publisher(k.state, congestion_control=drop, express=True)
        self._entities += [
            s.liveliness().declare_subscriber(k.alive_operator_all, self._on_operator_token,
                                              history=True),
            s.declare_subscriber(k.cmd_all, self._on_command),
            s.declare_queryable(k.config, self._on_query),
            self._status_pub, self._state_pub,
        ]
        self._token = s.liveliness().declare_token(k.alive_bridge)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._token.undeclare()

    # --- inputs -------------------------------------------------------------------------------
    def _on_operator_token(self, sample: zenoh.Sample) -> None:
        try:
            name = self.keys.operator_of(str(sample.key_expr))
        except proto.ProtocolError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self.loop.lock:
            self.loop.safety.on_liveliness(name, alive, time.monotonic())

    def _on_command(self, sample: zenoh.Sample) -> None:
        now_s = time.monotonic()  # the bridge's clock, taken first: command age is ours
        safety = self.loop.safety
        try:
            kind = self.keys.cmd_kind_of(str(sample.key_expr))
            cmd = proto.decode_command(kind, sample.payload.to_bytes())
        except proto.ProtocolError as exc:
            with self.loop.lock:
                safety.on_reject(exc.reason)
            return
        env = cmd.envelope
        with self.loop.lock:
            delay_s = now_s - env.t
            decision = safety.on_command(kind, env.operator, env.seq, env.t, now_s,
                                         apply=_applier(cmd))
            if decision.accepted and self.loop.safety._lease is not None:
                excess = delay_s - self.loop.safety._lease.min_delay_s
                self._max_applied_delay_s = max(self._max_applied_delay_s, excess)
        if decision.accepted and kind == "reset":
            self.loop.request_reset()
        if decision.accepted and kind == "tasks":
            self._apply_tasks(cmd.body.tasks)  # type: ignore[union-attr]

    def _apply_tasks(self, tasks: list[sc.SetTask]) -> None:
        params = getattr(self.loop.controller, "task_params", {})
        with self.loop.lock:
            for task in tasks:
                if task.name not in params:
                    self.loop.safety.on_reject("unknown_task")
                    continue
                for name in ("weight", "kp", "kv", "enabled"):
                    value = getattr(task, name)
                    if value is not None:
                        setattr(params[task.name], name, value)

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.config, json.dumps({**self.info, "boot_id": self.boot_id}))

    # --- outputs ------------------------------------------------------------------------------
    def _publish_loop(self) -> None:
        next_state = next_status = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_state:
                next_state += self.state_period_s
                self._timed("publish_state", self._publish_state)
            if now >= next_status:
                next_status += self.status_period_s
                self._timed("publish_status", self._publish_status)
            time.sleep(max(0.0, min(next_state, next_status) - time.monotonic()))

    def _timed(self, name: str, publish) -> None:
        """The publisher runs in its own thread but shares the GIL with the 1 kHz loop."""
        start = time.perf_counter()
        publish()
        us = (time.perf_counter() - start) * 1e6
        self._publish_us[name] = us
        self._publish_us_max[name] = max(self._publish_us_max[name], us)

    def _publish_status(self) -> None:
        self._status_pub.put(proto.encode_status(self.status()))

    def status(self) -> dict[str, Any]:
        now_s = time.monotonic()
        loop, safety = self.loop, self.loop.safety
        with loop.lock:
            latest, age = loop.latest, safety.last_cmd_age_s(now_s)
            rejected = dict(safety.rejected)
            mode, operator, reason, since = (safety.mode, safety.operator, safety.stop_reason,
                                             safety.stop_since_s)
            accepted = safety.accepted
        m = latest.metrics
        stats = loop.stats
        return {
            "t": now_s, "t_sim": latest.state.t_s if latest.state else 0.0, "mode": mode,
            **{k: proto.finite_or_none(m.get(k, math.nan)) for k in
               ("x", "y", "psi", "v", "omega", "pitch")},
            "operator": operator,
            "last_cmd_age_ms": None if age is None else age * 1e3,
            "last_cmd_rx": None if age is None else now_s - age,
            "rejected": rejected, "rejected_total": sum(rejected.values()), "accepted": accepted,
            "stop_reason": reason, "stop_since": since, "boot_id": self.boot_id,
            "ticks": stats.ticks, "deadline_misses": stats.deadline_misses,
            "max_late_us": stats.max_late_us, "tick_us_max": stats.tick_us_max,
            "resyncs": stats.resyncs, "controller_errors": stats.controller_errors,
            "overruns": stats.overruns, "overrun_streak_max": stats.overrun_streak_max,
            "overrun_stops": stats.overrun_stops,
            "max_applied_delay_ms": self._max_applied_delay_s * 1e3,
            "tick_profile_us": {**loop.profile.summary(), **{
                name: {"last": round(us, 1), "max": round(self._publish_us_max[name], 1)}
                for name, us in self._publish_us.items()}},
        }

    def _publish_state(self) -> None:
        loop = self.loop
        with loop.lock:
            latest, mode = loop.latest, loop.safety.mode
            leased = loop.safety.operator is not None
            rejected_total = sum(loop.safety.rejected.values())
        if latest.state is None:
            return
        com = pin.centerOfMass(loop.robot.pin_model, self._pin_data, latest.state.q)
        self._seq += 1
        frame = self._frame(latest, mode, leased, rejected_total, com)
        self._state_pub.put(self._encoder.encode(frame))

    def _frame(self, latest: Latest, mode: str, leased: bool, rejected_total: int,
               com: np.ndarray) -> proto.StateFrame:
        m, d, stats = latest.metrics, latest.diagnostics, self.loop.stats
        values = {"theta_rad": d.get("theta"), "theta_ref_rad": d.get("theta_ref"),
                  "pitch_rad": m["pitch"], "psi_rad": m["psi"], "v_mps": m["v"],
                  "omega_radps": m["omega"], "qp_status": _number(d.get("qp_status")),
                  "qp_solve_us": d.get("qp_solve_us"), "mpc_solve_ms": d.get("mpc_solve_ms"),
                  "tick_us": stats.tick_us, "deadline_misses": stats.deadline_misses,
                  "rejected_total": rejected_total}
        diag = np.array([_number(values[n]) for n in proto.DIAG_NAMES])
        flags = (proto.FLAG_FALLEN if mode == "fallen" else 0) | (
            proto.FLAG_LEASED if leased else 0)
        return proto.StateFrame(self._seq, latest.state.t_s, time.monotonic(), mode, flags,
                                latest.state.q, latest.state.v, latest.tau_nm, np.asarray(com),
                                diag)


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _applier(cmd: proto.WireCommand):
    """How an accepted command changes the operator's targets (None: nothing to change)."""
    body = cmd.body
    if isinstance(body, sc.SetDrive):
        return apply_drive(body.v, body.omega)
    if isinstance(body, sc.SetGoal):
        return apply_goal(body.x, body.y, body.heading)
    if isinstance(body, sc.SetEeTarget):
        pose = PoseTarget(np.array(body.position), _rpy_matrix(body.rpy))
        return lambda t: _with(t, ee={**t.ee, body.name: pose})
    if isinstance(body, sc.SetGaze):
        return lambda t: _with(t, gaze_point_world_m=np.array(body.point))
    return None


def _with(targets: Targets, **changes) -> Targets:
    return replace(targets, **changes)


def _rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    return pin.rpy.rpyToMatrix(*rpy)


# --- wiring -----------------------------------------------------------------------------------
def load_controller(spec: str, robot: Robot):
    """`module:Class` → Class(robot). The default is the hierarchical controller."""
    module_name, _, class_name = spec.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise BridgeError(f"controller {spec!r} not importable: {exc}") from exc
    return cls(robot)


def build_info(args, robot: Robot, dt_s: float) -> dict[str, Any]:
    return {
        "version": proto.PROTOCOL_VERSION, "robot": robot.name, "robot_id": args.robot_id,
        "backend": args.backend, "controller": args.controller, "dt_s": dt_s,
        "status_hz": args.status_hz, "state_hz": args.state_hz,
        "watchdog_ms": args.watchdog_ms, "fall_pitch_rad": args.fall_pitch_rad,
        "overrun_stop": args.overrun_stop,
        "nq": robot.pin_model.nq, "nv": robot.pin_model.nv,
        "actuators": robot.actuator_names, "torque_limits_nm": robot.torque_limits_nm.tolist(),
        "diag_names": list(proto.DIAG_NAMES), "modes": list(proto.MODES),
        "cmd_kinds": list(proto.CMD_KINDS),
        "limits": {"v_mps": sc.MAX_DRIVE_V_MPS, "omega_radps": sc.MAX_DRIVE_OMEGA_RADPS},
        "capabilities": {"reset": args.backend == "sim"},
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="krang")
    parser.add_argument("--robot-id", default="krang-01")
    parser.add_argument("--backend", default="sim", help="'sim' (MuJoCo twin) or 'hardware'")
    parser.add_argument("--zenoh-config", default=None, help="JSON5 profile (config/zenoh/)")
    parser.add_argument("--listen", action="append", default=None,
                        help=f"Zenoh endpoint to listen on (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=None,
                        help="Zenoh endpoint to connect to (a router)")
    parser.add_argument("--controller", default=DEFAULT_CONTROLLER, help="module:Class")
    parser.add_argument("--watchdog-ms", type=float, default=200.0)
    parser.add_argument("--max-delay-ms", type=float, default=100.0)
    parser.add_argument("--fall-pitch-rad", type=float, default=1.0)
    parser.add_argument("--overrun-stop", choices=("auto", "on", "off"), default="auto",
                        help="balanced stop when the loop falls 50 ticks behind its deadline "
                             "(auto: on for hardware, off for the sim twin, whose time waits)")
    parser.add_argument("--status-hz", type=float, default=20.0)
    parser.add_argument("--state-hz", type=float, default=100.0)
    parser.add_argument("--no-tray", action="store_true")
    parser.add_argument("--duration-s", type=float, default=None, help="exit after this long")
    parser.add_argument("--router", action="store_true",
                        help="run only a Zenoh router with --zenoh-config (no robot)")


def main(args: argparse.Namespace) -> int:
    if args.router:
        return _run_router(args)
    robot = load_robot(args.robot, tray=False if args.no_tray else None)
    backend = make_backend(args.backend, robot)
    controller = load_controller(args.controller, robot)
    params = SafetyParams(watchdog_s=args.watchdog_ms / 1e3, max_delay_s=args.max_delay_ms / 1e3)
    overrun_stop = args.overrun_stop == "on" or (args.overrun_stop == "auto"
                                                  and args.backend != "sim")
    loop = ControlLoop(robot, backend, controller, SafetySupervisor(params), args.fall_pitch_rad,
                       overrun_stop=overrun_stop)
    session = zenoh.open(zenoh_config(args.zenoh_config, listen=args.listen,
                                      connect=args.connect))
    bridge = ZenohBridge(loop, args.robot_id, session, build_info(args, robot, backend.dt_s),
                         args.status_hz, args.state_hz)
    loop.start()
    bridge.start()
    print(f"wheelie bridge: {robot.name} as {args.robot_id}, boot {bridge.boot_id}, "
          f"zenoh {session.zid()}", flush=True)
    _wait(args.duration_s)
    bridge.stop()
    loop.stop()
    session.close()
    return 0


def _run_router(args: argparse.Namespace) -> int:
    session = zenoh.open(zenoh_config(args.zenoh_config, mode="router", listen=args.listen))
    print(f"wheelie bridge --router: zenoh {session.zid()}", flush=True)
    _wait(args.duration_s)
    session.close()
    return 0


def _wait(duration_s: float | None) -> None:
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    done.wait(duration_s)


if __name__ == "__main__":
    from server.cli import main as cli_main

    sys.exit(cli_main(["bridge", *sys.argv[1:]]))

