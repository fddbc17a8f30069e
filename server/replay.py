"""`wheelie replay FILE`: play a recording back through the same Snapshot stream as the live loop.

`ReplayLoop` has SimLoop's viewer interface — `start()`, `stop()`, `submit(cmd)`, `snapshot()`,
`subscribe(cb)`, `robot`, `paused`, `speed` — so `web.ui.start_ui(loop, host, port)` shows a
recording like a live session. Timeline commands: `Pause`, `Resume`, `SetSpeed`, `Seek(t_s)`,
`Step(n)` (n recorded frames forward, paused) and `Reset` (back to the start); any other command
is rejected and counted (a recording cannot be steered). Extra read-only properties for a timeline
slider: `duration_s`, `t_start_s`, `t_s`.

The recording's `/meta` names the robot and its scene options, so the robot is loaded as recorded
(qpos lengths match). Playback pauses at the end.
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

from robots import Robot, load_robot
from server import commands as cmds
from server.loop import Snapshot, SnapshotPublisher, drain_mailbox
from server.recording import read_recording

PLAYBACK_HZ = 120.0  # snapshot refreshes while playing (viewers read at 60 Hz)


class ReplayError(Exception):
    """Base of the replay errors (server package)."""


class Recording:
    """A recording's messages, arranged for seeking: state frames, diagnostics and commands."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.meta: dict[str, Any] = {}
        t_state, qpos, qvel = [], [], []
        self.t_diag: list[float] = []
        self.diagnostics: list[dict[str, Any]] = []
        self.commands: list[tuple[float, dict[str, Any]]] = []
        for topic, t_s, msg in read_recording(self.path):
            if topic == "/state":
                t_state.append(t_s)
                qpos.append(msg["qpos"])
                qvel.append(msg["qvel"])
            elif topic == "/diagnostics":
                self.t_diag.append(t_s)
                self.diagnostics.append(msg)
            elif topic == "/commands" and msg.get("accepted"):
                self.commands.append((t_s, msg["command"]))
            elif topic == "/meta":
                self.meta.update(msg)
        if not t_state:
            raise ReplayError(f"{self.path}: no /state messages (not a wheelie recording?)")
        order = np.argsort(t_state, kind="stable")
        self.t_s = np.asarray(t_state)[order]
        self.qpos = np.asarray(qpos, dtype=float)[order]
        self.qvel = np.asarray(qvel, dtype=float)[order]

    def frame_at(self, t_s: float) -> int:
        return max(0, int(np.searchsorted(self.t_s, t_s, side="right")) - 1)

    def diagnostics_at(self, t_s: float) -> dict[str, Any]:
        i = bisect.bisect_right(self.t_diag, t_s) - 1
        return self.diagnostics[i] if i >= 0 else {}

    def targets_at(self, t_s: float) -> dict[str, Any]:
        """Goal and drive as the last accepted commands before t_s set them."""
        goal, drive = None, None
        for t_cmd, cmd in self.commands:
            if t_cmd > t_s:
                break
            if cmd.get("type") == "set_goal":
                goal, drive = {k: cmd.get(k) for k in ("x", "y", "heading")}, None
            elif cmd.get("type") == "set_drive":
                drive = {"v": cmd.get("v"), "omega": cmd.get("omega")}
            elif cmd.get("type") == "reset":
                goal, drive = None, None
        return {"goal": goal, "drive": drive, "ee": {}, "gaze": None}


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
            controller_kind=str(rec.meta.get("controller", "hierarchical")),
            tick_count=i,
            last_rejection=self._last_rejection,
            scenario=rec.meta.get("scenario"),
            cup_on_tray=diagnostics.get("cup_on_tray"),
            drive_timeouts=int(diagnostics.get("drive_timeouts") or 0),
        )


def _robot_of(recording: Recording) -> Robot:
    meta = recording.meta
    name = meta.get("robot")
    if not name:
        raise ReplayError(f"{recording.path}: /meta names no robot")
    robot = load_robot(name, tray=meta.get("tray"), cup=meta.get("cup"))
    if robot.mj_model.nq != recording.qpos.shape[1]:
        raise ReplayError(
            f"{recording.path}: qpos has {recording.qpos.shape[1]} entries, "
            f"{name} with tray={meta.get('tray')} cup={meta.get('cup')} has "
            f"{robot.mj_model.nq}"
        )
    return robot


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
        loop = ReplayLoop(Recording(args.file))
    except (ReplayError, OSError) as exc:
        print(f"wheelie replay: {exc}", file=sys.stderr)
        return 2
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
