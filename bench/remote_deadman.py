"""Remote deadman: the operator's browser goes away → the bridge `stopping`, p50/p95/max.

    .venv/bin/python -m bench.remote_deadman [--trials 20] [--kill-trials 5]
        [--freeze-trials 5] [--hide-trials 10] [--link-s 20] [--v 0.2]

A bridge subprocess (the wip7 twin with the stand-in controller, tests/bridge/dev_controller.py),
the app's RemoteLoop and its browser UI in this process (what `wheelie serve --remote` builds),
and real Chromium driven by Playwright. Each trial opens the UI in a fresh page, clicks Arm,
presses W twice (0.2 m/s), drives for `--drive-s`, then the fault:

- `close`: the page is closed (its websocket closes; viser's disconnect callback fires);
- `kill`: SIGKILL of a Chromium of its own (process group), connected over CDP;
- `freeze`: SIGSTOP of that Chromium: the socket stays up and nothing answers the pings, so
  only the tab's heartbeat going silent (web/ui.py client_silence_s) can tell;
- `hide`: the page becomes hidden (`document.visibilityState` 'hidden' and a
  `visibilitychange` event, what a browser does when another tab comes to the front: headless
  Chromium never hides a page itself); the page's own heartbeat (web/liveness.py) says so.

`--link-s`: then one tab drives for that long, pressing W / S in turn every 0.5 s, and the
figures of the Remote robot panel are sampled (server/remote.py "Figures"): the app↔bridge
round trip and the key→bridge ack of each key (app→ack, and the tab's websocket ping).

latency = the bridge's `stop_since` − the fault's time (both CLOCK_MONOTONIC on this host).
The app sends the bridge one `stop` when it sees the tab gone (reason `deadman`; no release:
the lease stays), and nothing after it; were the stop lost, the bridge's 200 ms watchdog stops
the robot (server/remote.py, "Deadman").
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from playwright.sync_api import Error as PlaywrightError

from tests.bridge import bridge_harness as h

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [  # as tests/web/test_browser.py: headless, software GL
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
# what Playwright passes the Chromium it launches, so that the pages of both run their timers
# alike (without them Chromium throttles those of a page it deems in the background)
OWN_CHROMIUM_ARGS = [
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
]
ROBOT_ID = "wip-deadman"
OPERATOR = "pilot"
LIVE_TEXT = "your controls are live"  # the operator's role line (web/ui.py set_operator)
KEY_FASTER = "w"  # the teleop hotkey "Drive faster": +0.1 m/s
PAGE_TIMEOUT_MS = 30_000
CLICK_TIMEOUT_MS = 30_000  # a renderer starved on 2 cores (load average 8-10) took 4-10 s
BRIDGE_ARGS = ["--wait", "sleep"]
QUIET_SILENCE_S = 0.15  # a settled tab answers within one ping period and a bit


@dataclass
class Rig:
    """Bridge, RemoteLoop + UI, a status watcher and a Playwright session; `close()` ends all."""

    zenoh_port: int = field(default_factory=h.free_port)
    bridge: Any = None
    watcher: Any = None
    loop: Any = None
    ui: Any = None
    playwright: Any = None
    browser: Any = None
    _owned: list[Any] = field(default_factory=list)  # own Chromium processes (kill / freeze)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start_bridge(self) -> None:
        # `--wait sleep`: the bridge's loop normally spins on a core of the robot's computer;
        # here it would take one of the two cores Chromium and the app share, and the tab's
        # pongs then stall past the deadman's 300 ms now and then (p99 250 ms, max 400 ms
        # spinning vs max 106 ms sleeping over 15 s of driving, measured on the 2-core VM)
        self.bridge = h.start_bridge(self.zenoh_port, ROBOT_ID, extra=BRIDGE_ARGS)
        h.wait_line(self.bridge, "wheelie bridge:", timeout_s=60.0)

    def start(self) -> Rig:
        from playwright.sync_api import sync_playwright

        from robots import load_robot
        from server.remote import RemoteLoop
        from web.ui import start_ui

        self.start_bridge()
        self.watcher = h.Watcher(ROBOT_ID, self.endpoint)
        self.loop = RemoteLoop(
            load_robot("wip7"), ROBOT_ID, connect=[self.endpoint], operator=OPERATOR
        )
        self.loop.start()
        presets = Path(tempfile.mkdtemp(prefix="wheelie-presets-"))
        self.ui = start_ui(self.loop, "127.0.0.1", h.free_port(), presets_dir=presets)
        self.playwright = sync_playwright().start()
        self.browser = self.playwright.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        _wait(lambda: self.loop.connected(), "the app sees the bridge", 30.0)
        return self

    def own_chromium(self) -> tuple[subprocess.Popen, Any]:
        """A Chromium process of our own (its pid is ours to signal), driven over CDP."""
        profile = tempfile.mkdtemp(prefix="wheelie-chromium-")
        proc = subprocess.Popen(
            [
                str(CHROMIUM),
                "--headless",
                "--remote-debugging-port=0",
                f"--user-data-dir={profile}",
                *CHROMIUM_ARGS,
                *OWN_CHROMIUM_ARGS,
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its own process group: the fault hits every process
        )
        self._owned.append(proc)
        ws_url = _devtools_url(proc)
        browser = self.playwright.chromium.connect_over_cdp(ws_url)
        return proc, browser

    def close(self) -> None:
        for proc in self._owned:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for closer in (
            lambda: self.browser.close(),
            lambda: self.playwright.stop(),
            lambda: self.ui.stop(),
            lambda: self.loop.stop(),
            lambda: self.watcher.close(),
            lambda: h.stop(self.bridge),
        ):
            with contextlib.suppress(Exception):
                closer()


def _devtools_url(proc: subprocess.Popen, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        found = re.search(r"DevTools listening on (ws://\S+)", line)
        if found:
            return found.group(1)
        if not line and proc.poll() is not None:
            break
    raise RuntimeError(f"Chromium printed no DevTools address (rc={proc.poll()})")


def _wait(pred, what: str, timeout_s: float = 15.0, period_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(period_s)
    raise TimeoutError(f"never: {what}")


def open_operator_page(rig: Rig, context: Any) -> Any:
    """A fresh tab on the UI that holds the operator role (the previous tab has gone), once
    it answers its pings promptly (`wait_responsive`)."""
    page = context.new_page()
    page.goto(rig.ui.url)
    page.get_by_text(LIVE_TEXT).first.wait_for(timeout=PAGE_TIMEOUT_MS)
    wait_responsive(rig, rig.ui.ui.roles.operator)
    return page


def wait_responsive(rig: Rig, client_id: int, quiet_s: float = 2.0, timeout_s: float = 60.0):
    """Until the tab's silence (web/ui.py client_silence_s) has stayed under QUIET_SILENCE_S
    for quiet_s: a page that has just loaded its scene on software GL keeps this 2-core
    machine busy for seconds, and its pongs lag past the deadman's 300 ms meanwhile."""
    deadline = time.monotonic() + timeout_s
    quiet_since = time.monotonic()
    while time.monotonic() < deadline:
        silence = rig.ui.ui.client_silence_s(client_id)
        now = time.monotonic()
        if silence is None or silence > QUIET_SILENCE_S:
            quiet_since = now
        elif now - quiet_since >= quiet_s:
            return
        time.sleep(0.02)
    raise TimeoutError(f"tab {client_id} never answered its pings steadily")


