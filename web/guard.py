"""Who may open the viser UI: `Host`, `Origin` and (off loopback) the token, checked before viser.

Why: viser accepts any websocket and serves its page to any `Host`, so every web page the user
opens could connect to a UI on loopback (a foreign `Origin`) and operate the robot, DNS
rebinding lets a foreign name reach it (a foreign `Host`), and `--host 0.0.0.0` exposed it to
the network without authentication. `UiGate` applies `server.guard.AccessPolicy` to every
request of the UI's server, the page's HTTP requests and the websocket handshake alike:

- a `Host` the policy does not serve, or a foreign `Origin`: 403 (browsers always send
  `Origin` on a websocket handshake, so a foreign page cannot open the socket);
- when the policy requires the token for reads (a non-loopback bind with `--token`):
  `?token=T` (right) sets the `wheelie_token` cookie (HttpOnly, SameSite=Strict) and redirects
  to the same URL without the token; the right cookie gets the UI; anything else gets a small
  login page (401); a websocket handshake without the cookie gets 401. SameSite=Strict: a
  browser sends the cookie on the UI's own websocket (same site) but not from a foreign page;
- the UI's pages may not be framed by another site (clickjacking: a framed UI's socket would
  carry the UI's own Origin).

How it hooks viser (1.1.1): viser has no request hook. `WebsockServer._background_worker`
(viser/infra/_infra.py) calls `websockets.asyncio.server.serve(ws_handler, host, port,
process_request=viser_http_server, ...)` from its own thread while `ViserServer.__init__`
waits for the bind. `start_guarded_viser` replaces that `serve` only while it builds one
ViserServer (under a lock), and the replacement takes only a call from viser's module
(`ws_handler.__module__`) on the first thread that makes one: every other caller, before,
during and after, gets websockets' own `serve` untouched. It puts `UiGate` in front of viser's
`process_request`, and any websocket options the caller asks for (the remote UI's keepalive:
`ping_interval` / `ping_timeout`, websockets' defaults 20 s / 20 s being far too slow to notice
a cut network under a moving robot). Afterwards it checks that the server listening on the
bound port runs our `process_request`; if viser's internals moved so that it does not, it
stops the server and raises `UiGuardError`: the UI is never served unguarded without a loud
failure.

Two optional additions for the remote UI (web/liveness.py): `page_script` is put right after
`<head>` of viser's index page (served uncompressed then; viser's index has no other script
that could run first), and `sockets` maps a path to a websocket handler of ours, so a
websocket opened on that path (after the same checks) is not viser's client. Without a
`<head>` in viser's index the server is not started (UiGuardError): a page without its
script could never prove its tab alive.
"""

from __future__ import annotations

import gzip
import http
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, quote, unquote, urlencode, urlsplit

import viser
import websockets.asyncio.server as ws_server
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from server.guard import TOKEN_COOKIE, AccessPolicy, GuardError
from web import WebError

log = logging.getLogger(__name__)

VISER_SERVE_CALLER = "viser.infra._infra"  # the module whose `serve` call we guard
TOKEN_QUERY = "token"
NO_FRAMING = {"Content-Security-Policy": "frame-ancestors 'none'", "X-Frame-Options": "DENY"}
NO_CACHE = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"}

ProcessRequest = Callable[[Any, Request], Any]
SocketHandler = Callable[[Any], Any]  # an async websocket handler: `await handler(connection)`
HEAD_MARKER = b"<head>"  # page_script goes right after it
VISER_INDEX = Path(viser.__file__).parent / "client" / "build" / "index.html"


class UiGuardError(WebError):
    """The guard could not be put in front of viser (its internals changed): not served."""


