"""The UI as a newcomer meets it (issue 19), with real input: Playwright's mouse and keyboard on
the page in Debian's Chromium, not viser messages made up by the test.

- At load the robot is in view: its box, projected with the camera the browser reported, lies
  inside the canvas, and the canvas shows it there (the pixels in the box are not floor).
- At load, in the issue's 1600x1000 window, the page shows the framed view F gives (robot and
  goal from the default side), not viser's default camera that the page reports first.
- A mouse drag on the goal's x arrow moves the goal in `GET /api/state` to where the mouse let
  go (no goal chasing the cursor), and only on release.
- W drives (the drive target in /api/state) and does not move the camera; an arrow key on a
  focused panel slider steps the slider and does not orbit; X stops (zero drive).

Screenshots are saved under test-artifacts/ (ui-load.png, ui-goal-dragged.png).
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_browser import ARTIFACTS, _launch
from view import project, robot_box_corners, screen_box
from webkit import wait_for

from server.api import create_app
from web.scene import GOAL_POLE_M, framing_camera

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1280, "height": 760}
ISSUE_VIEWPORT = {"width": 1600, "height": 1000}


def _open(p, ui, viewport=VIEWPORT, cpu_slowdown: float = 1.0):
    """`cpu_slowdown`: Chromium's CPU throttling while the page loads (a loaded machine)."""
    browser = _launch(p)
    page = browser.new_page(viewport=viewport)
    cdp = page.context.new_cdp_session(page)
    cdp.send("Emulation.setCPUThrottlingRate", {"rate": cpu_slowdown})
    page.goto(ui.url)
    assert wait_for(lambda: ui.ui.client_ids(), 20), "the page never connected"
    page.get_by_text("Operator").first.wait_for(timeout=60_000)
    page.locator("canvas").first.wait_for(timeout=60_000)
    cdp.send("Emulation.setCPUThrottlingRate", {"rate": 1})
    client = ui.server.get_clients()[ui.ui.client_ids()[0]]
    assert wait_for(lambda: _camera_ready(client), 20), "the browser never reported its camera"
    time.sleep(1.5)  # the first frames: geometry arrives over the websocket
    _close_notifications(page)
    return browser, page, client


def _camera_ready(client) -> bool:
    try:
        return client.camera.image_width > 0
    except AssertionError:  # viser: no camera message from this client yet
        return False


def _close_notifications(page) -> None:
    """viser's "software WebGL" notice covers the top-left of the canvas (on a machine without
    a GPU it comes a moment after the page)."""
    close = page.locator(".mantine-Notification-closeButton")
    with contextlib.suppress(Exception):
        close.first.wait_for(timeout=5_000)
    for button in close.all():
        with contextlib.suppress(Exception):  # it closed itself meanwhile
            button.click(timeout=2_000)


def _api_state(sim_loop, presets_dir) -> dict:
    app = create_app(sim_loop, presets_dir=presets_dir)
    with TestClient(app, base_url="http://127.0.0.1") as http:
        response = http.get("/api/state")
    assert response.status_code == 200, response.text
    return response.json()


def _canvas_pixels(page, path) -> np.ndarray:
    from PIL import Image

    page.locator("canvas").first.screenshot(path=str(path))
    return np.asarray(Image.open(path).convert("RGB"), dtype=float)


@pytest.mark.timeout(180)
def test_robot_in_view_at_load(ui, sim_loop):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser, page, client = _open(p, ui)
        try:
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "ui-load.png"))
            pixels = _canvas_pixels(page, ARTIFACTS / "ui-load-canvas.png")
            height, width = pixels.shape[:2]
            assert (client.camera.image_width, client.camera.image_height) == (width, height)
            u0, v0, u1, v1 = screen_box(client.camera, robot_box_corners(ui.ui.kin))
            assert 0 <= u0 < u1 <= width and 0 <= v0 < v1 <= height, (
                f"robot's box {u0:.0f},{v0:.0f}..{u1:.0f},{v1:.0f} px not inside the "
                f"{width}x{height} canvas"
            )
            box = pixels[int(v0) : int(v1), int(u0) : int(u1)]
            # The floor is light grey; the robot's bodies are dark or coloured.
            robot_like = (box.max(axis=2) < 150) | (np.ptp(box, axis=2) > 60)
            assert robot_like.mean() > 0.05, (
                f"only {robot_like.mean():.1%} of the robot's box looks like a robot"
            )
            goal = sim_loop.snapshot().targets["goal"]
            u, v, depth = project(client.camera, [[goal["x"], goal["y"], 0.0]])[0]
            assert depth > 0 and 0 <= u <= width and 0 <= v <= height, (
                f"the goal marker is off screen at {u:.0f},{v:.0f} px"
            )
        finally:
            browser.close()


