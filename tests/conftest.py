"""Test tiers (pytest markers, `make test-fast` runs the first):

- `unit`: functions and single components in this process: no servers, no other processes,
  no browser, no closed loop of more than a second or two. A test without a tier mark is unit.
- `e2e`: closed loops on real MuJoCo, real servers (uvicorn, viser, Zenoh), subprocesses.
- `browser`: real Chromium through playwright.

A module (or a test) states its tier with `pytestmark = pytest.mark.e2e` (or `browser`);
tests/test_tiers.py checks that modules which start processes, servers or browsers say so.
"""

from __future__ import annotations

import pytest

TIERS = ("unit", "e2e", "browser")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if not any(item.get_closest_marker(tier) for tier in TIERS[1:]):
            item.add_marker(pytest.mark.unit)
