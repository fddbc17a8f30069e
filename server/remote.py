"""`RemoteLoop`: the app's loop when it drives a remote bridge (`wheelie serve --remote ID`).

Same interface as server.loop.SimLoop — `start()`, `stop()`, `submit(cmd)`, `snapshot()`,
`subscribe(cb)` — so the UI and the API do not know the difference: snapshots are built from the
bridge's `state` and `status`, commands go over Zenoh (docs/protocol.md).

The operator's side of the safety contract: a liveliness token
`wheelie/<id>/alive/operator/<name>`, and while it holds the lease a `cmd/heartbeat` (or the
current `cmd/drive`, repeated) at `heartbeat_hz` so the bridge's 200 ms watchdog stays fed —
but only while the client that last commanded (the *owner*, see "Deadman") is alive.
Commands go to `cmd/<name>/<kind>`: `<name>` must be the identity of the app's credentials in
the secure profile (the router's ACL drops anything else). An e-stop is the one command sent
reliably: congestion control Block at real-time priority, repeated every 20 ms from its own
thread until the bridge's status shows `estop` (an arm cancels the repeats).
A bridge restart is noticed by its liveliness token (`alive/bridge` DELETE then PUT) and by a new
`boot_id` in `status`; both show in `snapshot().diagnostics["remote"]`.

Deadman. The app must not keep a robot moving for a person who is gone, so every command and
arm names its *source* (`submit(cmd, source=...)`, `arm(source=...)`; default `api`), and the
last source to command owns the robot's motion. A browser tab is a *watched* source: the UI
registers it with `watch_client(source, silence_s)`, a function giving the seconds since that
browser last proved alive (its websocket pong and its visible page's heartbeat,
web/liveness.py) or None once it is gone or hidden; `forget_client` when it disconnects.
While a watched owner is silent for more than `BROWSER_FRESH_S` (or gone) the heartbeat
thread sends one `stop` (the bridge's balanced stop at once, reason `deadman`; no release,
so the lease stays ours and Arm resumes) and then nothing at all, and commands (or an arm)
naming a silent source are dropped (`stale_dropped`: the UI re-sends a held drive on a tab's
behalf). Were the stop lost, the bridge's own watchdog stops the robot 200 ms after the last
heartbeat (reason `watchdog`). The lapse is kept
(`teleop_status()["deadman"]["lapse"]`) until the next arm, so the UI can say why the robot
stopped. The API has no connection to watch: its motion is bounded
by the drive expiry instead, as in the local sim (server/loop.py): a non-zero drive not
refreshed within `DRIVE_TIMEOUT_S` becomes Drive(0, 0) (sent once, counted in
`drive_timeouts`), whatever its source. E-stops are never held back by any of this.

Figures. Two latencies, each measured on the app's monotonic clock alone (the two hosts'
clocks are never compared): the *round trip* app↔bridge: the bridge's status echoes the seq of
the last command it accepted (`last_cmd_seq`) and how long ago it received it on its own clock
(`last_cmd_age_ms`), so status receipt − that command's send − that age is the network's two
legs without the bridge's hold; and the *ack* of the operator's last command (a change, not
a held drive's refresh): from `submit`/`arm`/`estop` to the first status showing the bridge took
it (`last_cmd_seq` at or past its seq; for an e-stop, mode `estop`). A watched source may say
its own link's round trip (`watch_client(..., rtt_s=)`: the tab's websocket ping), so the key's
way from the browser to the app is shown next to it (half of it is an estimate of that leg).

Connecting. The session is opened in client mode with Zenoh's own retries off the critical
path: when the bridge (or router) is not reachable yet, `start()` returns anyway and a thread
retries every `CONNECT_RETRY_S` until it is; the UI and the API serve meanwhile and say the
bridge is not reachable. Once open, Zenoh's client reconnects by itself after a bridge restart.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from robots import Robot
from server import commands as sc
from server import protocol as proto
from server.bridge import DEFAULT_ENDPOINT, zenoh_config
from server.loop import DRIVE_TIMEOUT_S, Snapshot, _frozen, _frozen_or_none

log = logging.getLogger(__name__)
STALE_STATUS_S = 0.5  # no status for this long (10 periods at 20 Hz): the link is down
ARM_GRACE_S = 0.5
ESTOP_REPEAT_S = 0.02  # an e-stop is re-sent this often until status shows `estop`
ESTOP_GIVE_UP_S = 10.0  # ... or for this long (a bridge that never answers: keep the last word)
API_SOURCE = "api"  # commands from the HTTP API: no connection to watch, bounded by expiry
BROWSER_FRESH_S = 0.3  # a watched source silent for longer no longer keeps the robot armed
CONNECT_RETRY_S = 1.0  # zenoh.open retried this often while the bridge is not reachable
RTF_WINDOW_S = 0.5  # the real-time factor is measured over this much bridge time
SENT_KEPT = 512  # (seq, send time) of the last sends, for the round trip (~10 s at 50 Hz)
RTT_KEPT = 200  # round trips kept for the median / max (10 s of 20 Hz status)


SilenceProbe = Callable[[], float | None]  # seconds since the client proved alive; None: gone


class RemoteLoop:
    def __init__(
        self,
        robot: Robot,
        robot_id: str,
        zenoh_config_path: str | Path | None = None,
        *,
        operator: str = "app",
        connect: list[str] | None = None,
        heartbeat_hz: float = 20.0,
        publish_hz: float = 60.0,
        auto_arm: bool = False,
        recorder: Any = None,
    ):
        if not proto.valid_name(operator):
            raise proto.ProtocolError("bad_operator", f"{operator!r} must match {sc.NAME_PATTERN}")
        self._robot, self.keys, self.operator = robot, proto.Keys(robot_id), operator
        self._recorder = recorder  # server.recording.Recorder or None: what the app saw/sent
        self._config_path, self._connect = zenoh_config_path, connect
        self._heartbeat_period_s, self._publish_period_s = 1 / heartbeat_hz, 1 / publish_hz
        self.auto_arm = auto_arm
        self._lock = threading.Lock()
        self._seq = 0
        self._drive: tuple[float, float] = (0.0, 0.0)
        self._drive_deadline_s: float | None = None  # a non-zero drive lapses then (our clock)
        self.drive_timeouts = 0
        self._owner: str | None = None  # the source that commanded last (module docstring)
        self._probes: dict[str, SilenceProbe] = {}  # watched sources (browser tabs)
        self._whys: dict[str, Callable[[], str]] = {}  # why a watched source is silent
        self._rtt_probes: dict[str, Callable[[], float | None]] = {}  # a source's own link
        self._sent: deque[tuple[int, float]] = deque(maxlen=SENT_KEPT)  # (seq, our clock)
        self._sent_lock = threading.Lock()  # not self._lock: that one is held across a put
        self._rtts_s: deque[float] = deque(maxlen=RTT_KEPT)
        self._rtt_seq = -1  # the last seq a round trip was taken from (one sample per seq)
        self._last_submit: tuple[str, Any] | None = None  # (kind, body) last submitted
        self._pending_ack: dict[str, Any] | None = None  # the operator's command in flight
        self._last_ack: dict[str, Any] | None = None  # ... and the last one acknowledged
        self._lapse: dict[str, Any] | None = None  # why the heartbeat stopped, until an arm
        self._arms = 0  # arms sent: a lapse read before the latest arm is not recorded
        self._owner_lock = threading.Lock()  # the owner, its lapse and the arms, together
        self.lapses = 0
        self.stale_dropped = 0
        self._status: dict[str, Any] = {}
        self._status_rx_s: float | None = None  # our monotonic clock at the last status
        self._arm_sent_s: float | None = None
        self._estop_until_s: float | None = None  # repeat the e-stop until then (or confirmed)
        self._estop_wake = threading.Event()
        self._changes = 0  # bumped by every status / liveliness change: snapshot is stale
        self._frame: proto.StateFrame | None = None
        self._frame_times: deque[tuple[float, float]] = deque(maxlen=256)  # (t_bridge, t_sim)
        self._boot_ids: list[str] = []
        self.bridge_alive = False
        self.local_rejected = 0
        self.last_rejection: str | None = None
        self.connect_attempts = 0
        self.connect_error: str | None = None
        self._snap_seq = 0
        self._subscribers: list[Callable[[Snapshot], None]] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._qpos0 = robot.initial_qpos()
        self._tau_limit_nm = _frozen(robot.torque_limits_nm)
        self._snapshot = self._make_snapshot()

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        """Open the session now if the bridge is reachable, else keep trying in the background
        (never raises for an unreachable bridge: the app serves and says so)."""
        self._threads = [
            threading.Thread(target=self._heartbeat, name="remote-heartbeat", daemon=True),
            threading.Thread(target=self._publish, name="remote-publish", daemon=True),
            threading.Thread(target=self._estop_repeater, name="remote-estop", daemon=True),
        ]
        if not self._try_open():
            self._threads.append(
                threading.Thread(target=self._keep_connecting, name="remote-connect", daemon=True)
            )
        for thread in self._threads:
            thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._estop_wake.set()
        for thread in self._threads:
            thread.join(timeout_s)
        with self._lock:  # no put may race the close
            session, self._session = self._session, None
        if session is not None:
            session.close()

    @property
    def session_open(self) -> bool:
        return self._session is not None

    def _zenoh_config(self) -> zenoh.Config:
        connect = (
            self._connect
            if self._connect is not None
            else (None if self._config_path else [DEFAULT_ENDPOINT])
        )
        return zenoh_config(
            self._config_path,
            mode="client",
            listen=[] if self._config_path is None else None,
            connect=connect,
        )

    def _try_open(self) -> bool:
        """One attempt to open the session and declare the app's entities; False if the
        bridge / router is not reachable (zenoh.open raises for a client with no router)."""
        self.connect_attempts += 1
        try:
            session = zenoh.open(self._zenoh_config())
        except zenoh.ZError as exc:
            if self.connect_error is None:
                log.warning("bridge %r not reachable yet (%s); retrying", self.keys.robot_id, exc)
            self.connect_error = str(exc)
            return False
        if self._stop.is_set():  # stop() came while this attempt was under way
            session.close()
            return True
        k = self.keys
        self._entities = [
            session.liveliness().declare_token(k.alive_operator(self.operator)),
            session.liveliness().declare_subscriber(
                k.alive_bridge, self._on_bridge_token, history=True
            ),
            session.declare_subscriber(k.status, self._on_status),
            session.declare_subscriber(k.state, self._on_state),
        ]
        self._session, self.connect_error = session, None
        self._changes += 1
        log.info("zenoh session open for bridge %r", self.keys.robot_id)
        return True

    def _keep_connecting(self) -> None:
        while not self._stop.wait(CONNECT_RETRY_S):
            if self._try_open():
                return

    # --- SimLoop interface --------------------------------------------------------------------
    def submit(self, cmd: sc.Command, source: str = API_SOURCE) -> None:
        """Send a command (never raises): commands without a remote twin are counted rejected.
        `source` becomes the owner of the robot's motion (module docstring, "Deadman")."""
        try:
            kind, body = proto.wire_from_server_command(cmd)
        except proto.ProtocolError as exc:
            self.local_rejected += 1
            self.last_rejection = str(exc)
            return
        if not self._fresh(source):
            # a silent tab's commands (the UI's drive refresh on its behalf) must not keep the
            # robot going: dropped, counted, the owner unchanged
            self.stale_dropped += 1
            return
        self._owner = source
        if kind == "drive":
            self._set_drive(body["v"], body["omega"])
            if self.auto_arm and self.mode() != "armed":
                self.arm(source)
        seq = self._send(kind, **body)
        if (kind, body) != self._last_submit:  # a change: a held drive's refresh is not timed
            self._last_submit = (kind, body)
            self._await_ack(seq, kind, source)

    def _set_drive(self, v_mps: float, omega_radps: float) -> None:
        moving = bool(v_mps or omega_radps)
        self._drive_deadline_s = time.monotonic() + DRIVE_TIMEOUT_S if moving else None
        self._drive = (v_mps, omega_radps)

    def snapshot(self) -> Snapshot:
        return self._snapshot

    @property
    def robot(self) -> Robot:
        return self._robot

    def subscribe(self, callback: Callable[[Snapshot], None]) -> Callable[[], None]:
        self._subscribers.append(callback)
        return lambda: self._subscribers.remove(callback) if callback in self._subscribers else None

    # --- deadman sources ----------------------------------------------------------------------
    def watch_client(
        self,
        source: str,
        silence_s: SilenceProbe,
        why: Callable[[], str] | None = None,
        rtt_s: Callable[[], float | None] | None = None,
    ) -> None:
        """A client whose liveness the app can see (a browser tab): while it owns the robot's
        motion, the app feeds the bridge only while `silence_s()` <= BROWSER_FRESH_S. `why()`:
        why it is silent, in words (kept with the lapse, for the operator); `rtt_s()`: its
        link's round trip [s] or None (module docstring, "Figures")."""
        self._probes[source] = silence_s
        if why is not None:
            self._whys[source] = why
        if rtt_s is not None:
            self._rtt_probes[source] = rtt_s

    def forget_client(self, source: str) -> None:
        """The client is gone (its tab closed): if it owned the motion, the heartbeat stops at
        its next period. Its name stays known as gone (one small entry per connection ever
        made): a late command naming it must be dropped, not taken for an unwatched source."""
        self._probes[source] = _gone
        self._whys.pop(source, None)
        self._rtt_probes.pop(source, None)

    def _silence_s(self, source: str | None) -> float | None:
        """Seconds `source` has been silent (0.0: an unwatched source, the API), None: gone."""
        probe = self._probes.get(source) if source is not None else None
        if probe is None:
            # unwatched: the API (bounded by the drive expiry) or nobody yet; a watched source
            # that left keeps its _gone probe, so it never lands here
            return 0.0
        try:
            return probe()
        except Exception:  # noqa: BLE001 — a probe that fails proves nothing: treat as gone
            log.exception("liveness probe of %s failed", source)
            return None

    def _why(self, source: str | None, silence: float | None) -> str:
        why = self._whys.get(source) if source is not None else None
        if why is not None:
            try:
                return why()
            except Exception:  # noqa: BLE001 — the words are for the operator, not the stop
                log.exception("liveness words of %s failed", source)
        return "connection closed" if silence is None else "silent"

    def _fresh(self, source: str | None) -> bool:
        silence = self._silence_s(source)
        return silence is not None and silence <= BROWSER_FRESH_S

    def _owner_alive(self) -> bool:
        owner, arms = self._owner, self._arms
        silence = self._silence_s(owner)
        alive = silence is not None and silence <= BROWSER_FRESH_S
        if alive or self._lapse is not None:
            return alive
        why = self._why(owner, silence)
        with self._owner_lock:
            # an arm since the reading: that reading (of the tab before, maybe another one)
            # is no lapse of the new arm, and must neither zero its drive nor word its stop
            if self._arms != arms or self._lapse is not None:
                return False
            self._lapse = {
                "source": owner,
                "silence_s": silence,
                "at_s": time.monotonic(),
                "why": why,
            }
            self.lapses += 1
            self._drive, self._drive_deadline_s = (0.0, 0.0), None  # an arm starts from a hold
            self._changes += 1
        log.warning(
            "deadman: %s silent (%s s): the bridge is told to stop, no more heartbeats",
            owner,
            "gone" if silence is None else f"{silence:.3f}",
        )
        # at once, not after the bridge's 200 ms watchdog (which still stops it if this is
        # lost); sent as the e-stop is, so congestion cannot drop it
        self._send(
            "stop", _congestion=zenoh.CongestionControl.BLOCK, _priority=zenoh.Priority.REAL_TIME
        )
        return False

    # --- operator actions ---------------------------------------------------------------------
    def arm(self, source: str = API_SOURCE) -> str | None:
        """Ask the bridge for the lease; None when sent, else why not (`unreachable()`, with
        nothing sent: the one refusal the API's 503 and the UI's notice both show; returned,
        not asked again, since the liveliness callback may change it in between)."""
        refusal = self.unreachable()
        if refusal is not None:
            return refusal
        if not self._fresh(source):
            return f"{source} is silent (no heartbeat for {BROWSER_FRESH_S * 1e3:.0f} ms)"
        with self._owner_lock:
            self._owner, self._lapse, self._arms = source, None, self._arms + 1
            self._drive, self._drive_deadline_s = (0.0, 0.0), None
        self._estop_until_s = None  # the operator re-arms: a late e-stop repeat must not follow
        self._arm_sent_s = time.monotonic()  # heartbeats start now, before status confirms
        self._last_submit = None  # the first drive after an arm is a change
        self._await_ack(self._send("arm"), "arm", source)
        return None

    def unreachable(self) -> str | None:
        """Why there is nothing to arm (no liveliness token from the bridge), or None."""
        if self.bridge_alive:
            return None
        return (
            f"bridge {self.keys.robot_id!r} is not reachable (no liveliness token); nothing to arm"
        )

    def estop(self) -> None:
        """Sent at once, then repeated by `_estop_repeater` until status shows `estop`."""
        self._drive, self._drive_deadline_s = (0.0, 0.0), None
        self._estop_until_s = time.monotonic() + ESTOP_GIVE_UP_S
        self._await_ack(self._send_estop(), "estop", None)
        self._estop_wake.set()

    def _send_estop(self) -> int | None:
        # Block + real time: under congestion the e-stop waits for room instead of being the
        # sample Zenoh drops; express: not batched behind other samples
        return self._send(
            "estop",
            _congestion=zenoh.CongestionControl.BLOCK,
            _priority=zenoh.Priority.REAL_TIME,
        )

    def release(self) -> None:
        self._send("release")

    def mode(self) -> str | None:
        return self._status.get("mode")

    @property
    def status(self) -> dict[str, Any]:
        return dict(self._status)

    @property
    def bridge_restarts(self) -> int:
        return max(0, len(self._boot_ids) - 1)

    def status_age_s(self) -> float | None:
        """Seconds since the bridge's last status (our clock); None before the first."""
        return None if self._status_rx_s is None else time.monotonic() - self._status_rx_s

    def connected(self) -> bool:
        age_s = self.status_age_s()
        return self.bridge_alive and age_s is not None and age_s < STALE_STATUS_S

    def realtime_factor(self) -> float | None:
        """Bridge sim time / bridge wall time over the last RTF_WINDOW_S of state frames; None
        when not measured (no frames, or the link is down)."""
        times = list(self._frame_times)
        if len(times) < 2 or not self.connected():
            return None
        t_end, sim_end = times[-1]
        window = [(t, s) for t, s in times if t >= t_end - RTF_WINDOW_S]
        t_start, sim_start = window[0]
        return (sim_end - sim_start) / (t_end - t_start) if t_end > t_start else None

    def teleop_status(self) -> dict[str, Any]:
        """The operator's view of the link and the lease (GET /api/teleop/status)."""
        status, age_s = self._status, self.status_age_s()
        return {
            "robot_id": self.keys.robot_id,
            "app_operator": self.operator,
            "session_open": self.session_open,
            "bridge_alive": self.bridge_alive,
            "bridge_restarts": self.bridge_restarts,
            "boot_id": status.get("boot_id"),
            "connected": self.connected(),
            "status_age_ms": None if age_s is None else age_s * 1e3,
            "mode": status.get("mode"),
            "operator": status.get("operator"),  # the leaseholder
            "we_hold_lease": status.get("operator") == self.operator,
            "stop_reason": status.get("stop_reason"),
            "estop_by": status.get("estop_by"),
            "last_cmd_age_ms": status.get("last_cmd_age_ms"),
            "rejected": status.get("rejected", {}),
            "rejected_total": status.get("rejected_total", 0),
            "local_rejected": self.local_rejected,
            "last_rejection": self.last_rejection,
            "ticks": status.get("ticks"),
            # the bridge's loop figures, each under its own name (docs/protocol.md "Deadline")
            "overruns": status.get("overruns"),
            "deadline_misses": status.get("deadline_misses"),
            "resyncs": status.get("resyncs"),
            "realtime_factor": self.realtime_factor(),
            "drive": {"v": self._drive[0], "omega": self._drive[1]},
            "drive_timeouts": self.drive_timeouts,
            "deadman": self._deadman_view(),
            "link": self._figures_view(),  # round trip and ack (module docstring, "Figures")
        }

    def _deadman_view(self) -> dict[str, Any]:
        silence = self._silence_s(self._owner)
        lapse = self._lapse
        return {
            "owner": self._owner,
            "watched": self._owner in self._probes,
            "silence_ms": None if silence is None else silence * 1e3,
            "fresh_ms": BROWSER_FRESH_S * 1e3,
            "lapses": self.lapses,
            "stale_dropped": self.stale_dropped,  # commands of silent sources, not sent
            "lapse": None
            if lapse is None
            else {
                "source": lapse["source"],
                "gone": lapse["silence_s"] is None,
                "why": lapse["why"],
                "age_ms": (time.monotonic() - lapse["at_s"]) * 1e3,
            },
        }

    def query_config(self, timeout_s: float = 2.0) -> dict[str, Any] | None:
        session = self._session
        if session is None:
            return None
        for reply in session.get(self.keys.config, timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    # --- zenoh callbacks ----------------------------------------------------------------------
    def _send(
        self,
        kind: str,
        _congestion=zenoh.CongestionControl.DROP,
        _priority=zenoh.Priority.DATA,
        **body: Any,
    ) -> int | None:
        """Send one command; its seq, or None when there is no session (nothing sent)."""
        # seq and put under one lock: the API's, the UI's, the heartbeat's and the e-stop's
        # threads all send, and the bridge rejects a seq that arrives after a higher one. Every
        # command the app sends goes through here (tests/bridge/test_remote_stream.py).
        with self._lock:
            if self._session is None:
                return None
            self._seq += 1
            seq = self._seq
            # `t`: the bridge judges only its variation (`stale_time`), so a clock that never
            # steps; a wall clock set back by NTP would make every later command look stale
            payload = proto.encode_command(kind, self.operator, seq, time.monotonic(), **body)
            with self._sent_lock:
                self._sent.append((seq, time.monotonic()))
            self._session.put(
                self.keys.cmd(kind, self.operator),
                payload,
                congestion_control=_congestion,
                priority=_priority,
                express=_priority == zenoh.Priority.REAL_TIME,
            )
        if self._recorder is not None and kind != "heartbeat":
            t_s = self._frame.t_sim_s if self._frame is not None else 0.0
            self._recorder.record_command(t_s, {"type": f"remote/{kind}", **body}, None)
        return seq

    # --- figures: round trip and ack (module docstring, "Figures") ----------------------------
    def _await_ack(self, seq: int | None, kind: str, source: str | None) -> None:
        if seq is None:
            return
        probe = self._rtt_probes.get(source) if source is not None else None
        try:
            link_rtt_s = probe() if probe is not None else None
        except Exception:  # noqa: BLE001 — a figure, never a reason to drop the command
            link_rtt_s = None
        self._pending_ack = {
            "seq": seq,
            "kind": kind,
            "source": source,
            "sent_s": time.monotonic(),
            "link_rtt_s": link_rtt_s,
        }

    def _take_figures(self, status: dict[str, Any], rx_s: float) -> None:
        """Round trip and ack from one status, received at `rx_s` (our clock)."""
        ours = status.get("operator") == self.operator
        raw_seq, raw_age = status.get("last_cmd_seq"), status.get("last_cmd_age_ms")
        # JSON: an int, never a bool or a float
        last_seq = raw_seq if type(raw_seq) is int else None
        age_ms = raw_age if type(raw_age) in (int, float) else None
        if ours and last_seq is not None and age_ms is not None and last_seq != self._rtt_seq:
            with self._sent_lock:  # the senders append meanwhile
                sent = list(self._sent)
            sent_s = next((t for q, t in reversed(sent) if q == last_seq), None)
            if sent_s is not None:
                self._rtt_seq = last_seq
                self._rtts_s.append(rx_s - sent_s - age_ms * 1e-3)
        pending = self._pending_ack
        if pending is None:
            return
        if pending["kind"] == "estop":
            acked = status.get("mode") == "estop"
        else:
            acked = ours and last_seq is not None and last_seq >= pending["seq"]
        if acked:
            self._pending_ack = None
            self._last_ack = {**pending, "ack_s": rx_s - pending["sent_s"], "at_s": rx_s}

    def _figures_view(self) -> dict[str, Any]:
        rtts_ms = np.array(self._rtts_s) * 1e3
        ack = self._last_ack
        last_command = None
        if ack is not None:
            link_ms = None if ack["link_rtt_s"] is None else ack["link_rtt_s"] * 1e3
            app_ms = ack["ack_s"] * 1e3
            last_command = {
                "kind": ack["kind"],
                "source": ack["source"],
                "seq": ack["seq"],
                "app_to_ack_ms": app_ms,  # the app got it → a status showed the bridge took it
                "link_rtt_ms": link_ms,  # the source's own link (a tab's websocket ping)
                # + half the tab's ping: an estimate of the key's way to the app
                "key_to_ack_ms": app_ms + (link_ms / 2 if link_ms is not None else 0.0),
                "age_ms": (time.monotonic() - ack["at_s"]) * 1e3,
            }
        pending = self._pending_ack
        return {
            "rtt_ms": float(rtts_ms[-1]) if len(rtts_ms) else None,
            "rtt_p50_ms": float(np.median(rtts_ms)) if len(rtts_ms) else None,
            "rtt_max_ms": float(rtts_ms.max()) if len(rtts_ms) else None,
            "rtt_samples": len(rtts_ms),
            "last_command": last_command,
            "unacked_ms": None if pending is None else (time.monotonic() - pending["sent_s"]) * 1e3,
        }

    def _on_bridge_token(self, sample: zenoh.Sample) -> None:
        self.bridge_alive = sample.kind == zenoh.SampleKind.PUT
        self._changes += 1

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = proto.decode_status(sample.payload.to_bytes())
        except (proto.ProtocolError, ValueError):
            return
        boot = status.get("boot_id")
        if boot and (not self._boot_ids or self._boot_ids[-1] != boot):
            self._boot_ids.append(boot)
            self._frame_times.clear()  # a new bridge's clocks start afresh
        rx_s = time.monotonic()
        self._take_figures(status, rx_s)
        self._status = status
        self._status_rx_s = rx_s
        self._changes += 1

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            frame = proto.decode_state(sample.payload.to_bytes())
        except proto.ProtocolError:
            return
        self._frame = frame
        self._frame_times.append((frame.t_bridge_s, frame.t_sim_s))

    # --- threads ------------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        while not self._stop.wait(self._heartbeat_period_s):
            if not self._holds_lease():
                continue  # not our lease: heartbeats would only be rejected and counted
            if not self._owner_alive():
                continue  # deadman: stopped (`_owner_alive` told the bridge)
            self._expire_drive()
            v, omega = self._drive
            if (v or omega) and self.mode() == "armed":
                self._send("drive", v=v, omega=omega)
            else:  # a halted bridge would count a drive `not_armed`; a heartbeat is accepted
                self._send("heartbeat")

    def _expire_drive(self) -> None:
        """A non-zero drive not refreshed within DRIVE_TIMEOUT_S brakes to Drive(0, 0), as in
        the local sim (server/loop.py): one drive (0, 0) is sent, heartbeats follow."""
        deadline = self._drive_deadline_s
        if deadline is None or time.monotonic() <= deadline:
            return
        self._drive, self._drive_deadline_s = (0.0, 0.0), None
        self.drive_timeouts += 1
        self._changes += 1
        self._send("drive", v=0.0, omega=0.0)

    def _estop_repeater(self) -> None:
        while not self._stop.is_set():
            until = self._estop_until_s
            if until is None or time.monotonic() > until or self.mode() == "estop":
                self._estop_until_s = None
                self._estop_wake.wait()
                self._estop_wake.clear()
                continue
            self._send_estop()
            self._stop.wait(ESTOP_REPEAT_S)

    def _holds_lease(self) -> bool:
        """Ours per the bridge's status, or an arm just sent that status has not shown yet
        (the 200 ms watchdog starts at the arm; status comes every 50 ms)."""
        if self._status.get("operator") == self.operator:
            return True
        armed_s = self._arm_sent_s
        return armed_s is not None and time.monotonic() - armed_s < ARM_GRACE_S

    def _publish(self) -> None:
        last = None
        while not self._stop.wait(self._publish_period_s):
            # a new frame, a new status or a liveliness change: a dead bridge sends no frames,
            # and the app must still show that it went away
            mark = (
                id(self._frame),
                self._changes,
                (age_s := self.status_age_s()) is not None and age_s > STALE_STATUS_S,
            )
            if mark == last:
                continue
            last = mark
            self._snapshot = self._make_snapshot()
            self._record(self._snapshot)
            for callback in list(self._subscribers):
                try:
                    callback(self._snapshot)
                except Exception:  # noqa: BLE001 — one bad viewer must not stop the others
                    log.exception("snapshot subscriber %r failed", callback)

    def _record(self, snap: Snapshot) -> None:
        if self._recorder is not None and self._frame is not None:
            self._recorder.record_state(snap.t_s, snap.qpos, snap.qvel)
            self._recorder.record_diagnostics(snap.t_s, snap.diagnostics)

    def _make_snapshot(self) -> Snapshot:
        frame, status, robot = self._frame, self._status, self._robot
        qpos = self._qpos0.copy()
        qvel = np.zeros(robot.mj_model.nv)
        diag: dict[str, Any] = {}
        if frame is not None:
            qpos_r, qvel_r = robot.pin_to_mj(frame.q, frame.v)
            qpos[: len(qpos_r)], qvel[: len(qvel_r)] = qpos_r, qvel_r
            diag = {k: (v if np.isfinite(v) else None) for k, v in frame.diag_dict().items()}
        remote = self.teleop_status()
        diag["remote"] = remote
        self._snap_seq += 1
        qpos.setflags(write=False)
        qvel.setflags(write=False)
        v, omega = self._drive
        return Snapshot(
            seq=self._snap_seq,
            t_s=frame.t_sim_s if frame else 0.0,
            qpos=qpos,
            qvel=qvel,
            paused=False,
            speed=None,  # the bridge runs its own clock: no speed factor to claim
            realtime_factor=remote["realtime_factor"],  # measured from state frames, or None
            tick_us_p50=_tick_p50_us(status),
            fallen=status.get("mode") == "fallen",
            targets={"goal": None, "drive": {"v": v, "omega": omega}, "ee": {}, "gaze": None},
            task_params={},
            mpc_params={},
            diagnostics=diag,
            ghost_qpos=None,
            rejected_commands=int(status.get("rejected_total", 0)) + self.local_rejected,
            robot=robot.name,
            tick_count=int(status.get("ticks", 0)),
            overruns=int(status.get("overruns") or 0),  # ticks whose compute exceeded 1 ms
            accepted_commands=int(status.get("accepted", 0)),
            last_rejection=self.last_rejection,
            drive_timeouts=self.drive_timeouts,
            drive_timeout_s=DRIVE_TIMEOUT_S,
            tau_nm=_frozen_or_none(frame.tau_nm if frame else None),  # the bridge's torques
            tau_limit_nm=self._tau_limit_nm,
        )


def _gone() -> None:
    """The probe of a client that disconnected."""
    return None


def _tick_p50_us(status: dict[str, Any]) -> float | None:
    """The bridge's median tick time over its last 1000 ticks (status `tick_profile_us`)."""
    tick = (status.get("tick_profile_us") or {}).get("tick") or {}
    p50 = tick.get("p50")
    return float(p50) if isinstance(p50, int | float) else None
