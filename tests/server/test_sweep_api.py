"""`POST /api/sweeps`: a valid spec runs (real wip7 points in a background process) with its
progress in `GET /api/sweeps/{id}`; a bad one is refused with 422 naming the key (strict types,
the robot's names); the queue is bounded (429)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from serverkit import LiveServer, wait_for

from server.api import create_app
from server.sweep import SweepManager

pytestmark = pytest.mark.e2e

VALID = {
    "name": "api",
    "robot": "wip7",
    "scenario": "goal",
    "duration_s": 1.0,
    "params": {"tasks.posture.weight": {"values": [0.5, 2.0]}},
    "jobs": 2,
}


@pytest.fixture
def served(loop, tmp_path):
    manager = SweepManager(tmp_path / "sweeps", max_pending=1)
    app = create_app(loop, None, None, runs_dir=str(tmp_path), sweeps=manager)
    with LiveServer(app) as server, httpx.Client(base_url=server.url, timeout=30) as client:
        yield client
    manager.close()


def test_a_sweep_runs_with_progress_and_the_queue_is_bounded(served):
    client = served
    accepted = client.post("/api/sweeps", json=VALID)
    assert accepted.status_code == 202, accepted.text
    job = accepted.json()
    assert job["total"] == 2 and job["status"] in ("queued", "running")
    full = client.post("/api/sweeps", json=VALID)
    assert full.status_code == 429 and "at most 1" in full.json()["detail"]

    def finished():
        j = client.get(f"/api/sweeps/{job['id']}").json()
        return j if j["status"] in ("done", "failed") else None

    final = wait_for(finished, timeout_s=180, interval_s=0.2)
    assert final["status"] == "done", final["error"]
    assert (final["done"], final["failed"], final["progress"]) == (2, 0, 1.0)
    assert final["summary"]["ok"] == 2 and Path(final["out_dir"], "results.csv").is_file()
    assert [j["id"] for j in client.get("/api/sweeps").json()] == [job["id"]]
    assert client.get("/api/sweeps/nope").status_code == 404


@pytest.mark.parametrize(
    ("changes", "loc", "needle"),
    [
        (
            {"params": {"tasks.nope.weight": {"values": [1.0]}}},
            ["body", "params", "tasks.nope.weight"],
            "posture",
        ),
        ({"params": {"tasks.posture.weight": {"values": [True]}}}, None, "number"),
        ({"duration_s": "1.0"}, ["body", "duration_s"], "number"),
        ({"speed": 1.0}, ["body", "speed"], "Extra"),
        ({"jobs": 0}, ["body", "jobs"], "greater"),
        ({"robot": "nope"}, ["body", "robot"], "wip7"),
        ({"tune": {"trials": 3, "minimize": {"fell": 1}}}, ["body", "tune"], "Extra"),
        (
            {"params": {"goal.x_m": {"low": 0.0, "high": 1.0, "steps": 2000}}},
            ["body", "design"],
            "at most 1000",
        ),
    ],
)
def test_a_bad_sweep_gets_422_naming_the_key(served, changes, loc, needle):
    response = served.post("/api/sweeps", json={**VALID, **changes})
    assert response.status_code == 422, response.text
    body = response.json()
    assert needle in body["message"]
    if loc is not None:
        assert body["detail"][0]["loc"] == loc
    assert served.get("/api/sweeps").json() == []
