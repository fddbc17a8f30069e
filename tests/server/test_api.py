"""The HTTP API against a live uvicorn on a free port, driving a real SimLoop."""

from __future__ import annotations

import concurrent.futures
import textwrap
from pathlib import Path

import httpx
import pytest
from serverkit import LiveServer, hold_factory, wait_for

from server.api import create_app
from server.jobs import JobManager
from server.loop import SimLoop
from server.recording import Recorder

pytestmark = pytest.mark.e2e

TOKEN = "s3cret"
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def served(robot, tmp_path):
    """(client with token, base url, loop, jobs) — the server requires TOKEN."""
    loop = SimLoop(robot, hold_factory)
    loop.start()
    jobs = JobManager(runs_dir=tmp_path, runner="no_such_module_here:run_scenario")
    app = create_app(loop, TOKEN, jobs, runs_dir=str(tmp_path), presets_dir=tmp_path / "presets")
    with (
        LiveServer(app) as server,
        httpx.Client(
            base_url=server.url, timeout=10, headers={"Authorization": f"Bearer {TOKEN}"}
        ) as client,
    ):
        yield client, server.url, loop, jobs
    jobs.close()
    loop.stop()


def state(client: httpx.Client) -> dict:
    response = client.get("/api/state")
    assert response.status_code == 200
    return response.json()


def test_health_state_advances_and_docs(served):
    client, *_ = served
    assert client.get("/api/health").json()["ok"] is True
    t0 = state(client)["t_s"]
    wait_for(lambda: state(client)["t_s"] > t0 + 0.05)
    snap = state(client)
    assert len(snap["qpos"]) == len(snap["qvel"]) + 0  # planar: nq == nv
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    for path in ("/api/tasks", "/api/goal", "/api/drive", "/api/push", "/api/runs/{job_id}"):
        assert path in paths


def test_each_command_changes_what_it_should(served):
    client, *_ = served
    assert client.put("/api/tasks", json={"name": "posture", "weight": 4.5}).status_code == 202
    wait_for(lambda: client.get("/api/tasks").json()["posture"]["weight"] == 4.5)
    assert client.put("/api/goal", json={"x": 3.0, "y": -1.0, "heading": 0.5}).status_code == 202
    wait_for(lambda: state(client)["targets"]["goal"] == {"x": 3.0, "y": -1.0, "heading": 0.5})
    assert client.put("/api/drive", json={"v": 0.5, "omega": 0.2}).status_code == 202
    wait_for(lambda: state(client)["targets"]["drive"] == {"v": 0.5, "omega": 0.2})
    assert client.delete("/api/drive").status_code == 202  # back to the goal
    wait_for(lambda: state(client)["targets"]["drive"] is None)
    assert state(client)["targets"]["goal"]["x"] == 3.0
    assert (
        client.put(
            "/api/ee-target", json={"name": "ee", "position": [0.3, 0, 1.2], "rpy": [0, 0, 0]}
        ).status_code
        == 202
    )
    wait_for(lambda: "ee" in state(client)["targets"]["ee"])
    response = client.put("/api/gaze", json={"point": [2.0, 0.0, 1.0]})
    assert response.status_code == 422 and "no gaze site" in response.json()["message"]  # wip7
    assert client.put("/api/mpc", json={"horizon_steps": 30}).status_code == 202
    wait_for(lambda: state(client)["mpc_params"]["horizon_steps"] == 30)
    assert client.post("/api/speed", json={"factor": 0.5}).status_code == 202
    wait_for(lambda: state(client)["speed"] == 0.5)
    assert client.post("/api/compare", json={"enabled": True}).status_code == 202
    wait_for(lambda: state(client)["ghost_qpos"] is not None)
    assert client.post("/api/controller", json={"kind": "decoupled"}).status_code == 202
    wait_for(lambda: state(client)["controller_kind"] == "decoupled")
    assert state(client)["rejected_commands"] == 0


def test_pause_stops_time_then_step_resume_reset(served):
    client, *_ = served
    assert client.post("/api/pause").status_code == 202
    paused = wait_for(lambda: (s := state(client))["paused"] and s)
    assert state(client)["t_s"] == paused["t_s"]
    assert client.post("/api/step", json={"n": 10}).status_code == 202
    wait_for(lambda: abs(state(client)["t_s"] - (paused["t_s"] + 0.010)) < 1e-9)
    assert client.post("/api/step").status_code == 202  # body optional: one tick
    wait_for(lambda: abs(state(client)["t_s"] - (paused["t_s"] + 0.011)) < 1e-9)
    assert client.post("/api/resume").status_code == 202
    wait_for(lambda: state(client)["t_s"] > paused["t_s"] + 0.1)
    assert client.post("/api/pause").status_code == 202
    assert client.post("/api/reset").status_code == 202
    wait_for(lambda: state(client)["t_s"] == 0.0)


