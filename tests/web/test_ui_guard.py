"""The UI's access guard (web/guard.py, issue 18 item 4): Host, Origin and the token.

Plain HTTP / websocket clients forge the headers a browser never lets a page choose (a foreign
Origin or Host); real Chromium checks what a user sees: a foreign page cannot open the UI's
socket, and a UI served off loopback asks for the token and, once given, connects. The
token-UI binds 127.0.0.1 but gets the policy of `--host 0.0.0.0 --token T`.

Screenshots: /tmp/wheelie-ui-login.png (the login page, a wrong token typed) and
/tmp/wheelie-ui-after-login.png (the UI once the right one was typed).
"""

from __future__ import annotations

import http.client
import logging
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import viser
import websockets.asyncio.server as ws_server
from test_browser import CHROMIUM, CHROMIUM_ARGS, _launch
from webkit import free_port, wait_for
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from server.guard import TOKEN_COOKIE, AccessPolicy
from web import guard
from web.guard import UiGate, UiGuardError, start_guarded_viser

pytestmark = pytest.mark.browser

TOKEN = "s3cret-T0ken"
SUBPROTOCOL = f"viser-v{viser.__version__}"
LOGIN_SHOT = Path("/tmp/wheelie-ui-login.png")
UI_SHOT = Path("/tmp/wheelie-ui-after-login.png")
EVIL_NAME = "evil.example"


@pytest.fixture
def token_ui(sim_loop, tmp_path):
    from web.ui import start_ui

    policy = AccessPolicy.for_bind("0.0.0.0", token=TOKEN)
    handle = start_ui(sim_loop, "127.0.0.1", free_port(), presets_dir=tmp_path, policy=policy)
    yield handle
    handle.stop()


def _get(port: int, path: str = "/", headers: dict | None = None):
    """(status, headers, body) of a GET; `Host` is sent as given when in `headers`."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        hdrs = dict(headers or {})
        conn.putrequest("GET", path, skip_host="Host" in hdrs, skip_accept_encoding=True)
        for name, value in hdrs.items():
            conn.putheader(name, value)
        conn.endheaders()
        resp = conn.getresponse()
        return resp.status, resp.headers, resp.read()
    finally:
        conn.close()


def _ws(port: int, host: str = "127.0.0.1", **kwargs):
    """A viser websocket to 127.0.0.1:port whose handshake names `host` (DNS rebinding)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    return connect(
        f"ws://{host}:{port}", sock=sock, subprotocols=[SUBPROTOCOL], open_timeout=10, **kwargs
    )


def _refused_status(port: int, **kwargs) -> int:
    with pytest.raises(InvalidStatus) as refused:
        _ws(port, **kwargs).close()
    return refused.value.response.status_code


# --- plain clients: the headers a page cannot choose ---------------------------------------------


def test_websocket_foreign_origin_refused_own_origin_accepted(ui):
    assert _refused_status(ui.port, origin="http://evil.example") == 403
    assert _refused_status(ui.port, origin="null") == 403  # a sandboxed frame, a file:// page
    with _ws(ui.port, origin=f"http://127.0.0.1:{ui.port}") as own:
        own.ping().wait(5)
    with _ws(ui.port) as scripted:  # no Origin: not a browser (curl, the test wire client)
        scripted.ping().wait(5)


def test_foreign_host_refused(ui):
    status, _, body = _get(ui.port, headers={"Host": f"evil.example:{ui.port}"})
    assert status == 403 and b"evil.example" in body
    assert _refused_status(ui.port, host="evil.example") == 403
    status, headers, body = _get(ui.port)
    assert status == 200 and b"<html" in body.lower()
    assert headers["X-Frame-Options"] == "DENY"  # no foreign page may frame the UI
    dup = _get(ui.port, headers={"Host": f"127.0.0.1:{ui.port}", "Origin": "a", "origin": "b"})
    assert dup[0] == 400


def test_token_flow_over_http(token_ui):
    port = token_ui.port
    status, headers, body = _get(port)
    assert status == 401 and b'name="token"' in body and b'type="password"' in body
    assert "frame-ancestors 'none'" in headers["Content-Security-Policy"]

    status, _, body = _get(port, f"/?token=wrong{TOKEN}")
    assert status == 401 and b"Wrong token" in body

    status, headers, _ = _get(port, f"/?x=1&token={TOKEN}")
    assert status == 303 and headers["Location"] == "/?x=1"
    cookie = headers["Set-Cookie"]
    assert cookie.startswith(f"{TOKEN_COOKIE}={TOKEN};")
    for attribute in ("HttpOnly", "SameSite=Strict", "Path=/"):
        assert attribute in cookie
    status, headers, _ = _get(port, f"//evil.example/?token={TOKEN}")
    assert status == 303 and headers["Location"] == "/"  # never an open redirect

    good, bad = f"{TOKEN_COOKIE}={TOKEN}", f"{TOKEN_COOKIE}=nope"
    status, _, body = _get(port, headers={"Cookie": f"other=1; {good}"})
    assert status == 200 and b'name="token"' not in body
    assert _get(port, headers={"Cookie": bad})[0] == 401

    assert _refused_status(port) == 401
    assert _refused_status(port, additional_headers={"Cookie": bad}) == 401
    own = f"http://127.0.0.1:{port}"
    with _ws(port, origin=own, additional_headers={"Cookie": good}) as ws:
        ws.ping().wait(5)
    foreign = {"origin": "http://evil.example", "additional_headers": {"Cookie": good}}
    assert _refused_status(port, **foreign) == 403  # the cookie does not excuse the Origin


