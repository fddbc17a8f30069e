"""`wheelie replay FILE` end to end: a recording made here, the CLI in a subprocess, its API and
UI over HTTP, seek / pause / resume, then SIGINT stops it cleanly."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from serverkit import free_port, hold_factory, wait_for

from server import commands as cmds
from server.loop import SimLoop
from server.recording import Recorder

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]


def _make_recording(robot, folder: Path) -> Path:
    """0.3 s of wip7 at 100 Hz (single steps: as fast as it computes)."""
    rec = Recorder.open_session("wip7", None, folder, tray=robot.scene.tray, cup=robot.scene.cup)
    loop = SimLoop(robot, hold_factory, recorder=rec)
    loop.submit(cmds.Pause())
    loop.submit(cmds.Step(n=300))
    loop.start()
    try:
        wait_for(lambda: (s := loop.snapshot()).paused and abs(s.t_s - 0.3) < 1e-9, 30)
    finally:
        loop.stop()
        rec.close()
    return rec.path


def test_replay_cli_serves_api_and_ui_seeks_and_stops(robot, tmp_path):
    path = _make_recording(robot, tmp_path)
    api_port, ui_port = free_port(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "replay",
            str(path),
            "--api-port",
            str(api_port),
            "--ui-port",
            str(ui_port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=str(REPO),
    )
    api = f"http://127.0.0.1:{api_port}"
    try:

        def health():
            try:
                return httpx.get(api + "/api/health", timeout=1).json()
            except httpx.HTTPError:
                return None

        first = wait_for(health, timeout_s=60, interval_s=0.1)
        assert first["robot"] == "wip7"
        ui = wait_for(lambda: _get(f"http://127.0.0.1:{ui_port}"), timeout_s=30, interval_s=0.1)
        assert ui.status_code == 200 and "<html" in ui.text.lower()
        assert httpx.post(api + "/api/pause").status_code == 202
        assert httpx.post(api + "/api/seek", json={"t_s": 0.15}).status_code == 202
        snap = wait_for(
            lambda: (
                (s := httpx.get(api + "/api/state").json())["paused"]
                and abs(s["t_s"] - 0.15) < 1e-9
                and s
            )
        )
        assert len(snap["qpos"]) == robot.mj_model.nq
        assert httpx.post(api + "/api/seek", json={"t_s": -1}).status_code == 422
        assert httpx.put(api + "/api/drive", json={"v": 0.2}).status_code == 202
        snap = wait_for(
            lambda: (s := httpx.get(api + "/api/state").json())["rejected_commands"] == 1 and s
        )
        assert "cannot steer a recording" in snap["last_rejection"]
        assert httpx.post(api + "/api/resume").status_code == 202
        wait_for(lambda: httpx.get(api + "/api/state").json()["t_s"] > 0.15)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"UI:  http://127.0.0.1:{ui_port}" in out
    assert f"API: {api}/api/state" in out


def _get(url: str):
    try:
        return httpx.get(url, timeout=2)
    except httpx.HTTPError:
        return None