def test_push_changes_velocity(served):
    client, *_ = served

    def run(push: bool) -> list[float]:
        seq = state(client)["seq"]
        client.post("/api/pause")
        client.post("/api/reset")
        if push:
            body = {"body": "torso", "force": [300.0, 0.0, 0.0], "duration_s": 0.05}
            assert client.post("/api/push", json=body).status_code == 202
        client.post("/api/step", json={"n": 50})
        snap = wait_for(
            lambda: (
                (s := state(client))["seq"] > seq
                and s["paused"]
                and abs(s["t_s"] - 0.05) < 1e-9
                and s
            )
        )
        return snap["qvel"]

    still, pushed = run(False), run(True)
    assert pushed[2] - still[2] > 0.05  # pitch rate: the push tips the robot forward


BAD_REQUESTS = [
    ("PUT", "/api/drive", '{"v": NaN, "omega": 0}', "v"),
    ("PUT", "/api/drive", '{"v": 1e999, "omega": 0}', "v"),
    ("PUT", "/api/drive", '{"v": -Infinity}', "v"),
    ("PUT", "/api/drive", '{"v": 2.0}', "v"),
    ("PUT", "/api/drive", '{"v": 0.1, "turbo": true}', "turbo"),
    ("PUT", "/api/goal", '{"x": NaN, "y": 0, "heading": 0}', "x"),
    ("PUT", "/api/goal", '{"x": 1, "y": 0, "heading": Infinity}', "heading"),
    ("PUT", "/api/tasks", '{"name": "posture", "weight": NaN}', "weight"),
    ("PUT", "/api/tasks", '{"name": "posture", "weight": -1}', "weight"),
    ("PUT", "/api/tasks", '{"name": "no_such_task", "weight": 1}', "name"),
    ("PUT", "/api/ee-target", '{"name": "ee", "position": [NaN, 0, 0]}', "position"),
    ("PUT", "/api/ee-target", '{"name": "nohand", "position": [0, 0, 1]}', "name"),
    ("PUT", "/api/gaze", '{"point": [1e999, 0, 0]}', "point"),
    ("PUT", "/api/mpc", '{"horizon_steps": 0}', "horizon_steps"),
    ("PUT", "/api/mpc", '{"weights": {"w_nope": 1.0}}', "w_nope"),
    ("POST", "/api/speed", '{"factor": 100}', "factor"),
    ("POST", "/api/step", '{"n": -3}', "n"),
    ("POST", "/api/push", '{"body": "torso", "force": [5000, 0, 0], "duration_s": 0.1}', "force"),
    ("POST", "/api/push", '{"body": "torso", "force": [1, 0, 0], "duration_s": 9}', "duration_s"),
    ("POST", "/api/push", '{"body": "ghost", "force": [1, 0, 0], "duration_s": 0.1}', "body"),
    ("POST", "/api/controller", '{"kind": "pid"}', "kind"),
    ("POST", "/api/compare", '{"enabled": true, "x": 1}', "x"),
    ("POST", "/api/runs", '{"scenario": "nope"}', "scenario"),
]


def test_bad_requests_get_422_with_a_message_and_never_reach_the_loop(served):
    client, *_ = served
    before = state(client)
    for method, path, body, field in BAD_REQUESTS:
        response = client.request(
            method, path, content=body, headers={"Content-Type": "application/json"}
        )
        assert response.status_code == 422, (path, body, response.text)
        assert field in response.json()["message"], (path, body, response.text)
    burst_ticks_start = state(client)["tick_count"]
    for _ in range(10):  # a burst: the loop keeps ticking through it
        for method, path, body, _field in BAD_REQUESTS[:5]:
            client.request(method, path, content=body, headers={"Content-Type": "application/json"})
    after = state(client)
    assert after["tick_count"] > burst_ticks_start > before["tick_count"]
    assert after["rejected_commands"] == before["rejected_commands"] == 0
    assert after["accepted_commands"] == before["accepted_commands"]
    assert after["targets"] == before["targets"] and after["speed"] == before["speed"]
    wait_for(lambda: state(client)["tick_count"] > after["tick_count"] + 50)  # still advancing


