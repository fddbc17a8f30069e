"""The UI's screenshot in docs/: the real controller on a scenario, the browser UI in Debian's
Chromium (headless, the browser tests' flags), a few seconds after Play.

    .venv/bin/python tools/ui_screenshot.py --robot krang --scenario cup-tray --out docs/ui.png

`--after-s`: sim seconds to run before the shot (the plan and the MPC prediction drawn, the
robot on its way); `--plots`: open the Live plots folder first (a second shot, *-plots.png).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


def _close_notices(page) -> None:
    """viser's "software WebGL rendering" notice (no GPU here) covers the view's corner: closed,
    and hidden if its exit animation has not finished within a few seconds."""
    close = page.locator(".mantine-Notification-closeButton")
    for button in close.all():
        with contextlib.suppress(Exception):
            button.click(timeout=2_000)
    if not _wait(lambda: close.count() == 0, 5.0):
        page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
    time.sleep(0.3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="krang")
    parser.add_argument("--scenario", default="cup-tray")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "ui.png")
    parser.add_argument("--after-s", type=float, default=2.0)
    parser.add_argument("--plots", action="store_true")
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    from robots import load_robot
    from server import commands as cmds
    from server.loop import SimLoop, make_controller
    from web.ui import start_ui

    loop = SimLoop(load_robot(args.robot), make_controller, scenario=args.scenario)
    loop.submit(cmds.Pause())
    loop.start()
    ui = start_ui(loop, host="127.0.0.1", port=0, presets_dir=Path(tempfile.mkdtemp()))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
            )
            page = browser.new_page(viewport={"width": 1280, "height": 760})
            page.goto(ui.url)
            page.get_by_text("Operator").first.wait_for(timeout=30_000)
            page.locator("canvas").first.wait_for(timeout=30_000)
            loop.submit(cmds.Resume())
            _wait(lambda: loop.snapshot().t_s >= args.after_s, 120.0)
            loop.submit(cmds.Pause())
            time.sleep(1.5)  # the last poses reach the page
            _close_notices(page)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            print(f"wrote {args.out} at t = {loop.snapshot().t_s:.2f} s")
            if args.plots:
                for folder in ("Diagnostics", "Tasks", "Run"):
                    page.get_by_text(folder, exact=True).first.click()
                page.get_by_text("Live plots (10 s)").click()
                time.sleep(2.0)
                page.locator(".uplot").last.scroll_into_view_if_needed()
                time.sleep(0.5)
                _close_notices(page)
                plots = args.out.with_name(args.out.stem + "-plots.png")
                page.screenshot(path=str(plots))
                print(f"wrote {plots}")
            browser.close()
    finally:
        ui.stop()
        loop.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
