"""Helpers for the bridge tests: free ports, the bridge as a real subprocess, a status watcher,
and a pausable TCP relay that plays the network (drop the link, stall it)."""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from server import protocol as proto
from server.bridge import zenoh_config

REPO = Path(__file__).resolve().parents[2]
DEV_CONTROLLER = "tests.bridge.dev_controller:HoldController"
CONFIG_DIR = REPO / "config" / "zenoh"


def hierarchical_available() -> bool:
    try:
        import controllers.hierarchical  # noqa: F401
    except ModuleNotFoundError:
        return False
    return True


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_bridge(
    port: int,
    robot_id: str,
    *,
    robot: str = "wip7",
    controller: str = DEV_CONTROLLER,
    extra: list[str] | None = None,
    listen: bool = True,
) -> subprocess.Popen:
    args = [
        sys.executable,
        "-m",
        "server.cli",
        "bridge",
        "--robot",
        robot,
        "--robot-id",
        robot_id,
        "--controller",
        controller,
        *(extra or []),
    ]
    if listen:
        args += ["--listen", f"tcp/127.0.0.1:{port}"]
    if controller == DEV_CONTROLLER:
        args += ["--fall-pitch-rad", "100"]  # the stand-in does not balance
    return subprocess.Popen(
        args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def start_operator(
    endpoint: str,
    robot_id: str,
    name: str = "op",
    hz: float = 50.0,
    v: float = 0.3,
    extra: list[str] | None = None,
) -> subprocess.Popen:
    args = [
        sys.executable,
        "-m",
        "tests.bridge.operator_proc",
        "--connect",
        endpoint,
        "--robot-id",
        robot_id,
        "--name",
        name,
        "--hz",
        str(hz),
        "--v",
        str(v),
        *(extra or []),
    ]
    return subprocess.Popen(
        args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def wait_line(proc: subprocess.Popen, text: str, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if text in line:
            return
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"process never printed {text!r} (rc={proc.poll()})")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def secure_config(
    who: str, certs_dir, endpoint: str, profile: str | None = None, **overrides
) -> zenoh.Config:
    """The shipped profile `profile` (default `who`'s) with `who`'s certificate and password
    (tools/gen_test_certs.sh), absolute cert paths and the test's endpoint."""
    config = zenoh.Config.from_file(str(CONFIG_DIR / f"secure-{profile or who}.json5"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    tls = {
        "root_ca_certificate": str(certs_dir / "ca.pem"),
        "connect_private_key": str(certs_dir / f"{who}-key.pem"),
        "connect_certificate": str(certs_dir / f"{who}.pem"),
    }
    for key, value in {**tls, **overrides}.items():
        config.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    if profile not in (None, who):
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(who))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(f"{who}-test-password"))
    return config


class Watcher:
    """A client session (or a given config) that keeps the bridge's latest status."""

    def __init__(
        self, robot_id: str, endpoint: str | None = None, config: zenoh.Config | None = None
    ):
        self.keys = proto.Keys(robot_id)
        if config is None:
            config = zenoh_config(None, mode="client", listen=[], connect=[endpoint])
        self.session = zenoh.open(config)
        self.status: dict[str, Any] = {}
        self.statuses: list[dict[str, Any]] = []
        self.frames: list[proto.StateFrame] = []
        self._subs = [
            self.session.declare_subscriber(self.keys.status, self._on_status),
            self.session.declare_subscriber(self.keys.state, self._on_state),
        ]

    def _on_status(self, sample: zenoh.Sample) -> None:
        self.status = proto.decode_status(sample.payload.to_bytes())
        self.statuses.append(self.status)

    def _on_state(self, sample: zenoh.Sample) -> None:
        self.frames.append(proto.decode_state(sample.payload.to_bytes()))

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self.status
            if status and pred(status):
                return status
            time.sleep(0.005)
        raise AssertionError(f"status never matched; last: {self.status}")

    def put(self, kind: str, payload: bytes, operator: str | None = None) -> None:
        """Put under `cmd/<operator>/<kind>`; `operator` defaults to the payload's envelope
        name (or `op` for a payload that is not JSON)."""
        self.session.put(self.keys.cmd(kind, operator or _envelope_name(payload)), payload)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.session.close()


def _envelope_name(payload: bytes) -> str:
    try:
        name = json.loads(payload).get("operator")
    except (ValueError, AttributeError):
        return "op"
    return name if isinstance(name, str) and proto.valid_name(name) else "op"


class Relay:
    """TCP relay 127.0.0.1:listen_port → 127.0.0.1:target_port. `stall()` stops forwarding
    (bytes queue up in the kernel), `resume()` flushes them, `drop()` closes every link."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self._flowing = threading.Event()
        self._flowing.set()
        self._conns: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while True:
            self._flowing.wait()
            try:
                data = src.recv(65536)
                if not data:
                    break
                self._flowing.wait()
                dst.sendall(data)
            except OSError:
                break
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def stall(self) -> None:
        self._flowing.clear()

    def resume(self) -> None:
        self._flowing.set()

    def drop(self) -> None:
        for s in self._conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        self._conns.clear()

    def close(self) -> None:
        self.drop()
        self.server.close()


class Peer:
    """An operator in this process: its own session, its name in the keys, its own seq. While
    `drive_v` is set (after `arm()`) a thread keeps the lease fed at `hz` like the app does."""

    def __init__(
        self,
        robot_id: str,
        name: str,
        endpoint: str | None = None,
        config: zenoh.Config | None = None,
        token: bool = True,
        hz: float = 50.0,
    ):
        self.keys, self.name, self.seq = proto.Keys(robot_id), name, 0
        if config is None:
            config = zenoh_config(None, mode="client", listen=[], connect=[endpoint])
        self.session = zenoh.open(config)
        self.token = (
            self.session.liveliness().declare_token(self.keys.alive_operator(name))
            if token
            else None
        )
        self.drive_v: float | None = None
        self._period_s, self._stop = 1.0 / hz, threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._feed, daemon=True)
        self._thread.start()

    def send(self, kind: str, *, seq: int | None = None, key_name: str | None = None, **body):
        """One command; `seq` forges the sequence number, `key_name` the key's identity."""
        with self._lock:
            self.seq += 1
            n = self.seq if seq is None else seq
            payload = proto.encode_command(kind, self.name, n, time.time(), **body)
        estop = kind == "estop"
        self.session.put(
            self.keys.cmd(kind, key_name or self.name),
            payload,
            congestion_control=zenoh.CongestionControl.BLOCK
            if estop
            else zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME if estop else zenoh.Priority.DATA,
            express=estop,
        )

    def _feed(self) -> None:
        while not self._stop.wait(self._period_s):
            v = self.drive_v
            if v is not None:
                self.send("drive", v=v, omega=0.0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        with contextlib.suppress(Exception):
            self.session.close()


class PageBeat:
    """What the remote UI's page script does for a tab (web/liveness.py), for a wire-level
    client: a page id for viser's socket URL (`url_for_viser`) and a heartbeat socket sending
    `visible` every BEAT_PERIOD_S from a thread until `close()` (or `hidden` once `hide()`)."""

    def __init__(self, ui_url: str):
        import secrets

        from websockets.sync.client import connect

        from web.liveness import BEAT_PERIOD_S, LIVENESS_PATH, PAGE_QUERY

        self.page = secrets.token_hex(16)
        base = ui_url.rstrip("/")
        self.url_for_viser = f"{base}/?{PAGE_QUERY}={self.page}"
        ws_url = base.replace("http://", "ws://") + f"{LIVENESS_PATH}?{PAGE_QUERY}={self.page}"
        self.ws = connect(ws_url, open_timeout=10)
        self.visible = True
        self._period_s = BEAT_PERIOD_S
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with contextlib.suppress(Exception):  # the socket closed: the page went away
            while not self._stop.wait(self._period_s):
                self.ws.send("visible" if self.visible else "hidden")

    def hide(self) -> None:
        self.visible = False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        with contextlib.suppress(Exception):
            self.ws.close()
