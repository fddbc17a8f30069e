"""`wheelie sweep --ray auto`: the same points as Ray tasks on a local Ray (started here), the
robots package shipped to the workers: the same metrics as the process pool (the sim is
deterministic), and a point that raises recorded as failed. Skipped where ray is not installed
(`pip install -e '.[cluster]'`)."""

from __future__ import annotations

import json
import sys

import pytest

from server import sweep
from server.cli import main as cli_main

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.e2e

SPEC = """
robot = "wip7"
scenario = "goal"
duration_s = 1.0

[params]
"tasks.posture.weight" = { values = [0.5, 2.0] }
"""


def robots_origin(_item) -> str:
    """Where a worker imported the robots package from (sent by value: workers lack tests/)."""
    import robots

    return robots.__file__


def boom(_item):
    raise ValueError("boom on a Ray worker")


def test_ray_gives_the_pool_s_metrics_and_records_a_failed_point(tmp_path, capsys, monkeypatch):
    # Ray's local workers start in the driver's folder, first on their sys.path: away from the
    # repo, they import the robots package Ray shipped
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "ray.toml"
    path.write_text(SPEC)
    results = {
        "pool": sweep_metrics(path, tmp_path / "pool", capsys)
    }  # forks: before Ray's threads
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with sweep.RayEngine("auto", jobs=2, timeout_s=120) as engine:  # one Ray for the test
        results["ray"] = sweep_metrics(path, tmp_path / "ray", capsys, "--ray", "auto")
        assert ray.is_initialized()  # the CLI's engine used the running Ray, did not stop it
        (origin,) = engine.run(robots_origin, [(0, None)])
        (failed,) = engine.run(boom, [(1, None)])
    assert not ray.is_initialized()  # the Ray an engine started is stopped with it
    assert results["ray"] == results["pool"]
    assert origin.status == "ok" and "runtime_resources" in origin.value  # shipped, not ours
    assert failed.status == "failed" and "boom on a Ray worker" in failed.error


def sweep_metrics(path, out, capsys, *extra: str) -> list[dict]:
    """`wheelie sweep` of the spec: each point's metrics but the timings."""
    argv = ["sweep", str(path), "--out", str(out), "--jobs", "2", "--json", "--no-progress"]
    assert cli_main([*argv, *extra]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] == 2
    rows = json.loads((out / "results.json").read_text())
    return [{k: v for k, v in r["metrics"].items() if k not in sweep.TIMING_METRICS} for r in rows]