def arm_from_page(rig: Rig, page: Any, tries: int = 3) -> None:
    """Click Arm until the bridge is armed: on this loaded 2-core machine a click can stall in
    a busy renderer, or the tab lag past 300 ms right then (the deadman drops the arm)."""
    for _ in range(tries):
        try:
            page.get_by_role("button", name="Arm", exact=True).click(timeout=CLICK_TIMEOUT_MS)
            rig.watcher.wait(lambda s: s["mode"] == "armed" and s["operator"] == OPERATOR, 5.0)
            return
        except (AssertionError, PlaywrightError):
            time.sleep(1.0)
    raise TimeoutError(f"never armed: {rig.watcher.status.get('stop_reason')!r}")


def arm_and_drive(rig: Rig, page: Any, v_mps: float, drive_s: float) -> dict[str, Any]:
    """Arm with the page's button, drive with the W key, hold for drive_s; the armed status."""
    arm_from_page(rig, page)
    presses = round(v_mps / 0.1)
    for _ in range(presses):
        page.keyboard.press(KEY_FASTER)
    _wait(lambda: abs(rig.loop.teleop_status()["drive"]["v"] - v_mps) < 1e-9, "drive set", 10.0)
    time.sleep(drive_s)
    armed = rig.watcher.wait(lambda s: True)
    if armed["mode"] != "armed":
        lapse = rig.loop.teleop_status()["deadman"]["lapse"]  # which liveness signal lagged
        raise RuntimeError(
            f"the robot stopped while the tab was alive: {armed['stop_reason']} "
            f"({(lapse or {}).get('why', 'no deadman lapse: the app or the link stalled')})"
        )
    return armed


