"""The paper's scenarios end to end with the hierarchical controller, asserting their figures
(issue: controller). Durations are shortened to what the criteria need."""

from __future__ import annotations

import pytest

from server.runner import prepare_scenario, run_scenario
from server.scenarios import load_scenario

pytestmark = pytest.mark.e2e

CASES = [  # robot, scenario, duration [s] (criteria must already hold by then)
    ("wip7", "goal", 8.0),
    ("krang", "cup-tray", 8.5),
    ("krang", "turn", 9.0),
    ("krang", "push", 5.0),
]


@pytest.mark.parametrize(("robot", "scenario", "duration_s"), CASES)
def test_scenario_meets_its_figures(robot, scenario, duration_s, tmp_path):
    metrics = run_scenario(robot, scenario, duration_s=duration_s, out_dir=tmp_path)
    criteria = load_scenario(robot, scenario).success
    failed = {
        k: (metrics.get(k.removesuffix("_max")), bound)
        for k, bound in criteria.items()
        if not _holds(metrics.get(k.removesuffix("_max")), k, bound)
    }
    assert not failed, f"{robot}/{scenario}: (value, bound) {failed}"
    assert metrics["success"]
    assert metrics["qp_failures"] == 0


def _holds(value, key: str, bound) -> bool:
    if key.endswith("_max"):
        return value is not None and value <= bound
    return value == bound


def test_scenario_task_tables_are_checked_and_applied():
    from server.scenarios import ScenarioError, _tasks

    assert _tasks({"waiter": {"enabled": True, "kp": 900}}, "s.toml", "krang") == {
        "waiter": {"enabled": True, "kp": 900.0}
    }
    for bad, match in (
        ({"waitr": {"enabled": True}}, "no such task of krang; tasks: com_angle"),
        ({"waiter": {"enabled": 1}}, "enabled must be bool"),
        ({"waiter": {"kp": True}}, "kp must be float"),
        ({"waiter": {"gain": 1.0}}, "unknown key 'gain'"),
        ({"waiter": {"enabled": True}}, "no such task of wip7"),
    ):
        robot = "wip7" if "wip7" in match else "krang"
        with pytest.raises(ScenarioError, match=match):
            _tasks(bad, "s.toml", robot)
    rig = prepare_scenario("krang", "cup-tray")
    params = rig.controller.task_params
    assert params["waiter"].enabled and not params["ee_left_orientation"].enabled
    assert rig.scenario.goal.mean_speed_mps is None
    assert load_scenario("krang", "cup-tray-fast").goal.mean_speed_mps == 1.6
