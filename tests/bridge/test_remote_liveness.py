"""The remote UI's page script (web/liveness.py) in real Chromium, against a real bridge:

- a hidden tab is not a live operator: armed and driving with the W key, the page becomes
  hidden (`document.visibilityState` and `visibilitychange`, as when another tab comes to the
  front: headless Chromium never hides a page itself) and the bridge is `stopping` within
  0.5 s by its own watchdog, the panel saying why; visible again, Arm works from that tab;
- the Remote robot panel shows the round trip app↔bridge and the key→bridge ack of the
  operator's last key (server/remote.py "Figures");
- a tab whose `serve` is SIGKILLed under it shows the "connection to the app lost" banner
  (the bridge stops on its watchdog meanwhile), and the banner goes once serve is back;
  `/api/state` carries the same link figures.
Latencies print with `-s`; bench/remote_deadman.py --hide-trials measures them."""

from __future__ import annotations

import signal

import bridge_harness as h
import httpx
import pytest
from test_remote_app import poll, start_app
from test_remote_deadman import STOP_WITHIN_S, check_deadman_stop
from test_remote_reconnect import arm_from_page

from bench import remote_deadman as rd
from web.liveness import LINK_LOST_ID, LINK_LOST_TITLE

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def rig():
    rig = rd.Rig().start()
    try:
        yield rig
    finally:
        rig.close()


@pytest.mark.timeout(180)
def test_a_hidden_tab_stops_the_robot_and_a_visible_one_arms_again(rig):
    results = []
    for _ in range(2):
        page = rd.open_operator_page(rig, rig.browser)
        try:
            rd.arm_and_drive(rig, page, 0.2, 0.5)
            # from the page's event: a renderer starved on this 2-core host runs it late
            hidden_s = rd.set_visibility(page, "hidden")
            result = {"fault": "hide", **rd.measure_stop(rig, hidden_s)}
            results.append(result)
            check_deadman_stop(result, STOP_WITHIN_S)
            assert result["lapse"]["why"] == "tab was hidden", result
            page.get_by_text("the operator's connection was lost (tab was hidden)").first.wait_for(
                timeout=rd.PAGE_TIMEOUT_MS
            )
            # while hidden, the tab cannot arm; visible again, it can
            assert rig.loop.arm(source=f"ui:{rig.ui.ui.roles.operator}") is not None
            rd.set_visibility(page, "visible")
            rd.wait_responsive(rig, rig.ui.ui.roles.operator)
            rd.arm_from_page(rig, page)
        finally:
            page.close()
    print("\n" + rd.summary(results))


@pytest.mark.timeout(180)
def test_the_panel_shows_the_round_trip_and_the_keys_ack(rig):
    page = rd.open_operator_page(rig, rig.browser)
    try:
        rd.arm_from_page(rig, page)
        page.keyboard.press(rd.KEY_FASTER)
        last = rd._wait(
            lambda: (
                (c := rig.loop.teleop_status()["link"]["last_command"]) is not None
                and c["kind"] == "drive"
                and c
            ),
            "the key's drive is acknowledged",
            20.0,
        )
        assert last["source"].startswith("ui:")
        assert 0.0 < last["app_to_ack_ms"] <= last["key_to_ack_ms"] < 10_000.0
        page.get_by_text("round trip app↔bridge").first.wait_for(timeout=rd.PAGE_TIMEOUT_MS)
        page.get_by_text("key→bridge ack").first.wait_for(timeout=rd.PAGE_TIMEOUT_MS)
        link = rig.loop.snapshot().diagnostics["remote"]["link"]  # what /api/state serves
        assert link["rtt_samples"] > 0 and 0.0 < link["rtt_p50_ms"] < 1000.0
        print(f"\nround trip {link['rtt_p50_ms']:.0f} ms (median), key→ack {last}")
    finally:
        page.close()


def banner(page) -> dict:
    return page.evaluate(
        """(id) => { const b = document.getElementById(id);
        return b ? {display: b.style.display, text: b.textContent} : null; }""",
        LINK_LOST_ID,
    )


@pytest.mark.timeout(240)
def test_a_tab_whose_serve_died_says_so(rig, tmp_path):
    """serve as its own process (killed for real); the rig's Chromium (one Playwright per
    thread), its bridge and UI unused."""
    robot_id = "wip-banner"
    ports = {"zenoh": h.free_port(), "api": h.free_port(), "ui": h.free_port()}
    bridge = h.start_bridge(ports["zenoh"], robot_id, extra=rd.BRIDGE_ARGS)
    h.wait_line(bridge, "wheelie bridge:", timeout_s=60.0)
    watcher = h.Watcher(robot_id, f"tcp/127.0.0.1:{ports['zenoh']}")
    app = start_app(ports["zenoh"], robot_id, ports["api"], ports["ui"], str(tmp_path))
    page = None
    try:
        h.wait_line(app, "API:", timeout_s=60.0)
        api = httpx.Client(base_url=f"http://127.0.0.1:{ports['api']}", timeout=5.0)
        poll(api, "/api/teleop/status", lambda s: s["connected"], timeout_s=20.0)
        page = rig.browser.new_page()
        page.goto(f"http://127.0.0.1:{ports['ui']}")
        page.get_by_text(rd.LIVE_TEXT).first.wait_for(timeout=rd.PAGE_TIMEOUT_MS)
        arm_from_page(page, watcher)
        page.keyboard.press(rd.KEY_FASTER)
        state = poll(
            api,
            "/api/state",
            lambda s: (s["diagnostics"]["remote"]["link"]["rtt_samples"] or 0) > 0,
        )
        assert state["diagnostics"]["remote"]["link"]["rtt_p50_ms"] > 0.0
        assert banner(page)["display"] == "none"

        app.send_signal(signal.SIGKILL)
        app.wait()
        halted = watcher.wait(lambda s: s["mode"] in ("stopping", "stopped"), 10.0)
        assert halted["stop_reason"] in ("watchdog", "lease_lost"), halted
        page.get_by_text(LINK_LOST_TITLE).first.wait_for(timeout=rd.PAGE_TIMEOUT_MS)
        shown = banner(page)
        assert shown["display"] == "block"
        assert "can no longer drive or e-stop the robot" in shown["text"]
        page.screenshot(path=str(tmp_path / "link-lost.png"))

        app = start_app(ports["zenoh"], robot_id, ports["api"], ports["ui"], str(tmp_path))
        h.wait_line(app, "API:", timeout_s=60.0)
        rd._wait(lambda: banner(page)["display"] == "none", "the banner goes", 60.0)
    finally:
        if page is not None:
            page.close()
        watcher.close()
        h.stop(app)
        h.stop(bridge)