def test_token_required_on_mutating_calls(served):
    _, url, *_ = served
    with httpx.Client(base_url=url) as anonymous:
        assert anonymous.get("/api/state").status_code == 200  # reading needs no token
        assert anonymous.get("/api/health").status_code == 200
        assert anonymous.post("/api/pause").status_code == 401
        assert anonymous.put("/api/drive", json={"v": 0.1}).status_code == 401
        wrong = {"Authorization": "Bearer nope"}
        assert anonymous.put("/api/drive", json={"v": 0.1}, headers=wrong).status_code == 401
        assert not anonymous.get("/api/state").json()["paused"]
        right = {"Authorization": f"Bearer {TOKEN}"}
        assert anonymous.post("/api/pause", headers=right).status_code == 202


def test_no_token_configured_means_open_api(robot):
    loop = SimLoop(robot, hold_factory)
    loop.start()
    try:
        with LiveServer(create_app(loop, None, None)) as server:
            assert httpx.post(server.url + "/api/pause").status_code == 202
            assert httpx.get(server.url + "/api/runs/x").status_code == 404
    finally:
        loop.stop()


def test_several_clients_at_once(served):
    _, url, loop, _ = served
    headers = {"Authorization": f"Bearer {TOKEN}"}

    def client_session(i: int) -> list[int]:
        codes = []
        with httpx.Client(base_url=url, headers=headers, timeout=10) as c:
            for k in range(15):
                codes.append(c.get("/api/state").status_code)
                codes.append(c.put("/api/drive", json={"v": 0.01 * k, "omega": 0.0}).status_code)
                codes.append(
                    c.put("/api/tasks", json={"name": "posture", "weight": 1.0 + i}).status_code
                )
        return codes

    with concurrent.futures.ThreadPoolExecutor(6) as pool:
        results = list(pool.map(client_session, range(6)))
    assert all(code in (200, 202) for codes in results for code in codes)
    wait_for(lambda: loop.snapshot().accepted_commands == 6 * 15 * 2)
    assert loop.snapshot().rejected_commands == 0


def test_runs_report_a_missing_runner_as_failed(served):
    client, *_ = served
    response = client.post("/api/runs", json={"scenario": "goal"})
    assert response.status_code == 202
    job_id = response.json()["id"]
    job = wait_for(
        lambda: (j := client.get(f"/api/runs/{job_id}").json())["status"] == "failed" and j,
        timeout_s=30,
    )
    assert "runner unavailable" in job["error"]
    assert client.get("/api/runs/nope").status_code == 404


