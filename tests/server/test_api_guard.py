"""Who may call the HTTP API (issue 18 items 4-5): Host, Origin, token, body size, run queue,
and the e-stop every caller may send. Against a live uvicorn on a free port with httpx, so
headers, chunked bodies and the middleware are the real ones.

A browser lets no page choose `Host` or `Origin`; these tests forge both, as DNS rebinding and a
foreign page's form POST would make a browser send them.
"""

from __future__ import annotations

import textwrap
from contextlib import contextmanager

import httpx
import pytest
from fastapi import FastAPI
from serverkit import FakeRemote, LiveServer, hold_factory, wait_for

from server.api import MAX_BODY_BYTES, create_app
from server.api_teleop import create_teleop_router
from server.guard import AccessPolicy, ForbiddenHostError, ForbiddenOriginError
from server.jobs import JobManager, JobQueueFullError
from server.loop import SimLoop

TOKEN = "s3cret"
BEARER = {"Authorization": f"Bearer {TOKEN}"}
EVIL = "http://evil.example"
JSON = {"Content-Type": "application/json"}


@pytest.fixture
def sim(robot):
    loop = SimLoop(robot, hold_factory)
    loop.start()
    yield loop
    loop.stop()


@contextmanager
def serve(loop, token=None, policy=None, jobs=None, tmp_path=None):
    app = create_app(loop, token, jobs, runs_dir=str(tmp_path or "."), policy=policy)
    with LiveServer(app) as server, httpx.Client(base_url=server.url, timeout=10) as client:
        yield client


def snapshot_counts(loop) -> tuple[int, int, bool]:
    snap = loop.snapshot()
    return snap.accepted_commands, snap.rejected_commands, snap.paused


# --- the policy itself (pure) -----------------------------------------------------------------
def test_policy_for_loopback_wildcard_and_named_binds():
    local = AccessPolicy.for_bind("127.0.0.1")
    local.check_host("127.0.0.1:8000")
    local.check_host("localhost")
    local.check_host("[::1]:8000")
    with pytest.raises(ForbiddenHostError):
        local.check_host("evil.example:8000")
    local.check_origin(None)  # curl
    local.check_origin("http://localhost:8080")  # the UI's port: same host
    for origin in (EVIL, "null", "file://", "http://127.0.0.1.evil.example", "http://[::1"):
        with pytest.raises(ForbiddenOriginError):
            local.check_origin(origin, "127.0.0.1:8000")
    assert not local.token_required_for_reads and local.token is None

    docker = AccessPolicy.for_bind("0.0.0.0", TOKEN)  # the Dockerfile's CMD
    docker.check_host("10.0.0.5:8000")  # any Host
    docker.check_origin("http://10.0.0.5:8000", "10.0.0.5:8000")  # same origin
    with pytest.raises(ForbiddenOriginError):
        docker.check_origin(EVIL, "10.0.0.5:8000")
    assert docker.token_required_for_reads and docker.token_ok(TOKEN)
    assert not docker.token_ok(None) and not docker.token_ok("nope")

    named = AccessPolicy.for_bind("192.168.1.5", TOKEN, ("https://ui.example",))
    named.check_host("192.168.1.5:8000")
    named.check_host("ui.example")  # an allowed origin's host is a served name
    named.check_origin("https://ui.example/")
    with pytest.raises(ForbiddenHostError):
        named.check_host("evil.example")
    assert AccessPolicy.for_bind("127.0.0.1", "").token is None  # an empty --token: none


def test_loopback_origins_only_on_the_ports_we_serve():
    """Another local web app (a notebook on localhost:8888) is another origin."""
    policy = AccessPolicy.for_bind("127.0.0.1", None, (), (8000, 8080))
    policy.check_origin("http://localhost:8080")
    policy.check_origin("http://127.0.0.1:8000")
    for origin in ("http://localhost:8888", "http://127.0.0.1", "http://localhost:99999"):
        with pytest.raises(ForbiddenOriginError):
            policy.check_origin(origin, "127.0.0.1:8000")
    policy.check_origin("http://localhost:8081", "localhost:8081")  # same origin (viser moved)


