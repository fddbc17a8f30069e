"""Strict input on the HTTP API (issue 18 item 6): no coercion, MPC settings in range, known
names only, short error echoes, and malformed Unicode answered 4xx (never 500). A live uvicorn
with httpx, driving a real SimLoop; raw bodies are sent as bytes so nothing is re-encoded."""

from __future__ import annotations

import json

import httpx
import pytest
from serverkit import LiveServer, hold_factory, wait_for

from server.api import MAX_ECHO_CHARS, create_app
from server.jobs import JobManager
from server.loop import SimLoop

pytestmark = pytest.mark.e2e

JSON = {"Content-Type": "application/json"}


@pytest.fixture
def served(robot, tmp_path):
    """(client, loop): no token, a job manager whose runner is missing (fails fast)."""
    loop = SimLoop(robot, hold_factory)
    loop.start()
    jobs = JobManager(runs_dir=tmp_path, runner="no_such_module_here:run_scenario")
    app = create_app(loop, None, jobs, runs_dir=str(tmp_path), presets_dir=tmp_path / "presets")
    with LiveServer(app) as server, httpx.Client(base_url=server.url, timeout=10) as client:
        yield client, loop
    jobs.close()
    loop.stop()


def send(client: httpx.Client, method: str, path: str, body: str | bytes) -> httpx.Response:
    raw = body.encode() if isinstance(body, str) else body
    return client.request(method, path, content=raw, headers=JSON)


def assert_untouched(loop, before) -> None:
    after = loop.snapshot()
    assert after.accepted_commands == before.accepted_commands
    assert after.rejected_commands == before.rejected_commands == 0
    assert after.targets == before.targets and after.mpc_params == before.mpc_params


# --- no coercion ------------------------------------------------------------------------------
COERCED = [
    ("PUT", "/api/drive", '{"v": true}', "v"),
    ("PUT", "/api/drive", '{"v": "0.3"}', "v"),
    ("PUT", "/api/drive", '{"v": 0.1, "omega": false}', "omega"),
    ("PUT", "/api/goal", '{"x": "1"}', "x"),
    ("PUT", "/api/tasks", '{"name": "posture", "enabled": "yes"}', "enabled"),
    ("PUT", "/api/tasks", '{"name": "posture", "kp": "5"}', "kp"),
    ("PUT", "/api/ee-target", '{"name": "ee", "position": [true, 0, 1]}', "position"),
    ("PUT", "/api/mpc", '{"horizon_steps": "30"}', "horizon_steps"),
    ("PUT", "/api/mpc", '{"horizon_steps": 30.0}', "horizon_steps"),
    ("POST", "/api/step", '{"n": true}', "n"),
    ("POST", "/api/speed", '{"factor": "2"}', "factor"),
    ("POST", "/api/compare", '{"enabled": 1}', "enabled"),
    ("POST", "/api/push", '{"body": "torso", "force": [1, 0, 0], "duration_s": "0.1"}', "dur"),
    ("POST", "/api/runs", '{"scenario": "goal", "duration_s": "5"}', "duration_s"),
]


def test_booleans_and_strings_are_not_numbers(served):
    client, loop = served
    wait_for(lambda: loop.snapshot().tick_count > 0)
    before = loop.snapshot()
    for method, path, body, field in COERCED:
        response = send(client, method, path, body)
        assert response.status_code == 422, (path, body, response.text)
        assert field in response.json()["message"], (path, body, response.text)
    assert_untouched(loop, before)
    # integers for float fields, and JSON arrays for the vector fields, still do
    assert send(client, "PUT", "/api/drive", '{"v": 1, "omega": 0}').status_code == 202
    wait_for(lambda: loop.snapshot().targets["drive"] == {"v": 1.0, "omega": 0.0})
    ee = '{"name": "ee", "position": [0, 0, 1], "rpy": [0, 0, 0]}'
    assert send(client, "PUT", "/api/ee-target", ee).status_code == 202


# --- MPC settings -----------------------------------------------------------------------------
BAD_MPC = [
    ('{"weights": {"horizon_steps": 0}}', "horizon_steps"),
    ('{"weights": {"horizon_steps": 501}}', "horizon_steps"),
    ('{"weights": {"horizon_steps": 1e6}}', "horizon_steps"),
    ('{"weights": {"horizon_steps": 10.5}}', "horizon_steps"),
    ('{"weights": {"horizon_steps": NaN}}', "horizon_steps"),
    ('{"weights": {"horizon_steps": "NaN"}}', "horizon_steps"),
    ('{"weights": {"horizon_steps": true}}', "horizon_steps"),
    ('{"weights": {"horizon_steps": [10]}}', "horizon_steps"),
    ('{"horizon_steps": 501}', "horizon_steps"),
    ('{"horizon_steps": 0}', "horizon_steps"),
    ('{"weights": {"w_x": -1}}', "w_x"),
    ('{"weights": {"w_x": 1e999}}', "w_x"),
    ('{"weights": {"w_nope": 1.0}}', "w_nope"),
    ('{"weights": {"dt": 0.02}}', "dt"),
    ('{"weights": {"max_iter": 0}}', "max_iter"),
    ('{"weights": {"max_iter": 1e6}}', "max_iter"),
    ('{"weights": {"tol_rel": 2}}', "tol_rel"),
]