def test_runs_with_a_runner_report_progress_and_metrics(tmp_path, monkeypatch):
    """The job protocol with a stand-in runner module (the real one is server.runner)."""
    (tmp_path / "stub_runner.py").write_text(
        textwrap.dedent("""
        def run_scenario(robot, scenario, controller, duration_s, out_dir, progress):
            for i in range(5):
                progress(i / 5)
            return {"robot": robot, "scenario": scenario, "controller": controller,
                    "time_to_goal_s": 4.2}
    """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    jobs = JobManager(runs_dir=tmp_path, runner="stub_runner:run_scenario")
    try:
        job_id = jobs.submit("wip7", "goal", controller="decoupled")
        job = wait_for(
            lambda: (j := jobs.get(job_id))["status"] in ("done", "failed") and j, timeout_s=60
        )
        assert job["status"] == "done", job["error"]
        assert job["progress"] == 1.0
        assert job["metrics"] == {
            "robot": "wip7",
            "scenario": "goal",
            "controller": "decoupled",
            "time_to_goal_s": 4.2,
        }
    finally:
        jobs.close()


def test_recordings_are_listed(served, tmp_path):
    client, *_ = served
    with Recorder.open_session("wip7", "goal", tmp_path) as rec:
        rec.record_state(0.0, [0.0], [0.0])
    names = [r["name"] for r in client.get("/api/recordings").json()]
    assert rec.path.name in names


# --- `wheelie serve` ------------------------------------------------------------------------
def serve_args(*argv: str):
    from server.cli import build_parser

    return build_parser().parse_args(["serve", *argv])


def test_serve_refuses_bad_usage_with_exit_2(capsys):
    from server import app

    assert app.is_loopback("127.0.0.1") and app.is_loopback("::1") and app.is_loopback("localhost")
    assert not app.is_loopback("0.0.0.0") and not app.is_loopback("example.org")
    assert app.main(serve_args("--host", "0.0.0.0", "--token", "")) == 2
    assert "--token" in capsys.readouterr().err
    assert app.main(serve_args("--robot", "nope")) == 2
    assert "unknown robot" in capsys.readouterr().err
    assert app.main(serve_args("--robot", "wip7", "--scenario", "nope")) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_serve_end_to_end_and_ctrl_c_stops_cleanly(tmp_path):
    import signal
    import subprocess
    import sys

    from serverkit import free_port

    port = free_port()
    cmd = [
        sys.executable,
        "-m",
        "server.cli",
        "serve",
        "--robot",
        "wip7",
        "--scenario",
        "goal",
        "--api-port",
        str(port),
        "--no-ui",
        "--runs-dir",
        str(tmp_path),
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(REPO)
    )
    try:
        url = f"http://127.0.0.1:{port}"

        def health():
            try:
                return httpx.get(url + "/api/health", timeout=1).json()
            except httpx.HTTPError:
                return None

        first = wait_for(health, timeout_s=60, interval_s=0.1)
        assert first["robot"] == "wip7"
        wait_for(lambda: health()["t_s"] > first["t_s"])
        assert httpx.put(url + "/api/drive", json={"v": 0.2}).status_code == 202
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"API: {url}/api" in out
    recordings = list(tmp_path.glob("*-wip7-goal.mcap"))
    assert len(recordings) == 1
    from server.recording import read_recording

    commands = [m[2]["command"] for m in read_recording(recordings[0]) if m[0] == "/commands"]
    sent = [c for c in commands if c.get("source") != "drive_timeout"]  # the loop's own stop
    assert sent[-1] == {"type": "set_drive", "v": 0.2, "omega": 0.0}


# --- robot / scenario switch, presets, teleop timeout (issue 5) -----------------------------
def test_put_scenario_switches_robot_and_scenario(served):
    client, *_ = served
    current = client.get("/api/scenario").json()
    assert current["robot"] == "wip7" and current["scenario"] is None
    assert "krang" in current["robots"] and "goal" in current["scenarios"]
    for body, field in (
        ({"robot": "r2d2"}, "robot"),
        ({"robot": "wip7", "scenario": "cup-tray"}, "scenario"),
        ({"robot": "wip7", "scenario": "goal", "x": 1}, "x"),
        ({"robot": "../krang"}, "robot"),
    ):
        response = client.put("/api/scenario", json=body)
        assert response.status_code == 422 and field in response.json()["message"], body
    assert (
        client.put("/api/scenario", json={"robot": "wip7", "scenario": "goal"}).status_code == 202
    )
    snap = wait_for(lambda: (s := state(client))["scene_version"] == 1 and s, timeout_s=30)
    assert snap["scenario"] == "goal" and snap["targets"]["goal"]["x"] == 5.0
    assert client.get("/api/scenario").json()["scenario"] == "goal"
    assert snap["rejected_commands"] == 0


def test_presets_save_and_load_through_the_api(served, tmp_path):
    client, url, loop, _ = served
    assert client.put("/api/tasks", json={"name": "posture", "kp": 123.0}).status_code == 202
    wait_for(lambda: client.get("/api/tasks").json()["posture"]["kp"] == 123.0)
    saved = client.put("/api/presets/stiff")
    assert saved.status_code == 200, saved.text
    assert "posture" in saved.json()["tasks"]
    assert "stiff" in client.get("/api/presets").json()
    assert client.put("/api/tasks", json={"name": "posture", "kp": 5.0}).status_code == 202
    wait_for(lambda: client.get("/api/tasks").json()["posture"]["kp"] == 5.0)
    assert client.post("/api/presets/stiff/load").status_code == 202
    wait_for(lambda: client.get("/api/tasks").json()["posture"]["kp"] == 123.0)
    assert client.post("/api/presets/missing/load").status_code == 422
    assert client.put("/api/presets/bad.name").status_code == 422
    with httpx.Client(base_url=url) as anonymous:
        assert anonymous.put("/api/presets/x").status_code == 401


def test_api_drive_expires_unless_refreshed(served):
    client, *_ = served
    assert client.put("/api/drive", json={"v": 0.4, "omega": 0.0}).status_code == 202
    snap = wait_for(lambda: (s := state(client))["drive_timeouts"] == 1 and s, timeout_s=10)
    assert snap["targets"]["drive"] == {"v": 0.0, "omega": 0.0}
    assert snap["drive_timeout_s"] == 0.5