def measure_stop(rig: Rig, fault_s: float, timeout_s: float = 10.0) -> dict[str, Any]:
    """The bridge's first halted status after the fault: latency, reason, lease."""
    halted = rig.watcher.wait(lambda s: s["mode"] in ("stopping", "stopped"), timeout_s)
    if halted["stop_since"] < fault_s:  # a stop of its own just before: no trial
        lapse = rig.loop.teleop_status()["deadman"]["lapse"]
        raise RuntimeError(
            f"the robot stopped {(fault_s - halted['stop_since']) * 1e3:.0f} ms before the "
            f"fault: {halted['stop_reason']} ({(lapse or {}).get('why', 'no deadman lapse')})"
        )
    last_rx = halted.get("last_cmd_rx")
    lapse = rig.loop.teleop_status()["deadman"]["lapse"]
    return {
        "latency_s": halted["stop_since"] - fault_s,
        # where the time went: the fault → the bridge's last command from the app (one clock)
        "last_feed_s": None if last_rx is None else last_rx - fault_s,
        "reason": halted["stop_reason"],
        "operator": halted["operator"],  # the lease stays ours: the app sent no release
        "lapse": lapse,
    }


def trial_close(rig: Rig, v_mps: float = 0.2, drive_s: float = 1.0) -> dict[str, Any]:
    page = open_operator_page(rig, rig.browser)
    try:
        arm_and_drive(rig, page, v_mps, drive_s)
    except BaseException:
        page.close()  # a failed set-up must not keep the operator role from the next tab
        raise
    fault_s = time.monotonic()
    page.close()
    return {"fault": "close", **measure_stop(rig, fault_s)}


def trial_own_browser(
    rig: Rig, fault: str, v_mps: float = 0.2, drive_s: float = 1.0
) -> dict[str, Any]:
    """`kill` (SIGKILL) or `freeze` (SIGSTOP, then killed) a Chromium of our own."""
    proc, browser = rig.own_chromium()
    try:
        page = open_operator_page(rig, browser.contexts[0])
        arm_and_drive(rig, page, v_mps, drive_s)
        fault_s = time.monotonic()
        os.killpg(proc.pid, signal.SIGKILL if fault == "kill" else signal.SIGSTOP)
        return {"fault": fault, **measure_stop(rig, fault_s)}
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        rig._owned.remove(proc)
        with contextlib.suppress(Exception):
            browser.close()


VISIBILITY_JS = """(state) => {
  for (const [name, value] of [["visibilityState", state], ["hidden", state !== "visible"]]) {
    Object.defineProperty(document, name, { configurable: true, get: () => value });
  }
  const at = Date.now();
  document.dispatchEvent(new Event("visibilitychange"));
  return at;
}"""


def set_visibility(page: Any, state: str) -> float:
    """What the browser does when the tab goes behind another one (or comes back); the time
    the page dispatched the event, on this host's CLOCK_MONOTONIC [s] (the page's wall clock
    read back through this process's: one host, one clock)."""
    page_wall_s = page.evaluate(VISIBILITY_JS, state) / 1e3
    return time.monotonic() - (time.time() - page_wall_s)


def trial_hide(rig: Rig, v_mps: float = 0.2, drive_s: float = 1.0) -> dict[str, Any]:
    """latency: from the page's `visibilitychange` (a starved renderer runs the evaluate late:
    `call_latency_s` counts from the call instead)."""
    page = open_operator_page(rig, rig.browser)
    try:
        arm_and_drive(rig, page, v_mps, drive_s)
        call_s = time.monotonic()
        event_s = set_visibility(page, "hidden")
        result = measure_stop(rig, event_s)
        return {"fault": "hide", **result, "call_latency_s": result["latency_s"] + event_s - call_s}
    finally:
        page.close()


