"""The served OpenAPI spec against the live server (issue 18): schemathesis generates requests
from /openapi.json (valid and invalid bodies, path parameters, with and without the token) and
checks every answer: no 5xx, a documented status code and content type, a body matching the
declared schema, and declared auth actually enforced.

A real uvicorn on a free port (not ASGI in-process), the policy of the Dockerfile's
`--host 0.0.0.0 --token T` (token on reads and writes), a real SimLoop kept paused (the
generated `POST /api/resume` may un-pause it: the hold controller just keeps ticking), and the
teleop router on a stand-in remote. The budget is a few examples per operation (~30 of them):
well under a minute on 2 cores.
"""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis import checks
from schemathesis.generation import GenerationMode
from serverkit import FakeRemote, LiveServer, hold_factory, wait_for

from server import commands as cmds
from server.api import create_app
from server.api_teleop import create_teleop_router
from server.guard import AccessPolicy
from server.jobs import JobManager
from server.loop import SimLoop

pytestmark = pytest.mark.e2e

TOKEN = "s3cret"
POLICY = AccessPolicy.for_bind("0.0.0.0", TOKEN)
EXAMPLES_PER_OPERATION = 12
CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_headers_conformance,
    checks.response_schema_conformance,
    checks.ignored_auth,
]


@pytest.fixture(scope="module")
def live_url(robot, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("schemathesis")
    loop = SimLoop(robot, hold_factory)
    loop.start()
    loop.submit(cmds.Pause())
    wait_for(lambda: loop.snapshot().paused)
    jobs = JobManager(runs_dir=tmp, runner="no_such_module_here:run_scenario", max_pending=2)
    app = create_app(
        loop, None, jobs, runs_dir=str(tmp), presets_dir=tmp / "presets", policy=POLICY
    )
    remote = FakeRemote(loop)
    remote.alive = True  # a live bridge: arm's documented 503 (no bridge) is no server fault
    app.include_router(create_teleop_router(remote, policy=POLICY))
    with LiveServer(app) as server:
        yield server.url
    jobs.close()
    loop.stop()


def served_spec() -> dict:
    """The spec the live server serves (the test checks they are equal), built without a loop:
    routes touch the loop only when called. Built at import because schemathesis' lazy
    `from_fixture` does not run on pytest 9 (it sets `Node._nodeid`, gone there)."""
    app = create_app(None, policy=POLICY)
    app.include_router(create_teleop_router(None, policy=POLICY))
    return app.openapi()


schema = schemathesis.openapi.from_dict(served_spec())
schema.config.generation.update(
    modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
    max_examples=EXAMPLES_PER_OPERATION,
)


@schema.parametrize()
@settings(
    max_examples=EXAMPLES_PER_OPERATION,
    deadline=None,
    phases=[Phase.explicit, Phase.generate],  # no shrinking: a failure is reported as found
    suppress_health_check=list(HealthCheck),
    derandomize=True,  # the same requests every run
)
def test_every_operation_conforms_to_the_spec(case, live_url):
    case.call_and_validate(
        base_url=live_url, headers={"Authorization": f"Bearer {TOKEN}"}, checks=CHECKS
    )


def test_the_spec_tested_is_the_one_served_and_documents_the_guard_answers(live_url):
    spec = httpx.get(f"{live_url}/openapi.json").json()
    assert spec == served_spec()
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            for status in ("401", "403", "413"):
                assert status in op["responses"], (method, path, status)
    assert "429" in spec["paths"]["/api/runs"]["post"]["responses"]
