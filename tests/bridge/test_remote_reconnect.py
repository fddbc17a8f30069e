"""`wheelie serve --remote` reconnecting both ways, in real Chromium: the app as its own
subprocess started before any bridge exists, then a bridge (the stand-in controller), killed and
started again under the connected page.

- serve starts without the bridge (no zenoh traceback): the API says `session_open` false, Arm
  is refused (503), the page says the bridge is not connected and keeps its E-stop;
- the bridge appears: the app connects on its own and the page shows its boot; Arm (a real
  click) arms it;
- the bridge is killed: the page says so, E-stop still there; the bridge comes back: the page
  shows the new boot and "re-arm", Arm / Release / E-stop present and enabled, and Arm and
  E-stop work."""

from __future__ import annotations

import signal
import time

import bridge_harness as h
import httpx
import pytest
from test_remote_app import poll, start_app

from bench import remote_deadman as rd

pytestmark = pytest.mark.browser

ROBOT_ID = "wip-reconnect"
CONTROLS = ("Arm", "Release", "E-stop")


@pytest.fixture
def ports():
    return {"zenoh": h.free_port(), "api": h.free_port(), "ui": h.free_port()}


def start_bridge(port: int):
    proc = h.start_bridge(port, ROBOT_ID, extra=rd.BRIDGE_ARGS)
    h.wait_line(proc, "wheelie bridge:", timeout_s=60.0)
    return proc


def wait_text(page, text: str) -> None:
    page.get_by_text(text).first.wait_for(timeout=rd.PAGE_TIMEOUT_MS)


def check_controls(page) -> None:
    for label in CONTROLS:
        button = page.get_by_role("button", name=label, exact=True)
        assert button.is_visible() and button.is_enabled(), label


def arm_from_page(page, watcher: h.Watcher, tries: int = 3) -> None:
    """Arm with a real click. A page that has just loaded its scene on software GL can be too
    busy to answer its pings for 300 ms (the deadman then drops the arm, or stops the robot
    again): try again, as an operator would."""
    from playwright.sync_api import Error as PlaywrightError

    for _ in range(tries):
        try:
            page.get_by_role("button", name="Arm", exact=True).click(timeout=rd.CLICK_TIMEOUT_MS)
            watcher.wait(lambda s: s["mode"] == "armed", 5.0)
            return
        except (AssertionError, PlaywrightError):
            time.sleep(1.0)
    raise AssertionError(f"never armed: {watcher.status.get('stop_reason')}")


@pytest.mark.timeout(180)
def test_serve_starts_before_the_bridge_and_follows_its_restart(ports, tmp_path):
    from playwright.sync_api import sync_playwright

    endpoint = f"tcp/127.0.0.1:{ports['zenoh']}"
    app = start_app(ports["zenoh"], ROBOT_ID, ports["api"], ports["ui"], str(tmp_path))
    bridge, watcher = None, None
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(rd.CHROMIUM), headless=True, args=rd.CHROMIUM_ARGS
        )
        try:
            h.wait_line(app, "API:", timeout_s=60.0)
            api = httpx.Client(base_url=f"http://127.0.0.1:{ports['api']}", timeout=5.0)
            view = api.get("/api/teleop/status").json()
            assert not view["session_open"] and not view["connected"]
            assert api.post("/api/teleop/arm").status_code == 503
            assert api.post("/api/teleop/estop").status_code == 202  # never refused
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{ports['ui']}")
            wait_text(page, "Bridge not connected")
            wait_text(page, "cannot reach bridge")
            check_controls(page)

            bridge = start_bridge(ports["zenoh"])
            first = poll(api, "/api/teleop/status", lambda s: s["connected"], timeout_s=20.0)
            assert first["session_open"] and first["mode"] == "idle"
            wait_text(page, f"boot {first['boot_id']}")
            watcher = h.Watcher(ROBOT_ID, endpoint)
            arm_from_page(page, watcher)

            bridge.send_signal(signal.SIGKILL)
            bridge.wait()
            wait_text(page, "Bridge not connected")
            check_controls(page)
            bridge = start_bridge(ports["zenoh"])
            back = poll(
                api,
                "/api/teleop/status",
                lambda s: s["connected"] and s["bridge_restarts"] == 1,
                timeout_s=20.0,
            )
            assert back["boot_id"] != first["boot_id"] and back["mode"] == "idle"
            wait_text(page, f"boot {back['boot_id']}")
            wait_text(page, "Bridge restarted: re-arm")
            check_controls(page)
            arm_from_page(page, watcher)
            page.get_by_role("button", name="E-stop", exact=True).click()
            assert watcher.wait(lambda s: s["mode"] == "estop", 10.0)["estop_by"] == "pilot"
        finally:
            browser.close()
            if watcher is not None:
                watcher.close()
            h.stop(app)
            if bridge is not None:
                h.stop(bridge)