def measure_link(rig: Rig, duration_s: float, key_period_s: float = 0.5) -> dict[str, Any]:
    """One tab drives for duration_s, W / S in turn; each key's ack and the round trips."""
    page = open_operator_page(rig, rig.browser)
    acks, rtts, seen = [], [], set()
    try:
        arm_from_page(rig, page)
        deadline = time.monotonic() + duration_s
        for i in range(int(duration_s / key_period_s)):
            page.keyboard.press(KEY_FASTER if i % 2 == 0 else "s")
            time.sleep(key_period_s)
            link = rig.loop.teleop_status()["link"]
            last = link["last_command"]
            if last is not None and last["seq"] not in seen and last["kind"] == "drive":
                seen.add(last["seq"])
                acks.append(last)
            if link["rtt_ms"] is not None:
                rtts.append(link["rtt_ms"])
            if time.monotonic() > deadline:
                break
    finally:
        page.close()
    return {"acks": acks, "rtts_ms": rtts}


def link_summary(link: dict[str, Any]) -> str:
    def stats(values: list[float]) -> str:
        if not values:
            return "none"
        a = np.array(values)
        return (
            f"p50 {np.percentile(a, 50):.0f} / p95 {np.percentile(a, 95):.0f} / max {a.max():.0f}"
            f" ms (n={len(a)})"
        )

    acks = link["acks"]
    return "\n".join(
        [
            f"round trip app↔bridge (sampled every key): {stats(link['rtts_ms'])}",
            f"key→bridge ack (app→ack + ½ tab ping): {stats([a['key_to_ack_ms'] for a in acks])}",
            f"  app→ack: {stats([a['app_to_ack_ms'] for a in acks])}",
            "  tab ping: "
            + stats([a["link_rtt_ms"] for a in acks if a["link_rtt_ms"] is not None]),
        ]
    )


def summary(results: list[dict[str, Any]]) -> str:
    lines = []
    for fault in ("close", "kill", "freeze", "hide"):
        rows = [r for r in results if r["fault"] == fault]
        if not rows:
            continue
        ms = np.array([r["latency_s"] for r in rows]) * 1e3
        reasons = sorted({r["reason"] for r in rows})
        kept = sum(r["operator"] == OPERATOR for r in rows)
        lines.append(
            f"{fault}: {len(rows)} trials, fault→stopping p50 {np.percentile(ms, 50):.0f} / "
            f"p95 {np.percentile(ms, 95):.0f} / max {ms.max():.0f} ms, min {ms.min():.0f} ms; "
            f"reasons {reasons}; lease kept {kept}/{len(rows)}"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20, help="tab-close trials")
    parser.add_argument("--kill-trials", type=int, default=5)
    parser.add_argument("--freeze-trials", type=int, default=5)
    parser.add_argument("--hide-trials", type=int, default=10)
    parser.add_argument("--link-s", type=float, default=20.0, help="0: no link figures")
    parser.add_argument("--v", type=float, default=0.2, help="drive speed [m/s]")
    parser.add_argument("--drive-s", type=float, default=1.0)
    args = parser.parse_args()
    rig = Rig().start()
    results: list[dict[str, Any]] = []
    failed: list[str] = []
    link = None
    try:
        plan = ["close"] * args.trials + ["kill"] * args.kill_trials
        plan += ["freeze"] * args.freeze_trials + ["hide"] * args.hide_trials
        for i, fault in enumerate(plan):
            try:
                if fault == "close":
                    result = trial_close(rig, args.v, args.drive_s)
                elif fault == "hide":
                    result = trial_hide(rig, args.v, args.drive_s)
                else:
                    result = trial_own_browser(rig, fault, args.v, args.drive_s)
            except (TimeoutError, PlaywrightError, RuntimeError) as exc:
                # the set-up failed (the page never armed or drove): no fault was injected
                failed.append(f"{fault}: {str(exc).splitlines()[0]}")
                print(f"{i + 1:3d} {fault:6s} set-up failed: {failed[-1]}", flush=True)
                continue
            results.append(result)
            feed = result["last_feed_s"]
            print(
                f"{i + 1:3d} {fault:6s} {result['latency_s'] * 1e3:7.1f} ms  {result['reason']}"
                f"  (last feed at {'-' if feed is None else f'{feed * 1e3:.0f}'} ms)",
                flush=True,
            )
        link = measure_link(rig, args.link_s) if args.link_s > 0 else None
    finally:
        rig.close()
    print(summary(results))
    if link is not None:
        print(link_summary(link))
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    print(f"load average (1/5/15 min) at the end: {load}")
    print(f"set-up failures (no fault injected): {len(failed)}", *failed, sep="\n  ")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
