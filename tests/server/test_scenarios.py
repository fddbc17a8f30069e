"""The paper's scenarios end to end with the hierarchical controller, asserting their figures
(issue: controller). Durations are shortened to what the criteria need."""

from __future__ import annotations

import pytest

from server.runner import run_scenario
from server.scenarios import load_scenario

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
    failed = {k: (metrics.get(k.removesuffix("_max")), bound) for k, bound in criteria.items()
              if not _holds(metrics.get(k.removesuffix("_max")), k, bound)}
    assert not failed, f"{robot}/{scenario}: (value, bound) {failed}"
    assert metrics["success"]
    assert metrics["qp_failures"] == 0


def _holds(value, key: str, bound) -> bool:
    if key.endswith("_max"):
        return value is not None and value <= bound
    return value == bound