# --- the checks ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class UiGate:
    """A websockets `process_request` that applies `policy`: None lets viser answer."""

    policy: AccessPolicy

    @property
    def token_required(self) -> bool:
        return self.policy.token is not None and self.policy.token_required_for_reads

    def __call__(self, connection: Any, request: Request) -> Response | None:
        websocket = any(v.lower() == "websocket" for v in request.headers.get_all("Upgrade"))
        refusal = self._check_host_origin(request)
        if refusal is None and self.token_required:
            refusal = self._check_token(request, websocket)
        return refusal

    def _check_host_origin(self, request: Request) -> Response | None:
        hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
        if len(hosts) > 1 or len(origins) > 1:  # which one would a proxy or the app read?
            return _refuse(http.HTTPStatus.BAD_REQUEST, request, "duplicate Host or Origin")
        host, origin = (hosts or [None])[0], (origins or [None])[0]
        try:
            self.policy.check_host(host)
            self.policy.check_origin(origin, host)
        except GuardError as exc:
            return _refuse(http.HTTPStatus(exc.status), request, str(exc))
        return None

    def _check_token(self, request: Request, websocket: bool) -> Response | None:
        given = _query_token(request.path)
        if given is not None and not websocket:
            if self.policy.token_ok(given):
                return _set_cookie_and_redirect(request.path, given)
            return _login_page(wrong_token=True)
        if any(self.policy.token_ok(v) for v in _cookie_values(request.headers, TOKEN_COOKIE)):
            return None
        if websocket:
            return _refuse(http.HTTPStatus.UNAUTHORIZED, request, "no token cookie")
        return _login_page(wrong_token=False)


def _query_token(path: str) -> str | None:
    values = [
        v for k, v in parse_qsl(urlsplit(path).query, keep_blank_values=True) if k == TOKEN_QUERY
    ]
    return values[-1] if values else None


def _cookie_values(headers: Headers, name: str) -> list[str]:
    """Every value of cookie `name` (one per server on this host name: cookies ignore ports)."""
    values = []
    for header in headers.get_all("Cookie"):
        for pair in header.split(";"):
            key, sep, value = pair.strip().partition("=")
            if sep and key == name:
                values.append(unquote(value))
    return values


def _same_url_without_token(path: str) -> str:
    """The request's own path and query, less `token`; always a local path (a request target
    such as `//evil.example/` must not become an open redirect)."""
    parts = urlsplit(path)
    query = [(k, v) for k, v in parse_qsl(parts.query, keep_blank_values=True) if k != TOKEN_QUERY]
    local = "/" + parts.path.lstrip("/")
    return local + (f"?{urlencode(query)}" if query else "")


def _set_cookie_and_redirect(path: str, token: str) -> Response:
    cookie = f"{TOKEN_COOKIE}={quote(token, safe='')}; HttpOnly; SameSite=Strict; Path=/"
    headers = {"Location": _same_url_without_token(path), "Set-Cookie": cookie}
    return _response(http.HTTPStatus.SEE_OTHER, b"", "text/plain; charset=utf-8", headers)


