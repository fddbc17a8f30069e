"""`wheelie serve --remote` end to end: a bridge subprocess (MuJoCo twin, the hierarchical
controller on wip7) and the app as its own subprocess, real Zenoh and real HTTP on free loopback
ports. The app's API drives the twin, killing the app stops the robot balanced, and a bridge
restart shows in the app's API."""

from __future__ import annotations

import signal
import subprocess
import sys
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


def arm_and_drive(api: httpx.Client, v_mps: float) -> dict:
    poll(api, "/api/teleop/status", lambda s: s["connected"])
    assert api.post("/api/teleop/arm").status_code == 202
    poll(api, "/api/teleop/status", lambda s: s["mode"] == "armed" and s["we_hold_lease"])
    start = poll(api, "/api/state", lambda s: remote_view(s)["mode"] == "armed")
    assert api.put("/api/drive", json={"v": v_mps, "omega": 0.0}).status_code == 202
    return start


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
        start = arm_and_drive(api, 0.3)
        # the twin moves: the bridge's status and the app's snapshot (its telemetry) agree
        moving = watcher.wait(
            lambda s: (s["v"] or 0.0) > 0.1 and s["mode"] == "armed", timeout_s=20.0
        )
        state = poll(api, "/api/state", lambda s: s["qpos"][0] > start["qpos"][0] + 0.05)
        assert state["robot"] == "wip7" and remote_view(state)["operator"] == "pilot"
        assert api.post("/api/pause").status_code == 202  # no remote twin: counted locally
        poll(api, "/api/teleop/status", lambda s: s["local_rejected"] >= 1)
        # the app dies mid-drive: its token goes, the bridge stops the robot balanced
        app.send_signal(signal.SIGKILL)
        app.wait()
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
        poll(api, "/api/teleop/status", lambda s: s["we_hold_lease"])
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
