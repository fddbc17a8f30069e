"""The browser UI of `wheelie serve --remote` end to end: a bridge subprocess (the stand-in
controller on wip7), the app as its own subprocess, real Zenoh, real HTTP and two viser
websocket clients speaking the browser's wire format (tests/web/webkit.WireClient), which here
also decode what the server sends (the GUI each client sees, its notifications).

Pressing Arm in the operator's "Remote robot" folder arms the bridge; an observer's Arm is
ignored but its E-stop latches the bridge in 'estop'; sim-only controls are disabled even for
the operator; a bridge restart shows a "re-arm" notification and banner."""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import bridge_harness as h
import httpx
import msgspec.msgpack
import pytest
import zstandard
from test_remote_app import poll, start_app

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "web"))
from webkit import WireClient  # noqa: E402

pytestmark = pytest.mark.e2e

SIM_ONLY = (
    "Play",
    "Pause",
    "Reset",
    "Step",
    "Speed ×",
    "Controller",
    "Compare (decoupled ghost)",
    "Robot",
    "Scenario",
    "Push",
)


class GuiMirror(WireClient):
    """A WireClient that keeps the GUI the server built for it: components by uuid (their
    props, with later GuiUpdateMessage updates applied) and the notifications shown."""

    def __init__(self, url: str):
        self.components: dict[str, dict[str, Any]] = {}
        self.notifications: list[dict[str, Any]] = []
        self._lock = threading.RLock()
        self.beat = h.PageBeat(url)  # a tab is alive only while its page beats visible
        super().__init__(self.beat.url_for_viser)

    def close(self) -> None:
        self.beat.close()
        super().close()

    def _drain(self) -> None:
        try:
            for frame in self.ws:
                self.received_bytes += len(frame)
                for message in _decode(frame):
                    self._apply(message)
        except Exception:  # noqa: BLE001 — the connection went away: nothing more to read
            return

    def _apply(self, message: dict[str, Any]) -> None:
        kind = message.get("type", "")
        with self._lock:
            if kind.startswith("Gui") and kind.endswith("Message") and "props" in message:
                self.components[message["uuid"]] = {"type": kind, **message["props"]}
            elif kind == "GuiUpdateMessage" and message["uuid"] in self.components:
                self.components[message["uuid"]].update(message["updates"])
            elif kind == "GuiRemoveMessage":
                self.components.pop(message["uuid"], None)
            elif kind == "NotificationShowMessage":
                self.notifications.append(message["props"])
            elif kind == "ResetGuiMessage":
                self.components.clear()

    def find(self, label: str, kind: str = "GuiButtonMessage") -> tuple[str, dict[str, Any]]:
        with self._lock:
            found = [
                (u, c)
                for u, c in self.components.items()
                if c.get("label") == label and c["type"] == kind
            ]
        assert len(found) == 1, f"{len(found)} {kind} labelled {label!r}"
        return found[0]

    def wait_find(self, label: str, kind: str = "GuiButtonMessage", timeout_s: float = 20.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if any(
                    c.get("label") == label and c["type"] == kind for c in self.components.values()
                ):
                    return self.find(label, kind)
            time.sleep(0.05)
        raise AssertionError(f"no {kind} labelled {label!r} arrived")

    def markdown(self) -> str:
        with self._lock:
            return "\n".join(
                c.get("_markdown", "")
                for c in self.components.values()
                if c["type"] == "GuiMarkdownMessage"
            )

    def click(self, label: str) -> None:
        self.set_gui_value(self.find(label)[0], True)

    def titles(self) -> list[str]:
        with self._lock:
            return [n["title"] for n in self.notifications]


def _decode(frame: bytes) -> list[dict[str, Any]]:
    """viser's server→client frame: sizes (2 × uint64 LE), zstd msgpack, binary buffers."""
    if not isinstance(frame, bytes) or len(frame) < 16:
        return []
    size = int.from_bytes(frame[:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        frame[16 : 16 + compressed], max_output_size=size
    )
    return list(msgspec.msgpack.decode(inner).get("messages", ()))


def wait_until(pred, what: str, timeout_s: float = 15.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"never: {what}")


@pytest.fixture
def ports():
    return {"zenoh": h.free_port(), "api": h.free_port(), "ui": h.free_port()}


def test_remote_panel_arms_estops_and_warns_of_a_restart(ports, tmp_path):
    robot_id = "wip-ui"
    bridge = h.start_bridge(ports["zenoh"], robot_id)
    h.wait_line(bridge, "wheelie bridge:")
    watcher = h.Watcher(robot_id, f"tcp/127.0.0.1:{ports['zenoh']}")
    app = start_app(ports["zenoh"], robot_id, ports["api"], ports["ui"], str(tmp_path))
    clients: list[GuiMirror] = []
    try:
        h.wait_line(app, "API:", timeout_s=60.0)
        api = httpx.Client(base_url=f"http://127.0.0.1:{ports['api']}", timeout=5.0)
        poll(api, "/api/teleop/status", lambda s: s["connected"])
        url = f"http://127.0.0.1:{ports['ui']}"
        operator = GuiMirror(url)
        clients.append(operator)
        operator.wait_find("E-stop")
        observer = GuiMirror(url)  # connects second: observes
        clients.append(observer)
        observer.wait_find("E-stop")

        # the panel: live status, operator-only lease buttons, sim-only controls dead
        wait_until(lambda: "mode **idle**" in operator.markdown(), "the panel shows idle")
        assert not operator.find("Arm")[1]["disabled"]
        assert observer.find("Arm")[1]["disabled"] and observer.find("Release")[1]["disabled"]
        assert not observer.find("E-stop")[1]["disabled"], "E-stop is for every client"
        for label in SIM_ONLY:
            found = [c for c in operator.components.values() if c.get("label") == label]
            assert found and all(c["disabled"] for c in found), (label, found)

        operator.click("Arm")
        armed = watcher.wait(lambda s: s["mode"] == "armed")
        assert armed["operator"] == "pilot"
        wait_until(
            lambda: (
                "mode **armed**" in observer.markdown()
                and "leaseholder** pilot (this app)" in observer.markdown()
            ),
            "the observer sees the lease",
        )
        time.sleep(0.5)  # the app's heartbeats keep it armed past the 200 ms watchdog
        assert watcher.status["mode"] == "armed", watcher.status

        observer.click("Release")  # read-only: nothing is sent
        operator.click("Pause")  # sim-only, unwired: never reaches the loop (else counted there)
        time.sleep(0.3)
        assert watcher.status["mode"] == "armed"
        view = api.get("/api/teleop/status").json()
        assert view["local_rejected"] == 0 and view["mode"] == "armed"

        observer.click("E-stop")
        stopped = watcher.wait(lambda s: s["mode"] == "estop")
        assert stopped["stop_reason"] == "estop"
        wait_until(lambda: "E-stop" in operator.titles(), "the operator is told of the e-stop")
        observer.click("Arm")  # an observer cannot undo it
        time.sleep(0.3)
        assert watcher.status["mode"] == "estop"

        # the bridge restarts: every client is told to re-arm, the banner stays until armed
        bridge.send_signal(signal.SIGKILL)
        bridge.wait()
        wait_until(lambda: "Bridge not connected" in operator.titles(), "link-lost notice")
        assert "Bridge not connected" in operator.markdown()
        bridge = h.start_bridge(ports["zenoh"], robot_id)
        h.wait_line(bridge, "wheelie bridge:")
        for client in (operator, observer):
            wait_until(
                lambda c=client: "Bridge restarted: re-arm" in c.titles(),
                "restart notice",
                timeout_s=20.0,
            )
        wait_until(lambda: "Bridge restarted: re-arm" in operator.markdown(), "re-arm banner")
        operator.click("Arm")
        watcher.wait(lambda s: s["mode"] == "armed")
        wait_until(lambda: "re-arm" not in operator.markdown(), "banner cleared once armed")
    finally:
        for client in clients:
            client.close()
        watcher.close()
        h.stop(app)
        h.stop(bridge)
