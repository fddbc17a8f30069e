"""`wheelie serve --remote ID --foxglove-port` against a real bridge subprocess (wip7, the
tests' hold controller: torques on the body joints), real Zenoh on a free loopback port, the
app as its own subprocess on a wildcard bind with a token, and a Foxglove WebSocket client:
the same channels as the local sim, the joint torques from the bridge's state frames, and no
plan or MPC prediction (the bridge sends neither: docs/protocol.md)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from serverkit import free_port
from test_foxglove_live import FoxgloveClient, refused_status

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridge"))
import bridge_harness as h  # noqa: E402 — tests/bridge is not on the path of tests/server

pytestmark = pytest.mark.e2e

TOKEN = "rem0te"


def start_app(zenoh_port: int, robot_id: str, api_port: int, fox_port: int, runs_dir: str):
    args = ["serve", "--robot", "wip7", "--remote", robot_id, "--no-ui", "--host", "0.0.0.0"]
    args += ["--zenoh-connect", f"tcp/127.0.0.1:{zenoh_port}", "--token", TOKEN]
    args += ["--api-port", str(api_port), "--foxglove-port", str(fox_port), "--runs-dir", runs_dir]
    return subprocess.Popen(
        [sys.executable, "-m", "server.cli", *args],
        cwd=h.REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_remote_serve_streams_the_bridges_state_and_torques(robot, tmp_path):
    zenoh_port, api_port, fox_port = h.free_port(), free_port(), free_port()
    robot_id = "wip-foxglove"
    bridge = h.start_bridge(zenoh_port, robot_id)
    app = None
    try:
        h.wait_line(bridge, "wheelie bridge:", timeout_s=60.0)
        app = start_app(zenoh_port, robot_id, api_port, fox_port, str(tmp_path))
        h.wait_line(app, f"Foxglove: ws://0.0.0.0:{fox_port}/?token=", timeout_s=60.0)
        url = f"ws://127.0.0.1:{fox_port}"
        assert refused_status(url) == 401  # remote mode: the same token rules
        client = FoxgloveClient(f"{url}/?token={TOKEN}")
        try:
            client.advertised({"/tf", "/joints", "/state", "/diagnostics", "/markers/targets"})
            client.subscribe_all()
            received = client.messages(3.0)
        finally:
            client.close()
    finally:
        if app is not None:
            h.stop(app)
        h.stop(bridge)
    states = [m for t, _, m in received if t == "/state" and "tau" in m]
    assert states, "no /state with the bridge's torques"
    tau = np.array(states[-1]["tau"])
    assert len(tau) == robot.mj_model.nu and np.abs(tau).max() > 0  # the hold PD's torques
    assert len(states[-1]["qpos"]) == robot.mj_model.nq
    joints = [m for t, _, m in received if t == "/joints"][-1]["joints"]
    assert any(abs(j.get("effort", 0.0)) > 0 for j in joints)
    diagnostics = [m for t, _, m in received if t == "/diagnostics"][-1]
    assert "remote" in diagnostics  # the bridge link's figures, as in the app's own view
    for topic in ("/markers/plan", "/markers/mpc"):  # nothing to draw: the bridge sends none
        assert all(not m.get("entities") for t, _, m in received if t == topic)
