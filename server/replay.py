"""`wheelie replay FILE`: play a recording back through the same Snapshot stream as the live loop.

`ReplayLoop` has SimLoop's viewer interface — `start()`, `stop()`, `submit(cmd)`, `snapshot()`,
`subscribe(cb)`, `robot`, `paused`, `speed` — so `web.ui.start_ui(loop, host, port)` shows a
recording like a live session. Timeline commands: `Pause`, `Resume`, `SetSpeed`, `Seek(t_s)`,
`Step(n)` (n recorded frames forward, paused) and `Reset` (back to the start); any other command
is rejected and counted (a recording cannot be steered). Extra read-only properties for a timeline
slider: `duration_s`, `t_start_s`, `t_s`.

The recording's run information (the `wheelie.run` metadata record; older files: their `/meta`
channel) names the robot and its scene options, so the robot is loaded as recorded (qpos lengths
match). Playback pauses at the end. What a replayed snapshot shows, from the file: the state
(/state: qpos, qvel, torques), the diagnostics, the targets the accepted commands set (goal,
drive, end-effector targets, gaze: one command naming, server.recording.canonical_command, so
files of `wheelie run`, `serve` and `serve --remote` all show their goal) and, in files that
have them, the DDP plan's and the MPC prediction's ground paths (/markers/plan, /markers/mpc).

Any version of file plays: the current one (Foxglove schemas), the JSON channels of older
versions (their /state, /meta; no torques, plan or MPC path to show), and a truncated file (a
killed recorder): read up to its last complete chunk, `Recording.truncation` says how much.
"""

from __future__ import annotations

import argparse
import bisect
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from robots import Robot, RobotError, load_robot
from server import commands as cmds
from server.loop import Snapshot, SnapshotPublisher, drain_mailbox, rpy_to_matrix
from server.recording import RecordingError, RecordingFile, read_file

PLAYBACK_HZ = 120.0  # snapshot refreshes while playing (viewers read at 60 Hz)
REPLAY_TOPICS = {"/state", "/diagnostics", "/commands", "/markers/plan", "/markers/mpc"}


class ReplayError(RecordingError):
    """A file that cannot be replayed: why, and what it holds."""