# --- Host and Origin --------------------------------------------------------------------------
def test_foreign_origin_post_is_refused_and_the_loop_unchanged(sim):
    with serve(sim) as client:  # no token: only the Origin stops a foreign page
        wait_for(lambda: sim.snapshot().tick_count > 0)
        before = snapshot_counts(sim)
        for path in ("/api/pause", "/api/reset", "/api/step"):
            form = client.post(path, headers={"Origin": EVIL}, data={"n": "5"})  # a <form>
            assert form.status_code == 403, (path, form.text)
            assert "--allow-origin" in form.json()["detail"]
        drive = client.put("/api/drive", json={"v": 0.5}, headers={"Origin": "null"})
        assert drive.status_code == 403
        assert snapshot_counts(sim) == before
        assert client.get("/api/state", headers={"Origin": EVIL}).status_code == 200  # no CORS
        assert client.post("/api/pause").status_code == 202  # curl: no Origin
        wait_for(lambda: sim.snapshot().paused)
        same = client.post("/api/resume", headers={"Origin": client.base_url.__str__()[:-1]})
        assert same.status_code == 202  # the server's own origin


def test_foreign_host_is_refused_on_every_method(sim):
    with serve(sim) as client:
        rebound = {"Host": "evil.example:8000"}
        assert client.get("/api/state", headers=rebound).status_code == 403
        assert client.get("/openapi.json", headers=rebound).status_code == 403
        refused = client.post("/api/pause", headers=rebound)
        assert refused.status_code == 403 and "evil.example" in refused.json()["detail"]
        assert client.get("/api/health", headers={"Host": "localhost"}).status_code == 200
        assert not sim.snapshot().paused


def test_allowed_origin_passes(sim):
    policy = AccessPolicy.for_bind("127.0.0.1", None, ("http://ui.example:8080",))
    with serve(sim, policy=policy) as client:
        allowed = client.post("/api/pause", headers={"Origin": "http://ui.example:8080"})
        assert allowed.status_code == 202
        other = client.post("/api/pause", headers={"Origin": "http://ui.example.evil:8080"})
        assert other.status_code == 403


def test_non_loopback_policy_needs_the_token_for_reads_too(sim):
    policy = AccessPolicy.for_bind("0.0.0.0", TOKEN)
    with serve(sim, TOKEN, policy) as client:
        for path in ("/api/state", "/api/health", "/api/tasks", "/api/runs", "/api/presets"):
            response = client.get(path)
            assert response.status_code == 401, path
            assert response.headers["www-authenticate"] == "Bearer"
            assert client.get(path, headers=BEARER).status_code == 200, path
        assert client.post("/api/pause").status_code == 401
        assert client.post("/api/pause", headers=BEARER).status_code == 202
        spec = client.get("/openapi.json").json()  # the spec itself stays readable
        assert spec["paths"]["/api/state"]["get"]["security"] == [{"HTTPBearer": []}]


def test_loopback_reads_need_no_token_and_the_spec_declares_only_enforced_auth(sim):
    with serve(sim, TOKEN) as client:
        assert client.get("/api/state").status_code == 200
        assert client.post("/api/pause").status_code == 401
        paths = client.get("/openapi.json").json()["paths"]
        assert "security" not in paths["/api/state"]["get"]
        assert paths["/api/pause"]["post"]["security"] == [{"HTTPBearer": []}]
        assert "401" in paths["/api/pause"]["post"]["responses"]
    with serve(sim) as client:  # no token: no auth declared anywhere
        spec = client.get("/openapi.json").json()
        assert all("security" not in op for p in spec["paths"].values() for op in p.values())


def test_create_app_refuses_two_different_tokens(sim):
    with pytest.raises(ValueError, match="token"):
        create_app(sim, "a", policy=AccessPolicy.for_bind("127.0.0.1", "b"))


# --- body size --------------------------------------------------------------------------------
def test_bodies_over_64_kib_get_413_from_the_length_or_while_streaming(sim):
    small = b'{"v": 0.1}'
    at_limit = small + b" " * (MAX_BODY_BYTES - len(small))
    over = at_limit + b" "

    def chunks(data: bytes, size: int = 4096):
        for i in range(0, len(data), size):
            yield data[i : i + size]

    with serve(sim) as client:
        assert client.put("/api/drive", content=at_limit, headers=JSON).status_code == 202
        response = client.put("/api/drive", content=over, headers=JSON)
        assert response.status_code == 413 and "65536" in response.json()["detail"]
        chunked = client.put("/api/drive", content=chunks(over), headers=JSON)  # no length
        assert chunked.status_code == 413
        assert client.put("/api/drive", content=chunks(small), headers=JSON).status_code == 202
        huge = client.put("/api/drive", content=b"x" * (20 * MAX_BODY_BYTES), headers=JSON)
        assert huge.status_code == 413


