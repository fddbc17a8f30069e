"""`wheelie serve --remote` end to end: a bridge subprocess (MuJoCo twin, the hierarchical
controller on wip7) and the app as its own subprocess, real Zenoh and real HTTP on free loopback
ports. The app's API drives the twin (refreshing its drive, which otherwise expires after 0.5 s
as in the local sim), `/api/state` shows only figures the bridge measured, killing the app stops
the robot balanced, and a bridge restart shows in the app's API."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import bridge_harness as h
import httpx
import pytest

HIERARCHICAL = "controllers.hierarchical:HierarchicalController"
pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(
        not h.hierarchical_available(), reason="needs controllers.hierarchical (balancing)"
    ),
]


def start_app(
    zenoh_port: int,
    robot_id: str,
    api_port: int,
    ui_port: int | None,
    runs_dir: str,
    operator: str = "pilot",
) -> subprocess.Popen:
    args = [
        sys.executable,
        "-m",
        "server.cli",
        "serve",
        "--robot",
        "wip7",
        "--remote",
        robot_id,
        "--zenoh-connect",
        f"tcp/127.0.0.1:{zenoh_port}",
        "--operator",
        operator,
        "--api-port",
        str(api_port),
        "--runs-dir",
        runs_dir,
    ]
    args += ["--no-ui"] if ui_port is None else ["--ui-port", str(ui_port)]
    return subprocess.Popen(
        args, cwd=h.REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def poll(client: httpx.Client, path: str, pred, timeout_s: float = 15.0) -> dict:
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = client.get(path).json()
        if pred(last):
            return last
        time.sleep(0.02)
    raise AssertionError(f"{path} never matched; last: {last}")


def remote_view(state: dict) -> dict:
    return state["diagnostics"]["remote"]


def arm(api: httpx.Client) -> dict:
    poll(api, "/api/teleop/status", lambda s: s["connected"])
    assert api.post("/api/teleop/arm").status_code == 202
    poll(api, "/api/teleop/status", lambda s: s["mode"] == "armed" and s["we_hold_lease"])
    return poll(api, "/api/state", lambda s: remote_view(s)["mode"] == "armed")


class DriveRefresher:
    """An API client holding a speed: PUT /api/drive every `period_s` (an API drive expires
    0.5 s after its last refresh, docs/protocol.md "The app side")."""

    def __init__(self, api: httpx.Client, v_mps: float, period_s: float = 0.1):
        self._api, self._v_mps, self._period_s = api, v_mps, period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._api.put("/api/drive", json={"v": self._v_mps, "omega": 0.0})
            except httpx.HTTPError:
                return  # the app went away (the test kills it)
            self._stop.wait(self._period_s)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def check_measured_figures(state: dict, bridge_status: dict) -> None:
    """`/api/state` claims no speed or real-time factor it did not measure, and shows the
    bridge's loop counters under their own names."""
    remote = remote_view(state)
    assert state["speed"] is None  # the bridge runs its own clock: no speed factor
    rtf = state["realtime_factor"]
    assert rtf == remote["realtime_factor"]
    assert rtf is None or 0.05 < rtf < 20.0, rtf  # measured from the state frames
    for name in ("overruns", "deadline_misses", "resyncs"):
        assert isinstance(remote[name], int), (name, remote[name])
        assert remote[name] <= bridge_status[name] + 1000, name  # the same counter, a bit older
    assert state["overruns"] == remote["overruns"]


@pytest.fixture
def ports():
    return {"zenoh": h.free_port(), "api": h.free_port(), "ui": h.free_port()}