@pytest.mark.timeout(180)
def test_load_shows_the_frame_robot_view(ui, sim_loop, monkeypatch):
    """As with `wheelie serve` on a loaded machine: the page reports viser's default camera
    before it applies the initial one (it reports 50 ms after its socket opens, and applies
    the replayed scene in its render loop) and the robot moves (it sways while it balances),
    so follow mode shifts whatever the page reported first."""
    from playwright.sync_api import sync_playwright

    kin = ui.ui.kin
    base, t0 = kin.base_ground_xy_m(), time.perf_counter()
    sway = lambda: base + [0.003 * np.sin(6.0 * (time.perf_counter() - t0)), 0.0]  # noqa: E731
    monkeypatch.setattr(kin, "base_ground_xy_m", sway)
    with sync_playwright() as p:
        browser, page, client = _open(p, ui, ISSUE_VIEWPORT, cpu_slowdown=8.0)
        try:
            panel = ui.ui.panels[client.client_id]
            # the page has reported the framed pose: what it shows, not only what was sent
            assert wait_for(lambda: panel._framed is None, 30), "the page never showed it"
            com, goal = ui.ui.kin.com_world_m(), sim_loop.snapshot().targets["goal"]
            look_at, eye = framing_camera(com, None, (goal["x"], goal["y"]))
            camera = client.camera
            # 10 cm: the balancing robot has moved a little since the framing (a few cm); the
            # bug's view aims metres away (viser's default look_at, the origin)
            np.testing.assert_allclose(camera.look_at, look_at, atol=0.1)
            np.testing.assert_allclose(camera.position, eye, atol=0.1)

            ARTIFACTS.mkdir(exist_ok=True)
            pixels = _canvas_pixels(page, ARTIFACTS / "ui-load-1600.png")
            height, width = pixels.shape[:2]
            u0, v0, u1, v1 = screen_box(camera, robot_box_corners(ui.ui.kin))
            assert 0 <= u0 < u1 <= width and 0 <= v0 < v1 <= height, (u0, v0, u1, v1)
            assert v1 - v0 > 0.2 * height, f"the robot is small: {v1 - v0:.0f} px high"
            box = pixels[int(v0) : int(v1), int(u0) : int(u1)]
            assert ((box.max(axis=2) < 150) | (np.ptp(box, axis=2) > 60)).mean() > 0.05
            u, v, depth = project(camera, [[goal["x"], goal["y"], GOAL_POLE_M]])[0]
            assert depth > 0 and 0 <= u <= width and 0 <= v <= height, (u, v)

            framed = camera.position.copy(), camera.look_at.copy()
            reframes = []
            frame_robot = panel.frame_robot
            panel.frame_robot = lambda **kw: (reframes.append(kw), frame_robot(**kw))
            page.keyboard.press("f")
            assert wait_for(lambda: reframes, 10), "F did not frame"
            time.sleep(0.5)
            np.testing.assert_allclose(client.camera.position, framed[0], atol=0.02)
            np.testing.assert_allclose(client.camera.look_at, framed[1], atol=0.02)
        finally:
            browser.close()