# --- e-stop -----------------------------------------------------------------------------------
def test_estop_on_the_local_loop_stops_the_drive(sim):
    with serve(sim, TOKEN) as client:
        assert client.put("/api/drive", json={"v": 0.5, "omega": 0.3}, headers=BEARER).is_success
        wait_for(lambda: sim.snapshot().targets["drive"] == {"v": 0.5, "omega": 0.3})
        assert client.post("/api/estop").status_code == 401
        assert client.post("/api/estop", headers={**BEARER, "Origin": EVIL}).status_code == 403
        too_big = b"x" * (2 * MAX_BODY_BYTES)  # the body limit does not apply: none is read
        stop = client.post("/api/estop", headers={**BEARER, **JSON}, content=too_big)
        assert stop.status_code == 202
        assert stop.json()["queued"] == {"type": "set_drive", "v": 0.0, "omega": 0.0}
        wait_for(lambda: sim.snapshot().targets["drive"] == {"v": 0.0, "omega": 0.0})
        assert sim.snapshot().rejected_commands == 0
        assert client.get("/api/health").status_code == 200  # the connection goes on


def test_estop_with_a_remote_loop_sends_the_bridge_estop_even_when_it_looks_gone(sim):
    remote = FakeRemote(sim)
    with serve(remote) as client:
        response = client.post("/api/estop")
        assert response.status_code == 202 and response.json()["queued"] == {"type": "estop"}
        assert remote.estops == 1


def test_teleop_router_applies_the_same_policy(sim):
    remote = FakeRemote(sim)
    policy = AccessPolicy.for_bind("0.0.0.0", TOKEN)
    app = create_app(remote, TOKEN, policy=policy)
    app.include_router(create_teleop_router(remote, policy=policy))
    bare = FastAPI()  # the router alone: its own dependency checks Host and Origin
    bare.include_router(create_teleop_router(remote, policy=AccessPolicy.for_bind("127.0.0.1")))
    with LiveServer(app) as server, httpx.Client(base_url=server.url, timeout=10) as client:
        assert client.get("/api/teleop/status").status_code == 401
        assert client.get("/api/teleop/status", headers=BEARER).json()["bridge_alive"] is False
        assert client.post("/api/teleop/estop").status_code == 401
        evil = client.post("/api/teleop/estop", headers={**BEARER, "Origin": EVIL})
        assert evil.status_code == 403
        assert client.post("/api/teleop/estop", headers=BEARER).status_code == 202
        assert client.post("/api/teleop/arm", headers=BEARER).status_code == 503
    with LiveServer(bare) as server, httpx.Client(base_url=server.url, timeout=10) as client:
        assert client.post("/api/teleop/estop", headers={"Origin": EVIL}).status_code == 403
        assert client.get("/api/teleop/status", headers={"Host": "evil.example"}).status_code == 403
        assert client.post("/api/teleop/estop").status_code == 202
    assert remote.estops == 2


# --- the run queue ----------------------------------------------------------------------------
SLOW_RUNNER = """
import time

pytestmark = pytest.mark.e2e

def run_scenario(robot, scenario, controller, duration_s, out_dir, progress):
    time.sleep(60)
    return {}
"""


def test_runs_beyond_the_queue_bound_get_429(sim, tmp_path, monkeypatch):
    (tmp_path / "slow_runner.py").write_text(textwrap.dedent(SLOW_RUNNER))
    monkeypatch.syspath_prepend(str(tmp_path))
    jobs = JobManager(runs_dir=tmp_path, runner="slow_runner:run_scenario", max_pending=2)
    try:
        with serve(sim, jobs=jobs, tmp_path=tmp_path) as client:
            for _ in range(2):
                assert client.post("/api/runs", json={"scenario": "goal"}).status_code == 202
            full = client.post("/api/runs", json={"scenario": "goal"})
            assert full.status_code == 429 and "at most 2" in full.json()["detail"]
            assert len(client.get("/api/runs").json()) == 2
        with pytest.raises(JobQueueFullError):
            jobs.submit("wip7", "goal")
    finally:
        jobs.close()


# --- `wheelie serve --allow-origin` ------------------------------------------------------------
def test_serve_builds_the_policy_from_host_token_and_allow_origin(capsys):
    from server import app
    from server.cli import build_parser

    def args(*argv: str):
        return build_parser().parse_args(["serve", *argv])

    docker = app.access_policy(args("--host", "0.0.0.0", "--token", TOKEN))
    assert docker.hosts == frozenset({"*"}) and docker.token == TOKEN
    assert docker.token_required_for_reads
    named = app.access_policy(
        args("--allow-origin", "http://ui.example:8080", "--allow-origin", "https://b.example")
    )
    assert named.origins == {"http://ui.example:8080", "https://b.example"}
    assert not named.token_required_for_reads
    for bad in ("ui.example:8080", "ftp://ui.example", "http://ui.example/p", "http://[::1"):
        assert app.main(args("--allow-origin", bad)) == 2
        assert "--allow-origin" in capsys.readouterr().err
