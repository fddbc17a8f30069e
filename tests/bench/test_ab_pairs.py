"""`python -m bench.ab_pairs`: two resident checkouts' closed loops in interleaved pairs.

A smoke test of the tool (real MuJoCo loops in two child processes), here this checkout
against itself: every robot and figure is reported. No timing assertions.
"""

from __future__ import annotations

import json
import math
import os

import pytest

from bench import ab_pairs
from bench.loop_bench import LOOPS

pytestmark = pytest.mark.e2e

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_pairs_report_every_robot_and_figure(capsys):
    assert ab_pairs.main([ROOT, ROOT, "--pairs", "2", "--segment-s", "0.02", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {robot for robot, _ in LOOPS}
    for figures in result.values():
        assert set(figures) == set(ab_pairs.FIGURES)
        for ratio, q25, q75, base, new in figures.values():
            assert all(math.isfinite(x) and x > 0.0 for x in (ratio, q25, q75, base, new))
            assert q25 <= ratio <= q75