def test_mpc_weights_are_validated_like_the_fields(served):
    client, loop = served
    before = loop.snapshot()
    for body, field in BAD_MPC:
        response = send(client, "PUT", "/api/mpc", body)
        assert response.status_code == 422, (body, response.text)
        assert field in response.json()["message"], (body, response.text)
    assert_untouched(loop, before)
    good = '{"weights": {"horizon_steps": 40, "w_x": 2.5, "Q": [1, 2]}}'
    assert send(client, "PUT", "/api/mpc", good).status_code == 202
    mpc = wait_for(lambda: (m := loop.snapshot().mpc_params)["horizon_steps"] == 40 and m)
    assert mpc["w_x"] == 2.5 and mpc["Q"] == [1.0, 2.0]
    assert send(client, "PUT", "/api/mpc", '{"horizon_steps": 500}').status_code == 202
    wait_for(lambda: loop.snapshot().mpc_params["horizon_steps"] == 500)
    assert loop.snapshot().rejected_commands == 0


# --- names the robot does not have ------------------------------------------------------------
def test_unknown_names_get_422_with_the_known_ones(served):
    client, loop = served
    before = loop.snapshot()
    cases = [
        ("PUT", "/api/ee-target", '{"name": "left_hand", "position": [0, 0, 1]}', "'ee'"),
        ("PUT", "/api/tasks", '{"name": "no_such_task", "weight": 1}', "'posture'"),
        ("PUT", "/api/tasks", '[{"name": "posture"}, {"name": "nope"}]', "'balance'"),
        ("POST", "/api/push", '{"body": "ghost", "force": [1, 0, 0], "duration_s": 0.1}', "torso"),
    ]
    for method, path, body, known in cases:
        response = send(client, method, path, body)
        assert response.status_code == 422, (path, response.text)
        message = response.json()["message"]
        assert "unknown" in message and known in message, (path, message)
    assert_untouched(loop, before)


# --- errors echo little -----------------------------------------------------------------------
def test_a_422_echoes_at_most_a_short_input_and_never_the_body(served):
    client, _ = served
    long_value = "x" * 50_000
    response = send(client, "PUT", "/api/drive", json.dumps({"v": long_value}))
    assert response.status_code == 422
    assert len(response.content) < 3 * MAX_ECHO_CHARS + 500
    assert response.json()["detail"][0]["input"].startswith("x" * 100)
    many = send(client, "PUT", "/api/drive", json.dumps([{"v": i} for i in range(5000)]))
    assert many.status_code == 422 and len(many.content) < 2000  # the whole body was the input
    extra = send(client, "PUT", "/api/drive", json.dumps({f"k{i}": i for i in range(3000)}))
    assert extra.status_code == 422 and "more" in extra.json()["message"]
    assert len(extra.content) < 20_000
    deep = send(client, "PUT", "/api/drive", "[" * 5000 + "]" * 5000)
    assert deep.status_code in (400, 422)


# --- malformed Unicode ------------------------------------------------------------------------
SURROGATE = '"\\ud800"'  # JSON text: a lone high surrogate, as a client may well send it
BODY_ENDPOINTS = [
    ("PUT", "/api/scenario", '{"robot": %s}'),
    ("PUT", "/api/scenario", '{"robot": "wip7", "scenario": %s}'),
    ("PUT", "/api/tasks", '{"name": %s}'),
    ("PUT", "/api/tasks", '[{"name": %s}]'),
    ("PUT", "/api/goal", '{"x": %s}'),
    ("PUT", "/api/ee-target", '{"name": %s, "position": [0, 0, 1]}'),
    ("PUT", "/api/gaze", '{"point": [%s, 0, 0]}'),
    ("PUT", "/api/drive", '{"v": %s}'),
    ("PUT", "/api/mpc", '{"weights": {%s: 1.0}}'),
    ("POST", "/api/step", '{"n": %s}'),
    ("POST", "/api/speed", '{"factor": %s}'),
    ("POST", "/api/push", '{"body": %s, "force": [1, 0, 0], "duration_s": 0.1}'),
    ("POST", "/api/controller", '{"kind": %s}'),
    ("POST", "/api/compare", '{"enabled": %s}'),
    ("POST", "/api/seek", '{"t_s": %s}'),
    ("POST", "/api/runs", '{"scenario": %s}'),
    ("POST", "/api/estop", '{"x": %s}'),  # no body expected: ignored
]


def test_lone_surrogates_and_invalid_utf8_get_4xx_on_every_endpoint(served):
    client, loop = served
    before = loop.snapshot()
    for method, path, template in BODY_ENDPOINTS:
        for body in (
            template % SURROGATE,  # an escaped lone surrogate
            f"{{{SURROGATE}: 1}}",  # ... as an unknown field's name
            (template % '"\udcff"').encode("utf-8", "surrogatepass"),  # encoded: invalid UTF-8
            (template % '"é"').encode("latin-1"),  # not UTF-8 at all
        ):
            response = send(client, method, path, body)
            if path == "/api/estop":
                assert response.status_code == 202, (body, response.text)
                continue
            assert 400 <= response.status_code < 500, (path, body, response.text)
            response.json()  # a JSON error body, not a crash page
    for path in ("/api/presets/%ED%A0%80", "/api/presets/%FF", "/api/presets/a%0A"):
        assert client.put(path).status_code == 422, path
        assert client.post(path + "/load").status_code == 422, path
    for path in ("/api/runs/%ED%A0%80", "/api/runs/%FF", "/api/runs/%F0%9F%A4%96"):
        assert client.get(path).status_code == 404, path
    wait_for(lambda: loop.snapshot().accepted_commands == before.accepted_commands + 4)
    assert loop.snapshot().rejected_commands == 0  # the e-stops only