def test_loopback_bind_with_token_needs_no_login():
    policy = AccessPolicy.for_bind("127.0.0.1", token=TOKEN)
    server = start_guarded_viser(UiGate(policy), host="127.0.0.1", port=0, verbose=False)
    try:
        status, _, body = _get(server.get_port())
        assert status == 200 and b'name="token"' not in body
    finally:
        server.stop()


# --- the hook into viser -------------------------------------------------------------------------


def test_guard_leaves_other_websockets_users_alone():
    original = ws_server.serve
    server = start_guarded_viser(
        UiGate(AccessPolicy.for_bind("127.0.0.1")), host="127.0.0.1", port=0, verbose=False
    )
    server.stop()
    assert ws_server.serve is original, "websockets' serve must be restored"

    calls = []
    claim = guard._Claim(UiGate(AccessPolicy()))
    serve = guard._guarding_serve(lambda *a, **kw: calls.append((a, kw)), claim)

    def handler(connection):  # not viser's: this module's
        pass

    serve(handler, "127.0.0.1", 0, process_request=None)
    assert calls == [((handler, "127.0.0.1", 0), {"process_request": None})]
    assert not claim.served


def test_guard_fails_loudly_when_viser_changes(monkeypatch):
    # As if viser no longer called websockets' serve from viser/infra/_infra.py.
    monkeypatch.setattr(guard, "VISER_SERVE_CALLER", "viser.somewhere_else")
    port = free_port()
    with pytest.raises(UiGuardError, match="not served"):
        start_guarded_viser(UiGate(AccessPolicy()), host="127.0.0.1", port=port, verbose=False)
    assert wait_for(lambda: _port_free(port), 5), "the unguarded server must be stopped"


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


# --- real Chromium -------------------------------------------------------------------------------


@pytest.fixture
def evil_site():
    """A foreign site's page, http://evil.example:PORT/ (Chromium maps the name to 127.0.0.1):
    a real server, so that Chromium treats it as a local page and lets it try the socket."""

    class Page(BaseHTTPRequestHandler):
        def do_GET(self):
            body = b"<h1>a foreign page</h1>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    site = ThreadingHTTPServer(("127.0.0.1", 0), Page)
    threading.Thread(target=site.serve_forever, daemon=True).start()
    yield f"http://{EVIL_NAME}:{site.server_address[1]}/"
    site.shutdown()
    site.server_close()


def _launch_with_evil_dns(playwright):
    """Chromium (as test_browser._launch) resolving EVIL_NAME to 127.0.0.1: DNS rebinding."""
    if not CHROMIUM.is_file():
        pytest.fail(f"Chromium not found at {CHROMIUM}: see test_browser._launch")
    rules = f"--host-resolver-rules=MAP {EVIL_NAME} 127.0.0.1"
    return playwright.chromium.launch(
        executable_path=str(CHROMIUM), headless=True, args=[*CHROMIUM_ARGS, rules]
    )


@pytest.mark.timeout(120)
def test_foreign_page_in_chromium_cannot_reach_the_ui(ui, evil_site, caplog):
    from playwright.sync_api import sync_playwright

    caplog.set_level(logging.WARNING, logger="web.guard")
    open_socket = f"""() => new Promise(done => {{
        const ws = new WebSocket("ws://127.0.0.1:{ui.port}", "{SUBPROTOCOL}");
        ws.onopen = () => done("open");
        ws.onclose = () => done("refused");
    }})"""
    with sync_playwright() as p:
        browser = _launch_with_evil_dns(p)
        try:
            page = browser.new_page()
            page.goto(evil_site)  # the page of another site the user happens to open
            assert page.evaluate(open_socket) == "refused"
            assert not ui.ui.client_ids()
            # DNS rebinding: the foreign name now resolves to the UI's address.
            rebound = page.goto(f"http://{EVIL_NAME}:{ui.port}/")
            assert rebound is not None and rebound.status == 403
            assert page.evaluate(open_socket) == "refused"  # its socket carries its Origin
            assert not ui.ui.client_ids()

            page.goto(ui.url)  # the UI's own page: connects
            assert page.evaluate(open_socket) == "open"
        finally:
            browser.close()
    refusals = [r.getMessage() for r in caplog.records]
    assert any("Origin 'http://evil.example:" in m for m in refusals), refusals
    assert any("Host 'evil.example:" in m for m in refusals), refusals


@pytest.mark.timeout(180)
def test_login_in_chromium(token_ui):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = _launch(p)
        try:
            context = browser.new_context(viewport={"width": 1280, "height": 760})
            page = context.new_page()
            response = page.goto(token_ui.url)
            assert response is not None and response.status == 401
            _submit_token(page, "not-the-token")
            page.locator("#wrong-token").wait_for(timeout=10_000)
            page.screenshot(path=str(LOGIN_SHOT))
            assert not token_ui.ui.client_ids(), "no socket without the token"

            _submit_token(page, TOKEN)
            page.get_by_text("Operator").first.wait_for(timeout=30_000)
            assert wait_for(lambda: token_ui.ui.client_ids(), 20), "the socket never connected"
            assert "token" not in page.url, "the token must not stay in the address bar"
            page.locator("canvas").first.wait_for(timeout=20_000)
            page.wait_for_timeout(1500)  # let the scene draw once for the screenshot
            page.screenshot(path=str(UI_SHOT))

            (cookie,) = [c for c in context.cookies() if c["name"] == TOKEN_COOKIE]
            assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
        finally:
            browser.close()


def _submit_token(page, token: str) -> None:
    """Type it the way a user does: click the field, type, click the button."""
    field = page.locator("#token")
    field.click()
    page.keyboard.press("Control+A")
    page.keyboard.type(token)
    page.get_by_role("button", name="Open the UI").click()
    page.wait_for_load_state()