@pytest.mark.timeout(180)
def test_mouse_drag_on_goal_gizmo_moves_the_goal(ui, sim_loop, tmp_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser, page, client = _open(p, ui)
        try:
            goal = sim_loop.snapshot().targets["goal"]
            x0, y0 = float(goal["x"]), float(goal["y"])
            (u, v, _), (ux, vx, _) = project(client.camera, [[x0, y0, 0.0], [x0 + 0.5, y0, 0.0]])
            axis = np.array([ux - u, vx - v])
            px_per_m = float(np.linalg.norm(axis)) / 0.5
            axis /= np.linalg.norm(axis)
            grab = np.array([u, v]) + 0.75 * ui.ui.gizmos.goal_px * axis  # on the x arrow
            drag_px = 140.0
            page.mouse.move(*grab)
            page.mouse.down()
            for k in range(1, 15):  # a hand's drag: many small moves
                page.mouse.move(*(grab + axis * drag_px * k / 14))
                time.sleep(0.03)
            time.sleep(0.5)
            assert sim_loop.snapshot().targets["goal"]["x"] == x0, "goal sent before the release"
            page.mouse.up()
            expected_x = x0 + drag_px / px_per_m  # the arrow is foreshortened alike
            assert wait_for(lambda: sim_loop.snapshot().targets["goal"]["x"] != x0, 10), (
                "the drag did not move the goal"
            )
            state = _api_state(sim_loop, tmp_path)
            moved_x = state["targets"]["goal"]["x"]
            assert moved_x == pytest.approx(expected_x, rel=0.25), (
                f"goal x {moved_x:.2f} m, the mouse let go at ≈{expected_x:.2f} m"
            )
            assert state["targets"]["goal"]["y"] == pytest.approx(y0, abs=1e-9)
            time.sleep(0.6)  # past the release hold: the gizmo shows the loop's goal
            np.testing.assert_allclose(ui.ui.gizmos.goal.position[0], moved_x, atol=1e-6)
            page.screenshot(path=str(ARTIFACTS / "ui-goal-dragged.png"))
            assert state["rejected_commands"] == 0, state["last_rejection"]
        finally:
            browser.close()


@pytest.mark.timeout(180)
def test_keys_drive_without_moving_the_camera(ui, sim_loop, tmp_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser, page, client = _open(p, ui)
        try:
            before = client.camera.position.copy(), client.camera.look_at.copy()
            page.keyboard.down("w")  # held: viser's camera would fly forward at 2 m/s
            time.sleep(0.6)
            page.keyboard.up("w")
            assert wait_for(lambda: (sim_loop.snapshot().targets["drive"] or {}).get("v"), 10), (
                "W did not drive"
            )
            drive = _api_state(sim_loop, tmp_path)["targets"]["drive"]
            assert drive["v"] == pytest.approx(0.1) and drive["omega"] == 0.0, drive
            time.sleep(0.5)  # a camera move would have been reported by now
            np.testing.assert_allclose(client.camera.position, before[0], atol=1e-3)
            np.testing.assert_allclose(client.camera.look_at, before[1], atol=1e-3)

            # An arrow key on a focused slider steps it, the view stays.
            speed = sim_loop.snapshot().speed
            thumb = page.locator("[role=slider]").first  # Run ▸ Speed ×
            thumb.focus()
            for _ in range(5):  # each press would orbit the view a little
                page.keyboard.press("ArrowRight")
                time.sleep(0.1)
            assert wait_for(lambda: sim_loop.snapshot().speed > speed, 10), (
                "slider did not step: "
                + str(thumb.get_attribute("aria-valuenow"))
                + page.evaluate("document.activeElement.outerHTML.slice(0, 200)")
            )
            time.sleep(0.5)
            np.testing.assert_allclose(client.camera.position, before[0], atol=1e-3)

            page.evaluate("document.activeElement && document.activeElement.blur()")
            page.keyboard.press("x")
            assert wait_for(
                lambda: not (sim_loop.snapshot().targets["drive"] or {}).get("v"), 10
            ), sim_loop.snapshot().targets["drive"]
            np.testing.assert_allclose(client.camera.position, before[0], atol=1e-3)
        finally:
            browser.close()


@pytest.mark.timeout(180)
def test_ctrl_drag_on_a_body_pushes_it(ui, sim_loop, tmp_path):
    """MuJoCo simulate's perturbation: Ctrl+drag on a body pulls it with a spring, through
    the API's Push (the pushes acting show in /api/state), drawn as an arrow."""
    from playwright.sync_api import sync_playwright

    from server import commands as cmds

    with sync_playwright() as p:
        browser, page, client = _open(p, ui)
        try:
            kin = ui.ui.kin
            base = kin.body_id(ui.ui.robot.frames["base_body"])
            (u, v, _), (ux, _, _) = project(
                client.camera, [kin.data.xipos[base], kin.data.xipos[base] + [0.3, 0.0, 0.0]]
            )
            assert ux > u, "the test drags right on screen to pull along +x"
            sim_loop.submit(cmds.Resume())
            page.keyboard.down("Control")
            page.mouse.move(u, v)
            page.mouse.down()
            for k in range(1, 11):
                page.mouse.move(u + 12.0 * k, v)
                time.sleep(0.02)

            def pulling():
                pushes = sim_loop.snapshot().pushes_world_n
                return pushes and pushes[-1]

            push = wait_for(pulling, 10)
            app = create_app(sim_loop, presets_dir=tmp_path)
            with TestClient(app, base_url="http://127.0.0.1") as http:
                # each push lasts one refresh: poll, a loaded machine leaves gaps between them
                in_state = wait_for(lambda: http.get("/api/state").json()["pushes_world_n"], 10)
            page.screenshot(path=str(ARTIFACTS / "ui-perturb.png"))
            page.mouse.up()
            page.keyboard.up("Control")
            assert push, "no push while Ctrl+dragging a body"
            body, force = push
            assert body in ui.ui.perturb.body_names, body
            assert force[0] > 5.0, f"pulled right on screen, force {force} N"
            assert in_state, "the pushes acting are not in /api/state"
            assert wait_for(lambda: not sim_loop.snapshot().pushes_world_n, 10), (
                "the push went on after the mouse let go"
            )
        finally:
            sim_loop.submit(cmds.Pause())
            browser.close()
