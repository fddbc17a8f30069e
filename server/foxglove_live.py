"""Live Foxglove: `wheelie serve --foxglove-port PORT` serves the session over Foxglove's WebSocket
protocol (foxglove-sdk's server, subprotocol `foxglove.sdk.v1`): in Foxglove, "Open connection"
→ Foxglove WebSocket → ws://127.0.0.1:PORT. Same topics, schemas and builders as the recordings
(server.foxglove_messages): /tf, /scene, /joints, /state, /diagnostics, /markers/*; /commands
are in the recording only (a snapshot does not carry them).

Data comes from the loop's snapshots (SimLoop, RemoteLoop or ReplayLoop: ~60 Hz) and is built on
this server's own thread: the snapshot callback only hands the latest one over, so a slow client
or a busy encoder never delays the publisher, let alone the 1 kHz loop (and the SDK drops a slow
client's oldest messages past its backlog). A WebSocket has no history: /scene and the markers
are sent again to every new subscriber, and when the loop switches robot. With `serve --remote`
the snapshot's torques are the bridge's (its state frames); the bridge sends no plan and no MPC
prediction (docs/protocol.md: neither `state` nor `status` carries them), so /markers/plan and
/markers/mpc stay empty there.

Binding and the token: the API's rules (server/app.py, server/guard.py). The Foxglove server
only reads, so it follows the rule of the API's reads. On a loopback --host it needs no token
and the SDK's server listens there itself. On any other --host (serve refuses one without
--token) every client must send the token, and a Foxglove client can send it only in the URL:
Foxglove passes the URL it is given, as is, to the browser's `new WebSocket(url, subprotocols)`,
which cannot add headers (and the UI's SameSite=Strict cookie is not sent from Foxglove's
page). So clients open ws://HOST:PORT/?token=T (as the UI takes `?token=T`). The SDK's server
has no hook to check it (foxglove-sdk 0.30: `start_server` takes a TLS certificate, no
credentials, no request callback), so it listens on an ephemeral loopback port behind
`_TokenGate`: a websockets server on HOST:PORT that answers 401 to a handshake without the
token and relays the others' frames both ways, unchanged (the SDK's backlog still drops a slow
client's oldest messages: the relay awaits each send). That loopback port is as open to this
host's users as a loopback bind is (the API's reads there need no token either). Without a
token a non-loopback bind is refused (`LiveServerError`). The server offers no client
publishing, parameters or services: a client can watch, never command.

    session = start(args, loop, recorder)   # the recorder's snapshot tap, the server if asked
    session.stop()
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
import time
from http import HTTPStatus
from typing import Any
from urllib.parse import parse_qs, urlsplit

import foxglove
from foxglove.websocket import ChannelView, Client, ServerListener
from websockets.asyncio.client import connect
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed, WebSocketException
from websockets.typing import Subprotocol

from server import foxglove_messages as fx
from server.guard import AccessPolicy, is_loopback
from server.recording import RecordingError, SnapshotTap

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
SCENE_REFRESH_S = 5.0  # /scene and markers again now and then: a client that missed them
# the one foxglove-sdk 0.30's server accepts (the gate's too)
SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")


class LiveServerError(RecordingError):
    """The Foxglove WebSocket server could not start (port in use?)."""


class FoxgloveServer:
    """The SDK's WebSocket server fed from a loop's snapshots (see the module docstring)."""

    def __init__(self, loop: Any, host: str = LOOPBACK, port: int = 8765, token: str | None = None):
        gated = not is_loopback(host)
        if gated and not token:
            raise LiveServerError(
                f"Foxglove server on {host}: not loopback, and no --token for its clients to send"
            )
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
                host=LOOPBACK if gated else host,
                port=0 if gated else port,
                context=self._context,
                server_listener=_Listener(self._resend),
            )
        except Exception as exc:  # noqa: BLE001 — the SDK raises its own (Rust) error types
            raise LiveServerError(f"Foxglove server on {host}:{port}: {exc}") from exc
        self._gate = None
        if gated:
            try:
                self._gate = _TokenGate(host, port, self._server.port, str(token))
            except OSError as exc:
                self._server.stop()
                raise LiveServerError(f"Foxglove server on {host}:{port}: {exc}") from exc
        self.host = host
        self.needs_token = gated
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        self._unsubscribe = loop.subscribe(self._on_snapshot)

    @property
    def port(self) -> int:
        """The port it listens on (port 0 asked: the one the OS gave)."""
        return self._server.port if self._gate is None else self._gate.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def stop(self) -> None:
        self._unsubscribe()
        self._stop.set()
        self._wake.set()
        self._thread.join(5)
        if self._gate is not None:
            self._gate.stop()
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
        sample = fx.StateSample.of(snap.t_s, snap.qpos, snap.qvel, snap.tau_nm)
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


class _Listener(ServerListener):
    """A new subscription asks for the scene again (the other callbacks: the SDK's no-ops)."""

    def __init__(self, resend: threading.Event):
        self._resend = resend

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        if channel.topic in ("/scene", "/markers/targets", "/markers/plan", "/markers/mpc"):
            self._resend.set()

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        return None


class _TokenGate:
    """HOST:PORT in front of the SDK's loopback server: a handshake without `?token=` equal to
    the token gets 401, the others are relayed frame by frame (module docstring: why)."""

    def __init__(self, host: str, port: int, upstream_port: int, token: str):
        self._policy = AccessPolicy(token=token)  # its constant-time comparison
        self._upstream = f"ws://{LOOPBACK}:{upstream_port}"
        self._aio = asyncio.new_event_loop()

        async def listen() -> Any:  # websockets' serve() wants its loop running
            return await serve(
                self._relay,
                host,
                port,
                process_request=self._check,
                subprotocols=[SUBPROTOCOL],
                compression=None,  # the SDK's server sends uncompressed: so does the gate
                ping_interval=None,
            )

        try:
            self._server = self._aio.run_until_complete(listen())
        except OSError:
            self._aio.close()
            raise
        self.port = self._server.sockets[0].getsockname()[1]
        self._thread = threading.Thread(
            target=self._aio.run_forever, name="foxglove-gate", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        async def close() -> None:
            self._server.close()
            await self._server.wait_closed()

        try:
            asyncio.run_coroutine_threadsafe(close(), self._aio).result(5)
        finally:
            self._aio.call_soon_threadsafe(self._aio.stop)
            self._thread.join(5)
            if not self._thread.is_alive():
                self._aio.close()

    def _check(self, connection: Any, request: Any) -> Any:
        given = parse_qs(urlsplit(request.path).query).get("token", [None])[0]
        if self._policy.token_ok(given):
            return None
        return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")

    async def _relay(self, client: Any) -> None:
        try:
            # max_size None: a /scene can be large; the client's own frames keep the 1 MiB cap
            async with connect(
                self._upstream,
                subprotocols=[SUBPROTOCOL],
                compression=None,
                max_size=None,
                ping_interval=None,
                open_timeout=5,
            ) as upstream:
                ends = ((client, upstream), (upstream, client))
                pumps = [asyncio.create_task(_pump(src, dst)) for src, dst in ends]
                _, pending = await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
                for task in pending:
                    task.cancel()
        except (OSError, WebSocketException, TimeoutError) as exc:
            log.warning("foxglove gate: upstream %s: %s", self._upstream, exc)


async def _pump(src: Any, dst: Any) -> None:
    try:
        async for message in src:
            await dst.send(message)  # awaits a slow client: the SDK's backlog takes the excess
    except ConnectionClosed:
        pass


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
    try:
        server = FoxgloveServer(loop, args.host, args.foxglove_port, args.token)
    except LiveServerError as exc:
        print(f"error: {exc}; serving without it", file=sys.stderr)
        return Session(tap, None)
    # the token is never printed (logs): the user has it
    print(f"Foxglove: {server.url}" + ("/?token=<the --token>" if server.needs_token else ""))
    return Session(tap, server)