LOGIN_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>Wheelie: token needed</title>
<style>
body {{ font-family: system-ui, sans-serif; background: #f3f5f8; margin: 0; }}
main {{ max-width: 22rem; margin: 12vh auto; background: #fff; padding: 1.5rem 2rem;
  border-radius: 8px; box-shadow: 0 2px 10px rgba(0, 0, 0, .12); }}
h1 {{ font-size: 1.3rem; color: #2878e6; margin-top: 0; }}
input, button {{ font-size: 1rem; padding: .45rem .6rem; width: 100%; box-sizing: border-box; }}
button {{ margin-top: .8rem; background: #2878e6; color: #fff; border: 0; border-radius: 4px; }}
.error {{ color: #b00020; }}
code {{ white-space: nowrap; }}
</style></head>
<body><main>
<h1>Wheelie</h1>
<p>This UI is served on a network address: enter the token given to
<code>wheelie serve --token</code>.</p>
{error}
<form method="get">
<label for="token">Token</label>
<input id="token" name="token" type="password" autocomplete="current-password" required autofocus>
<button type="submit">Open the UI</button>
</form>
</main></body></html>
"""


def _login_page(wrong_token: bool) -> Response:
    error = '<p class="error" id="wrong-token">Wrong token.</p>' if wrong_token else ""
    body = LOGIN_HTML.format(error=error).encode()
    csp = "default-src 'none'; style-src 'unsafe-inline'; form-action 'self'"
    headers = {**NO_FRAMING, "Content-Security-Policy": f"{csp}; frame-ancestors 'none'"}
    return _response(http.HTTPStatus.UNAUTHORIZED, body, "text/html; charset=utf-8", headers)


def _refuse(status: http.HTTPStatus, request: Request, reason: str) -> Response:
    log.warning("UI refused %s (%d): %s", request.path.partition("?")[0], status, reason)
    body = f"{status.value} {status.phrase}: {reason}\n".encode()
    return _response(status, body, "text/plain; charset=utf-8", {})


def _response(
    status: http.HTTPStatus, body: bytes, content_type: str, extra: dict[str, str]
) -> Response:
    headers = Headers(
        {"Content-Type": content_type, "Content-Length": str(len(body)), **NO_CACHE, **extra}
    )
    return Response(status.value, status.phrase, headers, body)


def _chain(
    gate: UiGate, viser_process_request: ProcessRequest | None, page_script: bytes | None = None
) -> ProcessRequest:
    """`gate` first; what it lets through goes to viser's own handler (the static client, or
    None: accept the websocket), its pages marked as not to be framed, its index page with
    `page_script` in its head."""

    def process_request(connection: Any, request: Request) -> Any:
        refusal = gate(connection, request)
        if refusal is not None or viser_process_request is None:
            return refusal
        response = viser_process_request(connection, request)
        if isinstance(response, Response):
            if page_script is not None and _is_index(request.path, response):
                response = _with_script(response, page_script)
            response.headers.update(NO_FRAMING)
        return response

    return process_request


def _is_index(path: str, response: Response) -> bool:
    """viser answers `/` and `/index.html` (any query) with its index page."""
    segments = [s for s in unquote(urlsplit(path).path).split("/") if s and s != "."]
    return response.status_code == http.HTTPStatus.OK and segments in ([], ["index.html"])


def _with_script(response: Response, script: bytes) -> Response:
    body = bytes(response.body)
    if response.headers.get("Content-Encoding") == "gzip":
        body = gzip.decompress(body)
    at = body.find(HEAD_MARKER)
    if at < 0:  # checked at start (start_guarded_viser); never serve a page without it
        raise UiGuardError(f"viser's index page has no {HEAD_MARKER!r}: cannot add the script")
    at += len(HEAD_MARKER)
    body = body[:at] + script + body[at:]
    headers = Headers(
        [
            (k, v)
            for k, v in response.headers.raw_items()
            if k.lower() not in ("content-length", "content-encoding")
        ]
    )
    headers["Content-Length"] = str(len(body))
    return Response(response.status_code, response.reason_phrase, headers, body)


def _routed(viser_handler: SocketHandler, sockets: dict[str, SocketHandler]) -> SocketHandler:
    """Websockets on one of `sockets`' paths go to their handler; the rest are viser's."""

    async def handler(connection: Any) -> None:
        own = sockets.get(urlsplit(connection.request.path).path)
        await (own or viser_handler)(connection)

    return handler


# --- putting the gate in front of viser ----------------------------------------------------------


@dataclass
class _Claim:
    """The `serve` calls of the one ViserServer being built (port retries included)."""

    gate: UiGate
    websocket_options: dict[str, Any] = field(default_factory=dict)  # for `serve`, e.g. pings
    page_script: bytes | None = None  # into viser's index page (web/liveness.py)
    sockets: dict[str, SocketHandler] = field(default_factory=dict)  # path -> our handler
    open: bool = True
    thread: threading.Thread | None = None
    served: list[tuple[Any, ProcessRequest]] = field(default_factory=list)  # (Server, ours)
    error: Exception | None = None

    def takes(self, handler: Any) -> bool:
        if not self.open or getattr(handler, "__module__", None) != VISER_SERVE_CALLER:
            return False
        self.thread = self.thread or threading.current_thread()
        return self.thread is threading.current_thread()


_INSTALL_LOCK = threading.Lock()  # one guarded ViserServer built at a time


def start_guarded_viser(
    gate: UiGate,
    websocket_options: dict[str, Any] | None = None,
    page_script: str | None = None,
    sockets: dict[str, SocketHandler] | None = None,
    **viser_kwargs: Any,
) -> viser.ViserServer:
    """`viser.ViserServer(**viser_kwargs)` with `gate` in front of every request it answers.
    `websocket_options`: extra keyword arguments of websockets' `serve` (only `ping_interval`
    and `ping_timeout` [s] are meant). `page_script`: HTML put after `<head>` of viser's index
    page; `sockets`: websocket handlers of ours by path (module docstring). Raises
    UiGuardError (the server stopped, or never started) when the gate or the script could not
    be installed."""
    script = None
    if page_script is not None:
        script = page_script.encode()
        if HEAD_MARKER not in VISER_INDEX.read_bytes():
            raise UiGuardError(
                f"viser {viser.__version__}'s index page ({VISER_INDEX}) has no "
                f"{HEAD_MARKER!r}: the page script cannot be added; the UI is not served"
            )
    for path in sockets or {}:
        if not path.startswith("/") or path in ("/", "/index.html"):
            raise ValueError(f"socket path {path!r} must be an absolute path other than viser's")
    with _INSTALL_LOCK:
        original = ws_server.serve
        claim = _Claim(gate, dict(websocket_options or {}), script, dict(sockets or {}))
        wrapper = _guarding_serve(original, claim)
        ws_server.serve = wrapper  # type: ignore[misc, assignment]
        try:
            server = viser.ViserServer(**viser_kwargs)
        finally:
            claim.open = False
            _restore_serve(original, wrapper)
    try:
        _verify(server, claim)
    except UiGuardError:
        server.stop()
        raise
    return server


def _guarding_serve(original: Any, claim: _Claim) -> Callable[..., Any]:
    def serve(handler: Any, *args: Any, **kwargs: Any) -> Any:
        # Never raise here: this runs on viser's server thread, and an exception there would
        # leave ViserServer.__init__ waiting for the bind forever. A failure is recorded and
        # reported by _verify instead.
        try:
            if claim.takes(handler):
                ours = _chain(claim.gate, kwargs.get("process_request"), claim.page_script)
                kwargs["process_request"] = ours
                kwargs.update(claim.websocket_options)
                if claim.sockets:
                    handler = _routed(handler, claim.sockets)
                served = original(handler, *args, **kwargs)
                claim.served.append((served.server, ours))
                return served
        except Exception as exc:  # noqa: BLE001 — reported by _verify, see above
            claim.error = exc
        return original(handler, *args, **kwargs)

    return serve


def _restore_serve(original: Any, wrapper: Any) -> None:
    if ws_server.serve is wrapper:
        ws_server.serve = original  # type: ignore[misc]
    else:  # someone else replaced it meanwhile: theirs stays; ours is a no-op once closed
        log.error("websockets.asyncio.server.serve was replaced while the UI started")


def _verify(server: viser.ViserServer, claim: _Claim) -> None:
    """The server listening on the bound port must run our process_request."""
    port = int(server.get_port())
    for served, ours in claim.served:
        if served.process_request is ours and port in _bound_ports(served):
            return
    raise UiGuardError(
        f"could not put the access guard in front of viser {viser.__version__} (port {port}): "
        f"its internals changed (web/guard.py expects {VISER_SERVE_CALLER} to call "
        f"websockets.asyncio.server.serve with process_request)"
        + (f"; error: {claim.error!r}" if claim.error else "")
        + "; the UI is not served"
    )


def _bound_ports(served: Any) -> set[int]:
    try:
        return {int(s.getsockname()[1]) for s in served.sockets}
    except (AttributeError, OSError):  # a retry that never bound (the port was busy)
        return set()
