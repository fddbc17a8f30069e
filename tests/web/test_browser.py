"""The UI in a real browser: Debian's Chromium driven by Playwright, headless.

Checks (issue 5): the page loads and the WebGL canvas renders (screenshot saved as
test-artifacts/ui.png, not blank by pixel variance), moving a task weight slider changes the
loop's task parameters, pause stops sim time, and a gizmo update sent the way the browser sends
it (viser's TransformControlsUpdateMessage) moves the goal once its sender holds the operator
role — handed over from the browser's "Release control" button.

Chromium missing is a failure with the fix in the message, never a skip.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from webkit import WireClient, wait_for

from server import commands as cmds

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _launch(playwright):
    if not CHROMIUM.is_file():
        pytest.fail(
            f"Chromium not found at {CHROMIUM}: install it (`sudo apt-get install chromium`; "
            "`make test` does this where it can). The browser test is never skipped."
        )
    return playwright.chromium.launch(
        executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
    )


def _canvas_variance(png_path: Path) -> float:
    from PIL import Image

    pixels = np.asarray(Image.open(png_path).convert("L"), dtype=float)
    return float(pixels.var())


@pytest.mark.timeout(120)
def test_ui_in_chromium(ui, sim_loop):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 760})
            page.goto(ui.url)
            assert wait_for(lambda: ui.ui.client_ids(), 20), "the page never connected"
            browser_id = ui.ui.client_ids()[0]
            assert ui.ui.roles.operator == browser_id, "the first browser should operate"
            page.get_by_text("Operator").first.wait_for(timeout=60_000)

            _check_canvas_renders(page)
            _check_slider_sets_task_weight(page, sim_loop)
            _check_pause_stops_time(page, sim_loop)
            _check_gizmo_moves_goal(page, ui, sim_loop)
        finally:
            browser.close()


def _check_canvas_renders(page) -> None:
    canvas = page.locator("canvas").first
    canvas.wait_for(timeout=60_000)  # a loaded 2-core machine with software GL is slow
    time.sleep(1.5)  # the first frames: geometry arrives over the websocket
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "ui.png"
    page.screenshot(path=str(shot))
    canvas_shot = ARTIFACTS / "ui-canvas.png"
    canvas.screenshot(path=str(canvas_shot))
    variance = _canvas_variance(canvas_shot)
    assert variance > 50.0, f"canvas looks blank: grey-level variance {variance:.1f} ({shot})"


def _check_slider_sets_task_weight(page, sim_loop) -> None:
    before = sim_loop.snapshot().task_params["balance"]["weight"]
    page.get_by_text("balance", exact=True).click()
    # Sliders in panel order: Speed ×, then balance's weight, kp, kv on a log10 scale.
    thumb = page.locator("[role=slider]").nth(1)
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(np.log10(before))
    thumb.focus()
    for _ in range(5):
        page.keyboard.press("ArrowRight")
    assert wait_for(
        lambda: sim_loop.snapshot().task_params["balance"]["weight"] > before + 1e-9, 10
    ), f"balance weight stayed {before}"


def _check_pause_stops_time(page, sim_loop) -> None:
    page.get_by_role("button", name="Play").click()
    assert wait_for(lambda: sim_loop.snapshot().t_s > 0.2, 10), "Play did not start sim time"
    page.get_by_role("button", name="Pause").click()
    assert wait_for(lambda: sim_loop.snapshot().paused, 10), "Pause was not applied"
    t_paused = sim_loop.snapshot().t_s
    time.sleep(0.4)
    assert sim_loop.snapshot().t_s == t_paused, "sim time advanced while paused"


def _check_gizmo_moves_goal(page, ui, sim_loop) -> None:
    goal_x = sim_loop.snapshot().targets["goal"]["x"]
    wire = WireClient(ui.url)
    try:
        assert wait_for(lambda: len(ui.ui.client_ids()) == 2, 10)
        wire_id = max(ui.ui.client_ids())
        # An observer's gizmo drag changes nothing.
        wire.drag_gizmo("/gizmo/goal", (goal_x - 2.0, 0.0, 0.0))
        time.sleep(0.4)
        assert sim_loop.snapshot().targets["goal"]["x"] == goal_x
        # The observer asks for control (its button, pressed over the wire), the browser's
        # operator releases it in the page: the role moves.
        wire.set_gui_value(ui.ui.panels[wire_id].role_button._impl.uuid, True)
        assert wait_for(lambda: ui.ui.roles.requests() == [wire_id], 5)
        page.get_by_role("button", name="Release control").click()
        assert wait_for(lambda: ui.ui.roles.operator == wire_id, 10)
        page.get_by_text("Observer").first.wait_for(timeout=10_000)
        wire.drag_gizmo("/gizmo/goal", (2.5, 0.0, 0.0))
        assert wait_for(lambda: sim_loop.snapshot().targets["goal"]["x"] == 2.5, 10), (
            f"goal is {sim_loop.snapshot().targets['goal']}"
        )
    finally:
        wire.close()
    assert sim_loop.snapshot().rejected_commands == 0, sim_loop.snapshot().last_rejection
    sim_loop.submit(cmds.Resume())
    t0 = sim_loop.snapshot().t_s
    assert wait_for(lambda: sim_loop.snapshot().t_s > t0 + 0.05, 10)
