"""`RemoteLoop`: the app's loop when it drives a remote bridge (`wheelie serve --remote ID`).

Same interface as server.loop.SimLoop — `start()`, `stop()`, `submit(cmd)`, `snapshot()`,
`subscribe(cb)` — so the UI and the API do not know the difference: snapshots are built from the
bridge's `state` and `status`, commands go over Zenoh (docs/protocol.md).

The operator's side of the safety contract: a liveliness token
`wheelie/<id>/alive/operator/<name>`, and while it holds the lease a `cmd/heartbeat` (or the
current `cmd/drive`, repeated) at `heartbeat_hz` so the bridge's 200 ms watchdog stays fed.
Commands go to `cmd/<name>/<kind>`: `<name>` must be the identity of the app's credentials in
the secure profile (the router's ACL drops anything else). An e-stop is the one command sent
reliably: congestion control Block at real-time priority, repeated every 20 ms from its own
thread until the bridge's status shows `estop` (an arm cancels the repeats).
A bridge restart is noticed by its liveliness token (`alive/bridge` DELETE then PUT) and by a new
`boot_id` in `status`; both show in `snapshot().diagnostics["remote"]`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from robots import Robot
from server import commands as sc
from server import protocol as proto
from server.bridge import DEFAULT_ENDPOINT, zenoh_config
from server.loop import Snapshot

log = logging.getLogger(__name__)
STALE_STATUS_S = 0.5  # no status for this long (10 periods at 20 Hz): the link is down
ARM_GRACE_S = 0.5
ESTOP_REPEAT_S = 0.02  # an e-stop is re-sent this often until status shows `estop`
ESTOP_GIVE_UP_S = 10.0  # ... or for this long (a bridge that never answers: keep the last word)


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
        self._status: dict[str, Any] = {}
        self._status_rx_s: float | None = None  # our monotonic clock at the last status
        self._arm_sent_s: float | None = None
        self._estop_until_s: float | None = None  # repeat the e-stop until then (or confirmed)
        self._estop_wake = threading.Event()
        self._changes = 0  # bumped by every status / liveliness change: snapshot is stale
        self._frame: proto.StateFrame | None = None
        self._boot_ids: list[str] = []
        self.bridge_alive = False
        self.local_rejected = 0
        self.last_rejection: str | None = None
        self._snap_seq = 0
        self._subscribers: list[Callable[[Snapshot], None]] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._qpos0 = robot.initial_qpos()
        self._snapshot = self._make_snapshot()

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        connect = (
            self._connect
            if self._connect is not None
            else (None if self._config_path else [DEFAULT_ENDPOINT])
        )
        config = zenoh_config(
            self._config_path,
            mode="client",
            listen=[] if self._config_path is None else None,
            connect=connect,
        )
        self._session = s = zenoh.open(config)
        k = self.keys
        self._entities = [
            s.liveliness().declare_token(k.alive_operator(self.operator)),
            s.liveliness().declare_subscriber(k.alive_bridge, self._on_bridge_token, history=True),
            s.declare_subscriber(k.status, self._on_status),
            s.declare_subscriber(k.state, self._on_state),
        ]
        self._threads = [
            threading.Thread(target=self._heartbeat, daemon=True),
            threading.Thread(target=self._publish, daemon=True),
            threading.Thread(target=self._estop_repeater, daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._estop_wake.set()
        for thread in self._threads:
            thread.join(timeout_s)
        if self._session is not None:
            self._session.close()

    # --- SimLoop interface --------------------------------------------------------------------
    def submit(self, cmd: sc.Command) -> None:
        """Send a command (never raises): commands without a remote twin are counted rejected."""
        try:
            kind, body = proto.wire_from_server_command(cmd)
        except proto.ProtocolError as exc:
            self.local_rejected += 1
            self.last_rejection = str(exc)
            return
        if kind == "drive":
            self._drive = (body["v"], body["omega"])
            if self.auto_arm and self.mode() != "armed":
                self.arm()
        self._send(kind, **body)

    def snapshot(self) -> Snapshot:
        return self._snapshot

    @property
    def robot(self) -> Robot:
        return self._robot

    def subscribe(self, callback: Callable[[Snapshot], None]) -> Callable[[], None]:
        self._subscribers.append(callback)
        return lambda: self._subscribers.remove(callback) if callback in self._subscribers else None

    # --- operator actions ---------------------------------------------------------------------
    def arm(self) -> str | None:
        """Ask the bridge for the lease; None when sent, else why not (`unreachable()`, with
        nothing sent: the one refusal the API's 503 and the UI's notice both show; returned,
        not asked again, since the liveliness callback may change it in between)."""
        refusal = self.unreachable()
        if refusal is not None:
            return refusal
        self._drive = (0.0, 0.0)
        self._estop_until_s = None  # the operator re-arms: a late e-stop repeat must not follow
        self._arm_sent_s = time.monotonic()  # heartbeats start now, before status confirms
        self._send("arm")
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
        self._drive = (0.0, 0.0)
        self._estop_until_s = time.monotonic() + ESTOP_GIVE_UP_S
        self._send_estop()
        self._estop_wake.set()

    def _send_estop(self) -> None:
        # Block + real time: under congestion the e-stop waits for room instead of being the
        # sample Zenoh drops; express: not batched behind other samples
        self._send(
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

    def teleop_status(self) -> dict[str, Any]:
        """The operator's view of the link and the lease (GET /api/teleop/status)."""
        status, age_s = self._status, self.status_age_s()
        return {
            "robot_id": self.keys.robot_id,
            "app_operator": self.operator,
            "bridge_alive": self.bridge_alive,
            "bridge_restarts": self.bridge_restarts,
            "boot_id": status.get("boot_id"),
            "connected": self.bridge_alive and age_s is not None and age_s < STALE_STATUS_S,
            "status_age_ms": None if age_s is None else age_s * 1e3,
            "mode": status.get("mode"),
            "operator": status.get("operator"),  # the leaseholder
            "we_hold_lease": status.get("operator") == self.operator,
            "stop_reason": status.get("stop_reason"),
            "last_cmd_age_ms": status.get("last_cmd_age_ms"),
            "rejected": status.get("rejected", {}),
            "rejected_total": status.get("rejected_total", 0),
            "local_rejected": self.local_rejected,
            "last_rejection": self.last_rejection,
            "deadline_misses": status.get("deadline_misses"),
            "ticks": status.get("ticks"),
            "drive": {"v": self._drive[0], "omega": self._drive[1]},
        }

    def query_config(self, timeout_s: float = 2.0) -> dict[str, Any] | None:
        for reply in self._session.get(self.keys.config, timeout=timeout_s):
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
    ) -> None:
        if self._session is None:
            return
        # seq and put under one lock: the API's, the UI's, the heartbeat's and the e-stop's
        # threads all send, and the bridge rejects a seq that arrives after a higher one
        with self._lock:
            self._seq += 1
            payload = proto.encode_command(kind, self.operator, self._seq, time.time(), **body)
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
        self._status = status
        self._status_rx_s = time.monotonic()
        self._changes += 1

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            self._frame = proto.decode_state(sample.payload.to_bytes())
        except proto.ProtocolError:
            return

    # --- threads ------------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        while not self._stop.wait(self._heartbeat_period_s):
            if not self._holds_lease():
                continue  # not our lease: heartbeats would only be rejected and counted
            v, omega = self._drive
            if v or omega:
                self._send("drive", v=v, omega=omega)
            else:
                self._send("heartbeat")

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
                self.status_age_s() is not None and self.status_age_s() > STALE_STATUS_S,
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
        diag["remote"] = self.teleop_status()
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
            speed=1.0,
            realtime_factor=1.0 if frame else 0.0,
            tick_us_p50=diag.get("tick_us") or 0.0,
            fallen=status.get("mode") == "fallen",
            targets={"goal": None, "drive": {"v": v, "omega": omega}, "ee": {}, "gaze": None},
            task_params={},
            mpc_params={},
            diagnostics=diag,
            ghost_qpos=None,
            rejected_commands=int(status.get("rejected_total", 0)) + self.local_rejected,
            robot=robot.name,
            tick_count=int(status.get("ticks", 0)),
            overruns=int(status.get("deadline_misses", 0)),
            accepted_commands=int(status.get("accepted", 0)),
            last_rejection=self.last_rejection,
        )
