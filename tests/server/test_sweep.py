"""`wheelie sweep`: spec checks (the bad key named, no coercion), designs, the overrides a point
makes, and real short wip7 sweeps through the process pool: results of every point, a crashing
or hanging point recorded as failed while the sweep goes on, and --resume after a SIGKILL."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from server import sweep
from server.cli import main as cli_main
from server.runner import apply_overrides, prepare_scenario, simulate
from server.sweep import (
    METRICS,
    Point,
    PointRun,
    ProcessEngine,
    SpecError,
    parse_spec,
    plan_sweep,
    run_sweep,
)

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]
BASE = {"robot": "wip7", "scenario": "goal", "duration_s": 1.0}
GRID_TOML = """
robot = "wip7"
scenario = "goal"
duration_s = {duration}
metrics = ["success", "fell", "goal_error_m", "ee_pos_err_max_m"]
criteria = {{ fell = false }}

[params]
"tasks.posture.weight" = {{ values = [0.5, 2.0] }}
"goal.x_m" = {{ low = 1.0, high = 2.0, steps = 2 }}
"""


def spec(**changes):
    return parse_spec({**BASE, **changes})


def write(tmp_path: Path, text: str, name: str = "grid.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def rows_of(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "points.jsonl").read_text().splitlines()]


# --- the spec ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("changes", "key", "needle"),
    [
        (
            {"params": {"tasks.nope.weight": {"values": [1.0]}}},
            'params."tasks.nope.weight"',
            "posture",
        ),
        ({"params": {"tasks.posture.gain": {"values": [1.0]}}}, "params", "weight, kp, kv"),
        ({"params": {"speed": {"values": [1.0]}}}, "params.speed", "kinds"),
        ({"params": {"tasks.posture.weight": {"values": [True]}}}, "params", "number"),
        ({"params": {"tasks.posture.weight": {"values": ["0.3"]}}}, "params", "number"),
        ({"params": {"tasks.posture.enabled": {"values": [1]}}}, "params", "bool"),
        ({"params": {"tasks.posture.weight": {"low": 2.0, "high": 1.0}}}, "params", "below"),
        ({"params": {"tasks.posture.weight": {"low": 1.0}}}, "params", "both"),
        ({"params": {"tasks.posture.weight": {"low": 0.0, "high": 1.0}}}, "params", "steps"),
        ({"params": {"tasks.posture.weight": {"values": [-1.0]}}}, "params", "outside"),
        ({"params": {"friction.tray_cup": {"values": [0.3]}}}, "params", "no cup"),
        ({"params": {"payload.mass_kg": {"values": [1.0]}}}, "params", "no cup"),
        ({"params": {"mpc.dt": {"values": [0.02]}}}, "params", "fixed"),
        ({"params": {"mpc.Q.9": {"values": [1.0]}}}, "params", "entries 0..3"),
        ({"params": {"mpc.horizon_steps": {"values": [2.5]}}}, "params", "integer"),
        ({"params": {"mpc.horizon_steps": {"values": [0]}}}, "params", "outside"),
        ({"params": {"push.body": {"values": ["nope"]}}}, "params", "torso"),
        ({"params": {"goal.z_m": {"values": [1.0]}}}, "params", "x_m"),
        ({"params": {}}, "params", "at least 1"),
        ({"robot": "nope", "params": {"goal.x_m": {"values": [1.0]}}}, "robot", "known"),
        ({"scenario": "nope", "params": {"goal.x_m": {"values": [1.0]}}}, "scenario", "known"),
        ({"duration_s": "2", "params": {"goal.x_m": {"values": [1.0]}}}, "duration_s", "number"),
        ({"params": {"goal.x_m": {"values": [1.0]}}, "speed": 1}, "speed", "Extra"),
        ({"params": {"goal.x_m": {"values": [1.0]}}, "metrics": ["nope"]}, "metrics", "nope"),
        (
            {"params": {"goal.x_m": {"values": [1.0]}}, "criteria": {"nope_max": 1}},
            "criteria",
            "nope",
        ),
        (
            {"params": {"goal.x_m": {"values": [1.0]}}, "criteria": {"fell_max": True}},
            "criteria",
            "bound",
        ),
        (
            {"params": {"goal.x_m": {"values": [1.0]}}, "fixed": {"goal.x_m": 2.0}},
            'fixed."goal.x_m"',
            "varied",
        ),
        (
            {"params": {"goal.x_m": {"values": [1.0]}}, "design": {"kind": "random"}},
            "design.samples",
            "needs",
        ),
        (
            {"params": {"goal.x_m": {"low": 0.0, "high": 1.0, "steps": 2000}}},
            "design",
            "at most",
        ),
    ],
)
def test_a_bad_spec_names_its_key(changes, key, needle):
    with pytest.raises(SpecError) as exc:
        sweep.check_spec(spec(**changes), limit=1000)
    assert exc.value.key.startswith(key), exc.value
    assert needle in str(exc.value)


@pytest.mark.parametrize("path", sorted(REPO.glob("robots/*/sweeps/*.toml")), ids=lambda p: p.stem)
def test_the_example_specs_check(path):
    from server import tune

    spec = sweep.load_spec(path)
    if spec.tune is not None:
        tune.check_tune(spec)
    else:
        assert sweep.check_spec(spec)[1]


def test_a_toml_spec_error_names_the_file_key(tmp_path):
    path = write(
        tmp_path, 'robot = "wip7"\nscenario = "goal"\n[params]\n"goal.x_m" = { values = 1 }\n'
    )
    with pytest.raises(SpecError) as exc:
        sweep.load_spec(path)
    assert exc.value.key == 'params."goal.x_m".values'
    assert exc.value.loc == ("params", "goal.x_m", "values")
    assert sweep.load_spec(write(tmp_path, GRID_TOML.format(duration=1.0))).name == "grid"


def test_designs_grid_random_and_halton():
    grid = sweep.check_spec(
        spec(
            params={
                "mpc.horizon_steps": {"low": 50, "high": 52, "steps": 5},
                "goal.x_m": {"values": [1, 2]},
            }
        )
    )[1]
    assert [p.params for p in grid][:3] == [
        {"mpc.horizon_steps": 50, "goal.x_m": 1},
        {"mpc.horizon_steps": 50, "goal.x_m": 2},
        {"mpc.horizon_steps": 51, "goal.x_m": 1},
    ]
    assert len(grid) == 6  # 5 steps rounded to 3 integers
    ranges = {
        "tasks.posture.weight": {"low": 0.1, "high": 10.0, "log": True},
        "push.body": {"values": ["torso", "base"]},
    }
    for kind in ("random", "halton"):
        points = sweep.check_spec(
            spec(params=ranges, design={"kind": kind, "samples": 32, "seed": 3})
        )[1]
        weights = [p.params["tasks.posture.weight"] for p in points]
        assert len(points) == 32 and all(0.1 <= w <= 10.0 for w in weights)
        assert {p.params["push.body"] for p in points} == {"torso", "base"}
        again = sweep.check_spec(
            spec(params=ranges, design={"kind": kind, "samples": 32, "seed": 3})
        )[1]
        assert [p.params for p in again] == [p.params for p in points]  # seeded: reproducible
    h = sweep.halton(4, 2)
    np.testing.assert_allclose(h[:, 0], [0.5, 0.25, 0.75, 0.125])
    np.testing.assert_allclose(h[:, 1], [1 / 3, 2 / 3, 1 / 9, 4 / 9])


def test_a_point_overrides_tasks_mpc_goal_and_push():
    s = spec(
        params={"mpc.Q.1": {"values": [7.0]}, "push.force_n": {"values": [-50.0]}},
        fixed={
            "tasks.posture.weight": 3,
            "tasks.posture.enabled": False,
            "mpc.horizon_steps": 80,
            "goal.x_m": 2.5,
            "push.t_s": 0.5,
        },
    )
    ctx, points = sweep.check_spec(s)
    rig = apply_overrides(prepare_scenario("wip7", "goal"), points[0].overrides)
    ctrl = rig.controller
    assert ctrl.task_params["posture"].weight == 3.0 and not ctrl.task_params["posture"].enabled
    assert ctrl.mpc_params.horizon_steps == 80
    assert ctrl.mpc_params.Q[1] == 7.0 and ctrl.mpc_params.Q[0] == ctx.mpc_defaults["Q"][0]
    assert rig.targets.goal.x_m == rig.scenario.goal.x_m == 2.5
    (push,) = rig.scenario.pushes
    assert (push.t_s, push.duration_s, push.body) == (0.5, 0.2, "torso")
    np.testing.assert_allclose(push.force_n, [-50.0 * a for a in ctx.push_axis])
    assert math.isclose(np.linalg.norm(push.force_n), 50.0)


# --- real sweeps -----------------------------------------------------------------------------
def test_a_grid_sweep_writes_every_point(tmp_path, capsys):
    path = write(tmp_path, GRID_TOML.format(duration=1.0))
    out = tmp_path / "out"
    argv = ["sweep", str(path), "--out", str(out), "--jobs", "2", "--json", "--no-progress"]
    assert cli_main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["points"], summary["ok"], summary["failed"]) == (4, 4, 0)
    assert summary["success"] == 4  # by the spec's criteria (not fallen), not the scenario's
    rows = json.loads((out / "results.json").read_text())
    assert [r["params"] for r in rows] == [
        {"tasks.posture.weight": w, "goal.x_m": x} for w in (0.5, 2.0) for x in (1.0, 2.0)
    ]
    assert all(r["status"] == "ok" and r["wall_s"] > 0 for r in rows)
    assert set(rows[0]["metrics"]) == {"success", "fell", "goal_error_m", "ee_pos_err_max_m"}
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert csv_lines[0].startswith("index,status,wall_s,tasks.posture.weight,goal.x_m,success")
    assert len(csv_lines) == 5
    err = {r["params"]["goal.x_m"]: r["metrics"]["goal_error_m"] for r in rows[:2]}
    assert err[2.0] > err[1.0] + 0.5  # the goal moved
    # the same numbers as `wheelie run`'s code path, run here (the MPC inline, as a sweep's
    # runs: the thread's plans are the same unless a loaded machine makes it miss a deadline)
    overrides = sweep.check_spec(sweep.load_spec(path))[1][3].overrides
    again = simulate("wip7", "goal", overrides=overrides, duration_s=1.0, mpc_thread=False)
    assert rows[3]["metrics"]["goal_error_m"] == again["goal_error_m"]
    plots = sorted(p.name for p in (out / "plots").iterdir())
    assert plots == [
        "margin__goal.x_m.png",
        "margin__tasks.posture.weight.png",
        "success_map__tasks.posture.weight__goal.x_m.png",
    ]
    assert set(summary) >= {"points", "ran", "skipped", "ok", "failed", "success", "out_dir"}


@dataclass(frozen=True)
class FaultyRun(PointRun):
    """Real runs, except: weight 0.5 kills its worker, 1.0 raises, 4.0 hangs."""

    def __call__(self, point: Point) -> dict:
        weight = point.params["tasks.posture.weight"]
        if weight == 0.5:
            os._exit(3)
        if weight == 1.0:
            raise RuntimeError("boom")
        if weight == 4.0:
            time.sleep(120)
        return super().__call__(point)


def test_failed_points_are_recorded_and_the_sweep_goes_on(tmp_path):
    s = spec(params={"tasks.posture.weight": {"values": [0.5, 1.0, 4.0, 2.0, 3.0]}})
    plan = plan_sweep(s, tmp_path / "out")
    with ProcessEngine(2, timeout_s=8.0) as engine:
        summary = run_sweep(plan, engine, point_fn=FaultyRun("wip7", "goal", "hierarchical", 1.0))
    rows = {
        r["params"]["tasks.posture.weight"]: r
        for r in json.loads((tmp_path / "out" / "results.json").read_text())
    }
    assert rows[0.5]["status"] == "failed" and "exit code 3" in rows[0.5]["error"]
    assert rows[1.0]["status"] == "failed" and "RuntimeError: boom" in rows[1.0]["error"]
    assert rows[4.0]["status"] == "timeout" and rows[4.0]["wall_s"] >= 8.0
    assert rows[2.0]["status"] == rows[3.0]["status"] == "ok"
    assert set(rows[2.0]["metrics"]) == set(METRICS)
    assert (summary["ok"], summary["failed"]) == (2, 3)


def test_resume_after_sigkill_skips_the_finished_points(tmp_path):
    path = write(tmp_path, GRID_TOML.format(duration=2.0))
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "server.cli", "sweep", str(path), "--out", str(out)]
    proc = subprocess.Popen(
        [*argv, "--jobs", "1", "--no-progress"], cwd=REPO, stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "points.jsonl").is_file() or not (out / "points.jsonl").read_bytes():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no point finished in 120 s"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(10)
        proc.stderr.close()
    before = rows_of(out)
    assert 1 <= len(before) < 4
    done = subprocess.run(
        [*argv, "--resume", "--json", "--no-progress"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    after = rows_of(out)
    assert after[: len(before)] == before  # the finished rows were kept, not redone
    assert sorted(r["index"] for r in after) == [0, 1, 2, 3]
    assert summary["skipped"] == len(before) and summary["ran"] == 4 - len(before)
    assert len(json.loads((out / "results.json").read_text())) == 4


def test_an_out_dir_with_a_sweep_is_not_reused_without_resume(tmp_path, capsys):
    s = spec(params={"goal.x_m": {"values": [1.0]}})
    sweep.ResultStore(tmp_path).create(plan_sweep(s, tmp_path).doc)  # as run_sweep starts
    with pytest.raises(sweep.OutDirError, match="--resume"):
        plan_sweep(s, tmp_path)
    with pytest.raises(sweep.OutDirError, match="another spec"):
        plan_sweep(spec(params={"goal.x_m": {"values": [2.0]}}), tmp_path, resume=True)
    path = write(tmp_path, GRID_TOML.format(duration=1.0))
    assert cli_main(["sweep", str(path), "--resume", "--no-progress"]) == 2
    assert "--out" in capsys.readouterr().err
