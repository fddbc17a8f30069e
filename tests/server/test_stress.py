"""`wheelie stress`: the bisection core on pure predicates, the overrides a trial applies, one
real push margin end to end (wip7, shortened runs, two worker processes) and bad usage."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import partial
from pathlib import Path

import mujoco
import numpy as np
import pytest

from server.cli import main as cli_main
from server.runner import Overrides, apply_overrides, prepare_scenario
from server.stress import PLANS, Evaluator, Plan, UsageError, doubling, grid, scan, search

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]
REPORT_KEYS = {
    "robot",
    "scenario",
    "controller",
    "margin",
    "value",
    "unit",
    "runs",
    "body",
    "direction",
}


def below(threshold: float, points: list[float]) -> list[bool]:
    return [x <= threshold for x in points]


def above(threshold: float, points: list[float]) -> list[bool]:
    return [x >= threshold for x in points]


def record_below(threshold: float, value: float) -> dict:
    """A trial record for a process pool (module level: picklable)."""
    return {"value": value, "ok": value <= threshold}


def counting(predicate):
    rounds = []

    def evaluate(points):
        rounds.append(list(points))
        return predicate(points)

    return evaluate, rounds


@pytest.mark.parametrize("threshold_n", [30.0, 1234.5, 7999.0])
def test_push_search_finds_the_largest_passing_value_within_tol(threshold_n):
    evaluate, rounds = counting(partial(below, threshold_n))
    result = search(evaluate, PLANS["push"], tol=25.0)
    assert threshold_n - 25.0 <= result.value <= threshold_n
    assert not result.at_bound
    assert result.runs == sum(map(len, rounds)) == len(result.trials)
    assert all(ok == (x <= threshold_n) for x, ok in result.trials)


def test_a_scan_gives_the_margin_every_safer_value_passed():
    """Not monotone (a closed loop's pushes): 1400 fails between passing values. Bisection
    would report whichever side its points land on; the scan reports 1300."""
    survives = {1000.0: True, 1100.0: True, 1200.0: True, 1300.0: True, 1400.0: False}
    survives |= {1500.0: True, 1600.0: False}
    result = scan(
        lambda points: [survives[x] for x in points], PLANS["push"], grid("1000:1600:100")
    )
    assert result.value == 1300.0 and not result.at_bound and result.runs == 7
    cup = {0.01: False, 0.02: True, 0.03: False, 0.04: True, 0.05: True}  # lower is better
    result = scan(
        lambda points: [cup[round(x, 2)] for x in points],
        PLANS["friction"],
        [0.01, 0.02, 0.03, 0.04, 0.05],
    )
    assert result.value == 0.04
    result = scan(partial(below, 1e9), PLANS["push"], grid("100:300:100"))
    assert (result.value, result.at_bound) == (300.0, True)  # nothing failed: not bracketed
    assert scan(partial(below, 0.0), PLANS["push"], [100.0]).value is None


@pytest.mark.parametrize("text", ["1:2", "a:b:c", "2:1:1", "0:1:0", "0:1000:1", "0:inf:1"])
def test_a_bad_scan_grid_is_refused(text):
    with pytest.raises(UsageError, match="--scan"):
        grid(text)


def test_friction_search_finds_the_smallest_passing_value_within_tol():
    result = search(partial(above, 0.37), PLANS["friction"], tol=0.01)
    assert 0.37 <= result.value <= 0.38
    assert result.trials[0] == (1.5, True)  # the range's top is checked first
    assert result.runs == 1 + 8  # then log2(1.5 / 0.01) halvings


def test_k_ary_search_takes_fewer_rounds_with_more_jobs():
    plan = Plan("1", 0.0, 0.0, True, lambda jobs: [100.0])
    serial, serial_rounds = counting(partial(below, 61.8))
    parallel, parallel_rounds = counting(partial(below, 61.8))
    one = search(serial, plan, tol=1.0, jobs=1)
    four = search(parallel, plan, tol=1.0, jobs=4)
    for result in (one, four):
        assert 60.8 <= result.value <= 61.8
    assert all(len(points) == 4 for points in parallel_rounds[1:])
    assert len(parallel_rounds) < len(serial_rounds)
    assert four.runs == sum(map(len, parallel_rounds))


def test_search_reports_an_unbracketed_margin():
    capped = search(partial(below, 1e9), PLANS["push"], tol=25.0)
    assert capped.value == 8000.0 and capped.at_bound
    assert (
        [x for x, _ in capped.trials]
        == doubling(400.0, 8000.0)
        == [400.0, 800.0, 1600.0, 3200.0, 6400.0, 8000.0]
    )
    never = search(partial(above, 2.0), PLANS["friction"], tol=0.01)
    assert never.value is None and never.at_bound and never.runs == 1
    nothing = search(partial(below, -1.0), PLANS["payload"], tol=0.5)
    assert nothing.value == 0.0 and nothing.at_bound  # 0 kg is assumed, not run


def test_evaluator_runs_a_round_in_worker_processes():
    evaluate = Evaluator(partial(record_below, 700.0), jobs=2)
    try:
        result = search(evaluate, PLANS["push"], tol=25.0, jobs=2)
    finally:
        evaluate.close()
    assert 675.0 <= result.value <= 700.0
    assert [r["value"] for r in evaluate.records] == [x for x, _ in result.trials]


def test_overrides_set_friction_and_mass_in_the_model():
    rig = prepare_scenario("krang", "cup-tray", "decoupled")
    m = rig.backend.model
    cup = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "cup")
    tray = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tray")
    mass0_kg, inertia0 = float(m.body_mass[cup]), m.body_inertia[cup].copy()
    apply_overrides(
        rig,
        Overrides(sliding_friction={"tray": 0.7, "cup": 0.7}, body_mass_kg={"cup": 4 * mass0_kg}),
    )
    on = np.isin(m.geom_bodyid, [cup, tray])
    assert on.sum() >= 2 and np.all(m.geom_friction[on, 0] == 0.7)
    assert m.body_mass[cup] == 4 * mass0_kg
    np.testing.assert_allclose(m.body_inertia[cup], 4 * inertia0)
    np.testing.assert_allclose(rig.backend.data.qpos, rig.robot.initial_qpos())


def test_push_margin_end_to_end_in_two_processes():
    """wip7 driving to 5 m, pushed forward on its torso at t = 2 s; 8 s runs reach the goal."""
    argv = [
        "stress",
        "--robot",
        "wip7",
        "--scenario",
        "goal",
        "--margin",
        "push",
        "--duration",
        "8",
        "--tol",
        "200",
        "--jobs",
        "2",
        "--json",
    ]
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert set(report) >= REPORT_KEYS
    assert report["value"] > 0.0 and report["unit"] == "N"
    assert (report["body"], report["direction"]) == ("torso", "forward")
    assert report["runs"] == len(report["trials"]) > 2
    passed = [t["value"] for t in report["trials"] if t["ok"]]
    failed = [t["value"] for t in report["trials"] if not t["ok"]]
    assert report["value"] == max(passed) and min(failed) - report["value"] <= 200.0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--robot", "krang", "--scenario", "push", "--margin", "friction"], "cup"),
        (["--robot", "krang", "--scenario", "push", "--margin", "payload"], "cup"),
        (
            ["--robot", "krang", "--scenario", "push", "--margin", "push", "--body", "Nope"],
            "Bracket",
        ),
        (["--robot", "nope", "--scenario", "push", "--margin", "push"], "known"),
        (["--robot", "wip7", "--scenario", "nope", "--margin", "push"], "known"),
        (["--robot", "wip7", "--scenario", "goal", "--margin", "push", "--tol", "0"], "tol"),
        (["--robot", "wip7", "--scenario", "goal", "--margin", "push", "--scan", "9:1:1"], "scan"),
    ],
)
def test_bad_usage_exits_2(argv, needle, capsys):
    assert cli_main(["stress", *argv]) == 2
    assert needle in capsys.readouterr().err


def test_unknown_margin_exits_2():
    with pytest.raises(SystemExit) as exc:
        cli_main(["stress", "--robot", "wip7", "--scenario", "goal", "--margin", "speed"])
    assert exc.value.code == 2
