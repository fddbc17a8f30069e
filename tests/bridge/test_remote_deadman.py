"""The remote deadman in real Chromium (the rig of bench/remote_deadman.py: a bridge subprocess
with the stand-in controller, the app's RemoteLoop and UI in this process, Playwright).

The operator arms with the page's Arm button and drives with the W key at 0.2 m/s; then the
tab goes away and the bridge must be `stopping` within 0.5 s, told by the app (`stop`, reason
`deadman`; no release, so the lease stays the app's):
- the page is closed; Chromium is SIGKILLed; Chromium is SIGSTOPped (the socket stays up, only
  the tab's silence tells);
- a tab whose websocket is cut reconnects with its controls and the E-stop live, and says in
  words why the robot stopped.
Latencies print with `-s`; bench/remote_deadman.py measures them over 20+ trials."""

from __future__ import annotations

import time

import pytest

from bench import remote_deadman as rd

pytestmark = pytest.mark.browser

STOP_WITHIN_S = 0.5  # the bound for a closed tab
FREEZE_STOP_WITHIN_S = 0.5  # silence 0.3 s + one heartbeat period, then the app's stop


@pytest.fixture(scope="module")
def rig():
    rig = rd.Rig().start()
    try:
        yield rig
    finally:
        rig.close()


def check_deadman_stop(result: dict, within_s: float) -> None:
    assert result["reason"] == "deadman", result
    assert result["operator"] == rd.OPERATOR, "the app must not release the lease"
    assert 0.0 < result["latency_s"] < within_s, result
    assert result["lapse"] is not None and result["lapse"]["source"].startswith("ui:")


@pytest.mark.timeout(120)
def test_closing_the_tab_stops_the_robot(rig):
    results = [rd.trial_close(rig) for _ in range(2)]
    print("\n" + rd.summary(results))
    for result in results:
        check_deadman_stop(result, STOP_WITHIN_S)
        assert result["lapse"]["gone"], "a closed tab is gone, not merely silent"


@pytest.mark.timeout(120)
def test_killing_or_freezing_the_browser_stops_the_robot(rig):
    killed = rd.trial_own_browser(rig, "kill")
    frozen = rd.trial_own_browser(rig, "freeze")
    print("\n" + rd.summary([killed, frozen]))
    check_deadman_stop(killed, STOP_WITHIN_S)
    check_deadman_stop(frozen, FREEZE_STOP_WITHIN_S)
    assert not frozen["lapse"]["gone"], "a frozen tab's socket is still open: silent"


@pytest.mark.timeout(120)
def test_a_reconnected_tab_has_its_controls_and_says_why_the_robot_stopped(rig):
    page = rd.open_operator_page(rig, rig.browser)
    try:
        rd.arm_and_drive(rig, page, 0.2, 0.5)
        old_id = rig.ui.ui.roles.operator
        cut_s = time.monotonic()
        rig.ui.server._websock_server.disconnect_all_clients()  # the network drops it
        result = rd.measure_stop(rig, cut_s)
        check_deadman_stop(result, STOP_WITHIN_S)
        new_id = rd._wait(
            lambda: (op := rig.ui.ui.roles.operator) not in (None, old_id) and op,
            "the tab reconnects and operates again",
            30.0,
        )
        page.get_by_text("the operator's connection was lost").first.wait_for(
            timeout=rd.PAGE_TIMEOUT_MS
        )
        rd.wait_responsive(rig, new_id)
        for label in ("Arm", "Release", "E-stop"):
            button = page.get_by_role("button", name=label, exact=True)
            assert button.is_visible() and button.is_enabled(), label
        page.get_by_role("button", name="Arm", exact=True).click()
        rig.watcher.wait(lambda s: s["mode"] == "armed", 10.0)
        page.get_by_role("button", name="E-stop", exact=True).click()
        stopped = rig.watcher.wait(lambda s: s["mode"] == "estop", 10.0)
        assert stopped["estop_by"] == rd.OPERATOR
        page.get_by_text("estop: e-stop by pilot — press Arm to resume").first.wait_for(
            timeout=rd.PAGE_TIMEOUT_MS
        )
    finally:
        page.close()
