"""The remote UI's page heartbeat: a tab is a live operator only while its page is *visible*,
and a tab that lost the app says so on screen.

Why: the websocket's pong (web/ui.py `client_silence_s`) is answered by the browser's network
stack whether or not anybody looks at the page, so a hidden tab (another tab in front, the
window minimised, the screen locked) kept the robot driving. A page can know it is hidden
(`document.visibilityState`) only in its own script, so the UI's page gets one
(`page_script()`, put into viser's index page by web/guard.py):

- **Heartbeat.** The page starts a web worker that opens a second websocket on the UI's own
  port (`LIVENESS_PATH`; the guard routes it to `PageBeats.handler`, after the same Host /
  Origin / token checks as viser's socket) and sends the text frame `visible` every
  `BEAT_PERIOD_S` while the page last told it it is visible, `hidden` otherwise. The page's
  main thread tells the worker on `visibilitychange` (the worker then sends `hidden` at once,
  so a hidden tab stops within one heartbeat period instead of one silence allowance), and
  repeats it every `MAIN_TICK_S`. In a worker, not on the main thread: with
  software GL on 2 cores the page's own 50 ms timers fired with gaps of 0.3-1.4 s (10 s
  while it loaded its scene), which would stop a working tab again and again. The deadman
  does not depend on `hidden` arriving: a page that stops sending `visible` for any reason
  (hidden, closed, frozen, script broken, socket cut) goes silent, and `silence_s` grows past
  `PAGE_SILENCE_MAX_S` by itself (frozen, closed and cut tabs are caught sooner by the pong).
- **Which viser client is which page.** viser 1.1.1 opens its socket in a web worker, told
  where by a `{type: "set_server", server: url}` message; the script (run before viser's
  bundle) adds `?wheelie_page=<id>` to that URL (viser ignores its socket's path), and the
  heartbeat socket carries the same id. `page_id(path)` reads it back from viser's
  connection, so web/ui.py pairs each client with its own page's beats. Should viser change
  that message, its socket comes without an id: the tab never counts as alive and cannot arm
  (tests/bridge/test_remote_liveness.py fails), it never drives on someone else's beats.
- **Link lost.** When the heartbeat socket (on viser's port: it goes wherever viser's goes)
  closes after having been open (the app died, the network to it broke), a full-width banner
  says that this tab can no longer command or e-stop the robot, that the robot stops on its
  own, and how long ago the link was lost; it goes when the socket reopens.

Ids are 32 lowercase hex characters (128 random bits from `crypto.getRandomValues`); any
other id, or any frame other than `visible` / `hidden`, closes the heartbeat socket (1008).
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, urlsplit

from websockets.exceptions import ConnectionClosed

log = logging.getLogger(__name__)

LIVENESS_PATH = "/__wheelie/liveness"  # the heartbeat socket's path on the UI's port
PAGE_QUERY = "wheelie_page"  # the query parameter naming the page on both sockets
BEAT_PERIOD_S = 0.05  # `visible` this often: 6 beats inside the app's 300 ms allowance
RETRY_PERIOD_S = 0.5  # a closed heartbeat socket is reopened this often
MAIN_TICK_S = 0.25  # the page's main thread repeats its visibility to the worker this often
# A page that has said nothing for this long is not a live operator (web/ui.py
# client_silence_s), whatever its pong says. Its own allowance, longer than the pong's 300 ms:
# a hidden page says `hidden` at once (that is the fast path), and the worker's beats lagged
# by up to 0.51 s (p99) / 0.65 s (max) over 15 s on the 2-core VM at load average 9, where a
# 300 ms allowance stopped a working tab now and then
PAGE_SILENCE_MAX_S = 1.0
MAX_PAGES = 1024  # heartbeat sockets open at once; more are refused (each costs a dict entry)
LINK_LOST_ID = "wheelie-link-lost"  # the banner's element id (tests find it by its text)
LINK_LOST_TITLE = "Connection to the app lost"
LINK_LOST_TEXT = (
    "This tab can no longer drive or e-stop the robot. The robot stops on its own: the "
    "bridge's 200 ms watchdog brings it to a balanced stop once the app stops feeding it "
    "(the app does so when this tab goes silent, and a dead app feeds nothing). "
    "Use the robot's own e-stop if it keeps moving."
)
_PAGE_ID = re.compile(r"[0-9a-f]{32}")
POLICY_VIOLATION = 1008


def page_id(path: str) -> str | None:
    """The page id in a request path's query (`?wheelie_page=…`), or None if absent or not
    exactly one well-formed id."""
    query = parse_qsl(urlsplit(path).query, keep_blank_values=True)
    values = [v for k, v in query if k == PAGE_QUERY]
    if len(values) != 1 or not _PAGE_ID.fullmatch(values[0]):
        return None
    return values[0]


@dataclass
class _Page:
    visible_beat_s: float | None = None  # our monotonic clock at the last `visible`
    hidden: bool = False  # the page said `hidden` after its last `visible`


class PageBeats:
    """The heartbeats of the pages connected now (thread-safe: written on viser's event loop,
    read by the app's heartbeat thread through web/ui.py `client_silence_s`)."""

    def __init__(self, max_pages: int = MAX_PAGES):
        self._pages: dict[str, _Page] = {}
        self._lock = threading.Lock()
        self.max_pages = max_pages
        self.refused = 0  # heartbeat sockets closed for a bad id, a bad frame or too many pages

    def silence_s(self, page: str | None) -> float | None:
        """Seconds since the page last said it is visible; None while it is hidden, before its
        first `visible`, or when it has no heartbeat socket (unknown, closed)."""
        with self._lock:
            state = self._pages.get(page) if page is not None else None
            if state is None or state.hidden or state.visible_beat_s is None:
                return None
            return time.monotonic() - state.visible_beat_s

    def why_silent(self, page: str | None) -> str:
        """Why `silence_s` is None (or large), in words for the operator."""
        with self._lock:
            state = self._pages.get(page) if page is not None else None
            if page is None:
                return "tab has no page heartbeat (its page script did not run)"
            if state is None:
                return "tab's heartbeat connection closed"
            if state.hidden:
                return "tab was hidden"
            if state.visible_beat_s is None:
                return "tab has not sent a heartbeat yet"
            return "tab stopped sending its heartbeat"

    def pages(self) -> int:
        with self._lock:
            return len(self._pages)

    async def handler(self, connection: Any) -> None:
        """One page's heartbeat socket (viser's event loop): `visible` / `hidden` text frames."""
        page = page_id(connection.request.path)
        state = _Page()
        with self._lock:
            refusal = (
                "bad or missing page id"
                if page is None
                else ("too many pages" if len(self._pages) >= self.max_pages else None)
            )
            if refusal is None:
                self._pages[page] = state  # a reconnecting page replaces its old entry
        if refusal is not None:
            self.refused += 1
            await connection.close(POLICY_VIOLATION, refusal)
            return
        try:
            async for message in connection:
                if message == "visible":
                    with self._lock:
                        state.visible_beat_s, state.hidden = time.monotonic(), False
                elif message == "hidden":
                    with self._lock:
                        state.hidden = True
                else:
                    self.refused += 1
                    log.warning("page heartbeat: unexpected frame %r; closing", message[:40])
                    await connection.close(POLICY_VIOLATION, "frames are 'visible' or 'hidden'")
                    return
        except ConnectionClosed:
            pass
        finally:
            with self._lock:
                if self._pages.get(page) is state:
                    del self._pages[page]


def page_script() -> str:
    """The `<script>` put first into viser's index page (classic, inline: it runs before
    viser's bundle, which wraps its code in a module script that runs later)."""
    constants = (
        f'const PATH = "{LIVENESS_PATH}", QUERY = "{PAGE_QUERY}", '
        f"BEAT_MS = {BEAT_PERIOD_S * 1e3:.0f}, RETRY_MS = {RETRY_PERIOD_S * 1e3:.0f}, "
        f"TICK_MS = {MAIN_TICK_S * 1e3:.0f}, "
        f'BANNER_ID = "{LINK_LOST_ID}", TITLE = "{LINK_LOST_TITLE}", TEXT = "{LINK_LOST_TEXT}";'
    )
    return "<script>" + _SCRIPT.replace("/*CONSTANTS*/", constants) + "</script>"


# The worker: the heartbeat socket and its beats, off the page's main thread. Not gated on the
# main thread's own timers: on the 2-core VM with software GL (load average 10) the page's
# 50 ms timers fired with median gaps of 0.3-0.7 s, up to 1.4 s with the page loaded and 10 s
# while it loaded its scene, so any bound that would catch a stuck page would also stop a
# working one; a stuck main thread still delivers `visibilitychange` once it runs again, and
# a frozen browser (SIGSTOP) stops the worker, its socket and the pongs alike.
_WORKER = """
let visible = null, ws = null;  // null: the page has not said yet; nothing to report
const open = () => ws !== null && ws.readyState === WebSocket.OPEN;
const beat = () => {
  if (open() && visible !== null) ws.send(visible ? "visible" : "hidden");
};
const connect = () => {
  ws = new WebSocket(URL_);
  const me = ws;
  me.onopen = () => { postMessage({ open: true }); beat(); };
  me.onclose = () => {
    if (ws === me) ws = null;
    postMessage({ open: false });
    setTimeout(connect, RETRY_MS);
  };
};
onmessage = (event) => {
  const was = visible;
  visible = event.data.visible === true;
  if (was !== visible) beat();
};
setInterval(beat, BEAT_MS);
connect();
"""

_SCRIPT = """
(() => {
  "use strict";
  /*CONSTANTS*/
  const raw = new Uint8Array(16);
  crypto.getRandomValues(raw);
  const page = Array.from(raw, (b) => b.toString(16).padStart(2, "0")).join("");
  const withPage = (url) => {
    const u = new URL(url, location.href);
    u.searchParams.set(QUERY, page);
    return u.toString();
  };
  // viser opens its socket in a worker, told where by {type: "set_server", server: url}
  const post = Worker.prototype.postMessage;
  Worker.prototype.postMessage = function (message, ...rest) {
    if (message && message.type === "set_server" && typeof message.server === "string") {
      message = { ...message, server: withPage(message.server) };
    }
    return post.call(this, message, ...rest);
  };
  const socketUrl = new URL(withPage(PATH));
  socketUrl.protocol = socketUrl.protocol === "https:" ? "wss:" : "ws:";
  const constants = { URL_: socketUrl.toString(), BEAT_MS, RETRY_MS };
  const source =
    Object.entries(constants).map(([k, v]) => `const ${k} = ${JSON.stringify(v)};`).join("") +
    WORKER_SOURCE;
  const worker = new Worker(URL.createObjectURL(new Blob([source], { type: "text/javascript" })));
  const tell = (visible) => post.call(worker, { visible });
  const say = () => tell(document.visibilityState === "visible");
  // no pagehide / unload / freeze listener: Chromium waits for a page's handlers before it
  // tears a closing page down, and the sockets' closing says it anyway
  document.addEventListener("visibilitychange", say);
  setInterval(say, TICK_MS);
  say();
  // the banner: this page's link to the app (the heartbeat socket, on viser's own port)
  let everOpen = false, lostAt = null, banner = null;
  worker.onmessage = (event) => {
    if (event.data.open) {
      everOpen = true;
      lostAt = null;
    } else if (everOpen && lostAt === null) {
      lostAt = Date.now();
    }
    render();
  };
  function render() {
    if (!document.body) return;
    if (banner === null) {
      banner = document.createElement("div");
      banner.id = BANNER_ID;
      banner.setAttribute("role", "alert");
      banner.style.cssText =
        "position:fixed;top:0;left:0;right:0;z-index:2147483647;background:#b00020;" +
        "color:#fff;font:15px/1.4 system-ui,sans-serif;padding:12px 18px;" +
        "box-shadow:0 2px 10px rgba(0,0,0,.4);display:none";
      document.body.appendChild(banner);
    }
    const lost = lostAt !== null;
    banner.style.display = lost ? "block" : "none";
    if (!lost) return;
    const ago = Math.round((Date.now() - lostAt) / 1000);
    const title = document.createElement("strong");
    title.textContent = TITLE + " " + ago + " s ago — reconnecting…";
    banner.replaceChildren(title, document.createElement("br"), TEXT);
  }
  document.addEventListener("DOMContentLoaded", render);
  setInterval(() => lostAt !== null && render(), 1000);
})();
""".replace("WORKER_SOURCE", json.dumps(_WORKER))
