"""Live Foxglove: `wheelie serve --foxglove-port PORT` serves the session over Foxglove's WebSocket
protocol (foxglove-sdk's server, subprotocol `foxglove.sdk.v1`): in Foxglove, "Open connection"
→ Foxglove WebSocket → ws://127.0.0.1:PORT. Same topics, schemas and builders as the recordings
(server.foxglove_messages): /tf, /scene, /joints, /state, /diagnostics, /markers/*; /commands
are in the recording only (a snapshot does not carry them).

Data comes from the loop's snapshots (SimLoop, RemoteLoop or ReplayLoop: ~60 Hz) and is built on
this server's own thread: the snapshot callback only hands the latest one over, so a slow client
or a busy encoder never delays the publisher, let alone the 1 kHz loop (and the SDK drops a slow
client's oldest messages past its backlog). A WebSocket has no history: /scene and the markers
are sent again to every new subscriber, and when the loop switches robot.

Binding: the SDK's WebSocket server has no authentication (foxglove-sdk 0.30: `start_server`
takes a TLS certificate and key but no token or credentials, and the protocol has none), and it
would serve the robot's whole state. So it listens on loopback only: serve's --host when that is
loopback, else 127.0.0.1 (serve says so); reach it from elsewhere through an SSH tunnel. It
offers no client publishing, parameters or services: a client can watch, never command.

    session = start(args, loop, recorder)   # the recorder's snapshot tap, the server if asked
    session.stop()
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import Any

import foxglove

from server import foxglove_messages as fx
from server.guard import is_loopback
from server.recording import RecordingError, SnapshotTap

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
SCENE_REFRESH_S = 5.0  # /scene and markers again now and then: a client that missed them


class LiveServerError(RecordingError):
    """The Foxglove WebSocket server could not start (port in use?)."""


def live_host(serve_host: str) -> tuple[str, str | None]:
    """Where the Foxglove server listens: (host, a note for the user or None)."""
    if is_loopback(serve_host):
        return serve_host, None
    return LOOPBACK, (
        f"the Foxglove WebSocket listens on {LOOPBACK} only, not {serve_host}: it has no "
        "authentication (the --token does not apply to it); use an SSH tunnel "
        "(docs/recordings.md)"
    )


class FoxgloveServer:
    """The SDK's WebSocket server fed from a loop's snapshots (see the module docstring)."""

    def __init__(self, loop: Any, host: str = LOOPBACK, port: int = 8765):
        self._loop = loop
        self._context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        self._latest: Any = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._resend = threading.Event()
        self._frames: fx.SceneFrames | None = None
        self._robot: Any = None
        self._markers = fx.MarkerState()
        self.published = 0
        try:
            self._server = foxglove.start_server(
                name="wheelie",
                host=host,
                port=port,
                context=self._context,
                server_listener=_Listener(self._resend),
            )
        except Exception as exc:  # noqa: BLE001 — the SDK raises its own (Rust) error types
            raise LiveServerError(f"Foxglove server on {host}:{port}: {exc}") from exc
        self.host = host
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        self._unsubscribe = loop.subscribe(self._on_snapshot)

    @property
    def port(self) -> int:
        """The port it listens on (port 0 asked: the one the OS gave)."""
        return self._server.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def stop(self) -> None:
        self._unsubscribe()
        self._stop.set()
        self._wake.set()
        self._thread.join(5)
        self._server.stop()

    # --- snapshots -> messages (own thread) ---------------------------------------------
    def _on_snapshot(self, snap: Any) -> None:
        self._latest = snap  # a reference swap: the publisher thread returns at once
        self._wake.set()

    def _run(self) -> None:
        next_refresh = time.monotonic() + SCENE_REFRESH_S
        while not self._stop.is_set():
            self._wake.wait(1.0)
            self._wake.clear()
            snap = self._latest
            if snap is None or self._stop.is_set():
                continue
            every = self._resend.is_set() or time.monotonic() >= next_refresh
            if every:
                self._resend.clear()
                next_refresh = time.monotonic() + SCENE_REFRESH_S
            try:
                self._publish(snap, every)
            except Exception:  # noqa: BLE001 — one bad snapshot must not end the live view
                log.exception("foxglove live: snapshot %s not published", snap.seq)

    def _publish(self, snap: Any, every: bool) -> None:
        wall_ns = time.time_ns()
        every = self._follow_robot() or every
        frames = self._frames
        if every and frames is not None:
            self._log("/scene", frames.scene(wall_ns), wall_ns)
        tau = getattr(snap, "tau_nm", None)
        sample = fx.StateSample.of(snap.t_s, snap.qpos, snap.qvel, tau)
        self._log("/state", fx.encode_state(sample), wall_ns)
        if frames is not None and frames.set_qpos(sample.qpos):
            joints = frames.joint_states(sample, wall_ns)
            if joints is not None:
                self._log("/joints", joints, wall_ns)
            self._log("/tf", frames.transforms(wall_ns), wall_ns)
        if snap.diagnostics:
            self._log_diagnostics(snap.t_s, snap.diagnostics, wall_ns)
        plan, mpc = getattr(snap, "plan_xy", None), getattr(snap, "mpc_pred_xy", None)
        for topic, data in self._markers.changes(snap.t_s, snap.targets, plan, mpc, wall_ns, every):
            self._log(topic, data, wall_ns)
        self.published += 1

    def _follow_robot(self) -> bool:
        """New frames when the loop switched robot; True then (the scene is sent again)."""
        robot = self._loop.robot
        if robot is self._robot:
            return False
        self._robot, self._frames = robot, fx.SceneFrames.of_robot(robot)
        return True

    def _log_diagnostics(self, t_s: float, diagnostics: dict, wall_ns: int) -> None:
        if "/diagnostics" not in self._channels:
            schema = fx.json_schema(fx.diagnostics_json_schema(diagnostics))
            self._channels["/diagnostics"] = foxglove.Channel(
                "/diagnostics", schema=schema, message_encoding="json", context=self._context
            )
        self._log(
            "/diagnostics", fx.encode_diagnostics({"sim_time_s": t_s, **diagnostics}), wall_ns
        )

    def _log(self, topic: str, data: bytes, wall_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            schema = fx.PROTOBUF_TOPICS[topic]
            channel = foxglove.Channel(
                topic, schema=schema, message_encoding="protobuf", context=self._context
            )
            self._channels[topic] = channel
        channel.log(data, log_time=wall_ns)


class _Listener:
    """foxglove.websocket.ServerListener: a new subscription asks for the scene again."""

    def __init__(self, resend: threading.Event):
        self._resend = resend

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if channel.topic in ("/scene", "/markers/targets", "/markers/plan", "/markers/mpc"):
            self._resend.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None


# --- `wheelie serve` ------------------------------------------------------------------------------
class Session:
    """What `start` started: the recorder's snapshot tap and the Foxglove server (either may
    be None)."""

    def __init__(self, tap: SnapshotTap | None, server: FoxgloveServer | None):
        self.tap, self.server = tap, server

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
        if self.tap is not None:
            self.tap.stop()


def start(args: Any, loop: Any, recorder: Any | None) -> Session:
    """serve's recording extras and live view, from its arguments: `record_rate` (the session
    recorder's rate, kept across scenario switches), `foxglove_port` (None: no server) and
    `host`. A server that cannot start is reported, and the session goes on without it."""
    tap = None if recorder is None else SnapshotTap(loop, recorder, args.record_rate)
    if args.foxglove_port is None:
        return Session(tap, None)
    host, note = live_host(args.host)
    if note:
        print(f"note: {note}", file=sys.stderr)
    try:
        server = FoxgloveServer(loop, host, args.foxglove_port)
    except LiveServerError as exc:
        print(f"error: {exc}; serving without it", file=sys.stderr)
        return Session(tap, None)
    print(f"Foxglove: {server.url}")
    return Session(tap, server)