def test_app_drives_the_twin_and_dying_app_stops_it_balanced(ports, tmp_path):
    robot_id = "wip-app"
    bridge = h.start_bridge(ports["zenoh"], robot_id, controller=HIERARCHICAL)
    h.wait_line(bridge, "wheelie bridge:", timeout_s=60.0)
    watcher = h.Watcher(robot_id, f"tcp/127.0.0.1:{ports['zenoh']}")
    app = start_app(ports["zenoh"], robot_id, ports["api"], ports["ui"], str(tmp_path))
    try:
        h.wait_line(app, "API:", timeout_s=60.0)
        api = httpx.Client(base_url=f"http://127.0.0.1:{ports['api']}", timeout=5.0)
        assert httpx.get(f"http://127.0.0.1:{ports['ui']}", timeout=5.0).status_code == 200
        start = arm(api)
        refresher = DriveRefresher(api, 0.3)
        # the twin moves: the bridge's status and the app's snapshot (its telemetry) agree
        moving = watcher.wait(
            lambda s: (s["v"] or 0.0) > 0.1 and s["mode"] == "armed", timeout_s=20.0
        )
        state = poll(api, "/api/state", lambda s: s["qpos"][0] > start["qpos"][0] + 0.05)
        assert state["robot"] == "wip7" and remote_view(state)["operator"] == "pilot"
        check_measured_figures(state, watcher.status)
        assert remote_view(state)["drive_timeouts"] == 0  # refreshed: never expired
        assert api.post("/api/pause").status_code == 202  # no remote twin: counted locally
        poll(api, "/api/teleop/status", lambda s: s["local_rejected"] >= 1)
        # the app dies mid-drive: its token goes, the bridge stops the robot balanced
        app.send_signal(signal.SIGKILL)
        app.wait()
        refresher.stop()
        stopping = watcher.wait(lambda s: s["mode"] in ("stopping", "stopped", "fallen"))
        assert stopping["stop_reason"] in ("lease_lost", "watchdog")
        stopped = watcher.wait(lambda s: s["mode"] in ("stopped", "fallen"), timeout_s=20.0)
        assert stopped["mode"] == "stopped", stopped
        assert abs(stopped["v"]) < 0.03 and abs(stopped["pitch"]) < 0.5
        assert stopped["x"] > moving["x"]
    finally:
        watcher.close()
        h.stop(app)
        h.stop(bridge)


def test_bridge_restart_shows_in_the_app(ports, tmp_path):
    robot_id = "wip-app-restart"
    bridge = h.start_bridge(ports["zenoh"], robot_id)  # the stand-in: restarts fast
    h.wait_line(bridge, "wheelie bridge:")
    app = start_app(ports["zenoh"], robot_id, ports["api"], None, str(tmp_path))
    try:
        h.wait_line(app, "API:", timeout_s=60.0)
        api = httpx.Client(base_url=f"http://127.0.0.1:{ports['api']}", timeout=5.0)
        first = poll(api, "/api/teleop/status", lambda s: s["connected"] and s["boot_id"])
        assert api.post("/api/teleop/arm").status_code == 202
        poll(api, "/api/teleop/status", lambda s: s["we_hold_lease"] and s["mode"] == "armed")
        # one PUT /api/drive and no refresh: it expires after 0.5 s, the robot stays armed
        assert api.put("/api/drive", json={"v": 0.2, "omega": 0.0}).status_code == 202
        sent_s = time.monotonic()
        expired = poll(api, "/api/teleop/status", lambda s: s["drive_timeouts"] == 1)
        assert time.monotonic() - sent_s >= 0.5 and expired["drive"] == {"v": 0.0, "omega": 0.0}
        time.sleep(0.5)
        assert api.get("/api/teleop/status").json()["mode"] == "armed"
        bridge.send_signal(signal.SIGKILL)
        bridge.wait()
        gone = poll(api, "/api/state", lambda s: not remote_view(s)["bridge_alive"])
        assert not remote_view(gone)["connected"]
        assert api.post("/api/teleop/arm").status_code == 503  # nothing to arm
        bridge = h.start_bridge(ports["zenoh"], robot_id)
        h.wait_line(bridge, "wheelie bridge:")
        back = poll(
            api,
            "/api/teleop/status",
            lambda s: s["connected"] and s["bridge_restarts"] == 1,
            timeout_s=20.0,
        )
        assert back["boot_id"] != first["boot_id"]
        assert back["mode"] == "idle" and not back["we_hold_lease"]  # a new bridge: re-arm
        poll(api, "/api/state", lambda s: remote_view(s)["bridge_restarts"] == 1)
        assert api.post("/api/teleop/estop").status_code == 202
    finally:
        h.stop(app)
        h.stop(bridge)