class Recording:
    """A recording's messages, arranged for seeking: state frames, diagnostics, commands, paths."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        file = read_file(self.path, REPLAY_TOPICS)
        self.meta: dict[str, Any] = dict(file.run)
        self.truncation: str | None = None if file.report.complete else file.report.describe()
        self.counts = file.counts
        states = [m for m in file.messages if m.topic == "/state"]
        if not states:
            raise ReplayError(_no_state_reason(file))
        self._read_states(states)
        diagnostics = [m for m in file.messages if m.topic == "/diagnostics"]
        self.t_diag = [self._sim_time(m) for m in diagnostics]
        self.diagnostics = [m.message for m in diagnostics]
        self.commands = [
            (self._sim_time(m), m.message["command"])
            for m in file.messages
            if m.topic == "/commands" and m.message.get("accepted")
        ]
        self.paths = {
            topic: self._paths([m for m in file.messages if m.topic == topic])
            for topic in ("/markers/plan", "/markers/mpc")
        }

    def _read_states(self, states: list) -> None:
        t_state = [m.sim_time_s for m in states]
        order = np.argsort(t_state, kind="stable")
        self.t_s = np.asarray(t_state)[order]
        self.qpos = np.asarray([m.message["qpos"] for m in states], dtype=float)[order]
        self.qvel = np.asarray([m.message["qvel"] for m in states], dtype=float)[order]
        tau = [m.message.get("tau") or [] for m in states]
        has_tau = all(len(t) == len(tau[0]) > 0 for t in tau)
        self.tau = np.asarray(tau, dtype=float)[order] if has_tau else None
        # sim time of a log time (messages without their own: markers), from the state's pairs
        log_ns = np.asarray([m.log_time_ns for m in states], dtype=float)
        by_log = np.argsort(log_ns, kind="stable")
        self._log_ns, self._log_t_s = log_ns[by_log], np.asarray(t_state)[by_log]

    def _sim_time(self, message: Any) -> float:
        t = message.sim_time_s
        if t is not None:
            return t
        # the latest state logged at or before it: a sample's messages follow its /state
        i = int(np.searchsorted(self._log_ns, message.log_time_ns, side="right")) - 1
        return float(self._log_t_s[max(i, 0)])

    def _paths(self, messages: list) -> tuple[list[float], list]:
        """(sim times, ground paths (N, 2) or None) of a /markers/* path channel."""
        times, paths = [], []
        for m in messages:
            times.append(self._sim_time(m))
            lines = [ln for e in m.message.get("entities", []) for ln in e.get("lines", [])]
            xy = [(p.get("x", 0.0), p.get("y", 0.0)) for ln in lines for p in ln.get("points", [])]
            paths.append(np.asarray(xy, dtype=float) if len(xy) >= 2 else None)
        return times, paths

    def missing(self) -> list[str]:
        """What this file cannot show that a current recording does (older files, sessions)."""
        out = [] if self.tau is not None else ["torques"]
        out += [
            name
            for topic, name in (("/markers/plan", "DDP plan"), ("/markers/mpc", "MPC path"))
            if not self.paths[topic][0]
        ]
        return out

    def frame_at(self, t_s: float) -> int:
        return max(0, int(np.searchsorted(self.t_s, t_s, side="right")) - 1)

    def diagnostics_at(self, t_s: float) -> dict[str, Any]:
        i = bisect.bisect_right(self.t_diag, t_s) - 1
        return self.diagnostics[i] if i >= 0 else {}

    def path_at(self, topic: str, t_s: float) -> np.ndarray | None:
        times, paths = self.paths.get(topic) or ([], [])
        i = bisect.bisect_right(times, t_s) - 1
        return paths[i] if i >= 0 else None

    def targets_at(self, t_s: float) -> dict[str, Any]:
        """Goal, drive, end-effector targets and gaze as the last accepted commands before t_s
        set them (the live loop's rules: a goal ends teleop, a reset clears everything)."""
        goal, drive, ee, gaze = None, None, {}, None
        for t_cmd, cmd in self.commands:
            if t_cmd > t_s:
                break
            kind = cmd.get("type")
            if kind == "set_goal":
                goal, drive = {k: cmd.get(k) for k in ("x", "y", "heading")}, None
            elif kind == "set_drive":
                drive = {"v": cmd.get("v"), "omega": cmd.get("omega")}
            elif kind == "clear_drive":
                drive = None
            elif kind == "set_ee_target" and cmd.get("name"):
                ee[cmd["name"]] = _ee_pose(cmd)
            elif kind == "set_gaze":
                gaze = cmd.get("point")
            elif kind == "reset":
                goal, drive, ee, gaze = None, None, {}, None
        return {"goal": goal, "drive": drive, "ee": dict(ee), "gaze": gaze}


def _ee_pose(cmd: dict[str, Any]) -> dict[str, Any]:
    rpy = tuple(cmd.get("rpy") or (0.0, 0.0, 0.0))
    return {"position": list(cmd.get("position") or ()), "rotation": rpy_to_matrix(rpy).tolist()}


def _no_state_reason(file: RecordingFile) -> str:
    """Why a file has nothing to play, and what it does hold."""
    held = ", ".join(f"{t} ×{n}" for t, n in sorted(file.counts.items())) or "no messages"
    if file.report.read_bytes == 0 and file.report.error:
        return f"{file.path}: {file.report.error}: nothing to play"
    if not file.run:
        return (
            f"{file.path}: not a wheelie recording (no wheelie.run metadata, no /meta "
            f"channel); it holds {held}"
        )
    why = "" if file.report.complete else " (the file is truncated: the recorder was killed)"
    return (
        f"{file.path}: a recording of {file.run.get('robot', 'an unnamed robot')} with no robot "
        f"state (/state): the session ended before its first state sample{why}; it holds {held}"
    )


class ReplayLoop:
    """Plays a `Recording` at wall time × speed; SimLoop's viewer interface plus a timeline."""

    def __init__(self, recording: Recording, robot: Robot | None = None, publish_hz: float = 60.0):
        self.recording = recording
        self._robot = robot or _robot_of(recording)
        self._mailbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._paused = False
        self._speed = 1.0
        self._t_s = float(recording.t_s[0])
        self._rejected = 0
        self._last_rejection: str | None = None
        self._seq = 0
        self._snapshot = self._make_snapshot()
        self._publisher = SnapshotPublisher(self.snapshot, publish_hz)

    # --- the viewer interface ---------------------------------------------------------
    @property
    def robot(self) -> Robot:
        return self._robot

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def speed(self) -> float:
        return self._speed

    @property
    def scenario(self) -> str | None:
        """The recorded scenario's name (the UI shows it; replay cannot switch it)."""
        return self.recording.meta.get("scenario")

    @property
    def t_start_s(self) -> float:
        return float(self.recording.t_s[0])

    @property
    def duration_s(self) -> float:
        return float(self.recording.t_s[-1] - self.recording.t_s[0])

    @property
    def t_s(self) -> float:
        return self._t_s

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
            self._thread.start()
            self._publisher.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self._publisher.stop(timeout_s)

    def submit(self, cmd: Any) -> None:
        self._mailbox.put(cmd)

    def snapshot(self) -> Snapshot:
        return self._snapshot

    def subscribe(self, callback):
        return self._publisher.subscribe(callback)

    # --- playback thread --------------------------------------------------------------
    def _run(self) -> None:
        period_s = 1.0 / PLAYBACK_HZ
        last = time.perf_counter()
        while not self._stop.is_set():
            changed = self._drain()
            now = time.perf_counter()
            if not self._paused:
                t_end_s = float(self.recording.t_s[-1])
                self._t_s = min(self._t_s + (now - last) * self._speed, t_end_s)
                if self._t_s >= self.recording.t_s[-1]:
                    self._paused = True  # the end: stay on the last frame
                changed = True
            last = now
            if changed:
                self._snapshot = self._make_snapshot()
            self._stop.wait(period_s)

    def _drain(self) -> bool:
        return drain_mailbox(self._mailbox, self._apply)

    def _apply(self, cmd: Any) -> None:
        rec = self.recording
        if isinstance(cmd, cmds.Pause):
            self._paused = True
        elif isinstance(cmd, cmds.Resume):
            if self._t_s >= rec.t_s[-1]:
                self._t_s = float(rec.t_s[0])  # play again from the start
            self._paused = False
        elif isinstance(cmd, cmds.SetSpeed):
            self._speed = cmd.factor
        elif isinstance(cmd, cmds.Seek):
            self._t_s = float(np.clip(cmd.t_s, rec.t_s[0], rec.t_s[-1]))
        elif isinstance(cmd, cmds.Step):
            self._paused = True
            frame = min(rec.frame_at(self._t_s) + cmd.n, len(rec.t_s) - 1)
            self._t_s = float(rec.t_s[frame])
        elif isinstance(cmd, cmds.Reset):
            self._t_s = float(rec.t_s[0])
        else:
            self._rejected += 1
            self._last_rejection = f"replay: {type(cmd).__name__} cannot steer a recording"

    def _make_snapshot(self) -> Snapshot:
        rec = self.recording
        i = rec.frame_at(self._t_s)
        self._seq += 1
        diagnostics = rec.diagnostics_at(self._t_s)
        qpos, qvel = rec.qpos[i].copy(), rec.qvel[i].copy()
        qpos.flags.writeable = qvel.flags.writeable = False
        return Snapshot(
            seq=self._seq,
            t_s=self._t_s,
            qpos=qpos,
            qvel=qvel,
            paused=self._paused,
            speed=self._speed,
            realtime_factor=0.0 if self._paused else self._speed,
            tick_us_p50=0.0,
            fallen=False,
            targets=rec.targets_at(self._t_s),
            task_params={},
            mpc_params={},
            diagnostics=diagnostics,
            ghost_qpos=None,
            rejected_commands=self._rejected,
            robot=self._robot.name,
            controller_kind=str(rec.meta.get("controller") or "hierarchical"),
            tick_count=i,
            last_rejection=self._last_rejection,
            scenario=rec.meta.get("scenario"),
            cup_on_tray=diagnostics.get("cup_on_tray"),
            drive_timeouts=int(diagnostics.get("drive_timeouts") or 0),
            plan_xy=_frozen(rec.path_at("/markers/plan", self._t_s)),
            mpc_pred_xy=_frozen(rec.path_at("/markers/mpc", self._t_s)),
            tau_nm=None if rec.tau is None else _frozen(rec.tau[i]),
            tau_limit_nm=self._robot.torque_limits_nm,
        )


def _frozen(array: np.ndarray | None) -> np.ndarray | None:
    if array is None:
        return None
    out = np.array(array, dtype=float)
    out.flags.writeable = False
    return out


def _robot_of(recording: Recording) -> Robot:
    """The robot as recorded: its scene options from the run information, or (older files of
    `wheelie run` named none) its scenario's."""
    meta = recording.meta
    name = meta.get("robot")
    if not name:
        raise ReplayError(f"{recording.path}: the run information names no robot")
    tray, cup = _scene_options(meta)
    try:
        robot = load_robot(name, tray=tray, cup=cup)
    except RobotError as exc:
        raise ReplayError(f"{recording.path}: robot {name!r}: {exc}") from exc
    if robot.mj_model.nq != recording.qpos.shape[1]:
        raise ReplayError(
            f"{recording.path}: qpos has {recording.qpos.shape[1]} entries, "
            f"{name} with tray={meta.get('tray')} cup={meta.get('cup')} has "
            f"{robot.mj_model.nq}"
        )
    return robot


def _scene_options(meta: dict[str, Any]) -> tuple[bool | None, bool | None]:
    if "tray" in meta or not meta.get("scenario"):
        return meta.get("tray"), meta.get("cup")
    from server.scenarios import ScenarioError, load_scenario

    try:
        scenario = load_scenario(meta["robot"], meta["scenario"])
    except ScenarioError:
        return None, None
    return scenario.tray, scenario.cup


# --- `wheelie replay` -----------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="an .mcap recording (runs/...)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--ui-port", type=int, default=8080)
    parser.add_argument(
        "--api-port", type=int, default=8000, help="read-only state API of the replay (0: off)"
    )
    parser.add_argument(
        "--token",
        default=os.environ.get("WHEELIE_TOKEN"),
        help="token of the UI and the API (needed when --host is not loopback; default: "
        "$WHEELIE_TOKEN)",
    )


def main(args: argparse.Namespace) -> int:
    """Serve the recording: the UI (timeline) and, unless --api-port 0, the API (its timeline
    commands: pause, resume, speed, step, reset, seek). SIGINT / SIGTERM stop it (exit 0)."""
    from server.app import ApiStartError, _start_api, _start_ui, _url
    from server.guard import AccessPolicy, is_loopback

    if not is_loopback(args.host) and not args.token:
        print(
            f"wheelie replay: --host {args.host} is not loopback; pass --token T (or set "
            "WHEELIE_TOKEN): the UI and the API then ask for it",
            file=sys.stderr,
        )
        return 2
    try:
        recording = Recording(args.file)
        loop = ReplayLoop(recording)
    except (RecordingError, OSError) as exc:
        print(f"wheelie replay: {exc}", file=sys.stderr)
        return 2
    if recording.truncation:
        print(f"wheelie replay: {recording.truncation}", file=sys.stderr)
    if recording.missing():
        older = "" if recording.meta.get("record_rate_hz") else " (a recording of an older version)"
        what = ", ".join(recording.missing())
        print(f"wheelie replay: {args.file} has no {what} to show{older}", file=sys.stderr)
    policy = AccessPolicy.for_bind(args.host, args.token, (), (args.api_port, args.ui_port))
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    loop.start()
    api = None
    if args.api_port:
        from server.api import create_app

        try:
            app = create_app(loop, policy.token, jobs=None, policy=policy)
            api = _start_api(app, args.host, args.api_port)
        except ApiStartError as exc:
            print(f"wheelie replay: {exc}", file=sys.stderr)
            loop.stop()
            return 2
        print(f"API: {_url(args.host, args.api_port)}/api/state")
    ui = _start_ui(loop, args.host, args.ui_port, policy)
    if ui is not None:
        print(f"UI:  {ui.url}")  # the port viser bound (it moves on when the one asked is busy)
    print(f"replaying {args.file}: {loop.duration_s:.2f} s; Ctrl-C to stop.", flush=True)
    while not stop.is_set():
        stop.wait(0.2)
    if ui is not None and callable(getattr(ui, "stop", None)):
        ui.stop()
    if api is not None:
        api[0].should_exit = True
        api[1].join(5)
    loop.stop()
    return 0
