"""Who may talk to the app's HTTP API and browser UI: Host and Origin allow-lists and the token.

Why: a server on loopback is still reachable from every web page the user opens. A page can
POST a form to http://127.0.0.1:8000 (a "simple" request: no CORS preflight), and DNS rebinding
makes a foreign name resolve to 127.0.0.1 so the browser sends the page's own `Host:`. The
checks here stop both: mutating requests (and the UI's websocket) must carry a `Host` we serve
under and, when the browser sends one, an `Origin` on the allow-list. Non-browser clients
(curl, scripts) send no Origin and pass the Origin check; they still need the token when one is
configured.

`AccessPolicy` is plain data with pure checks: server/api.py applies it to HTTP requests,
web/ui.py to the viser websocket and its HTTP pages.
"""

from __future__ import annotations

import hmac
import ipaddress
from dataclasses import dataclass, field
from urllib.parse import urlsplit

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
TOKEN_COOKIE = "wheelie_token"


class GuardError(Exception):
    """Base of the access errors (server package). `status` is the HTTP status to answer."""

    status = 403

    def __init__(self, message: str, evidence: str = ""):
        super().__init__(message)
        self.evidence = evidence


class ForbiddenHostError(GuardError):
    pass


class ForbiddenOriginError(GuardError):
    pass


class MissingTokenError(GuardError):
    status = 401


def is_loopback(host: str) -> bool:
    """True for loopback addresses and `localhost`; a host name: assume reachable elsewhere."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _split_host(value: str) -> str:
    """`Host:` header value → host name without port ([::1]:8000 → ::1)."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def _origin_host(origin: str) -> str:
    """scheme://host[:port] → host; "" for a malformed origin."""
    try:
        return urlsplit(origin).hostname or ""
    except ValueError:
        return ""


@dataclass(frozen=True)
class AccessPolicy:
    """`hosts`: names the server answers to (the `Host:` header, port ignored). `origins`:
    extra allowed browser origins (scheme://host[:port]); an origin whose host is in `hosts`
    is allowed too, on one of `ports` when given (the ports this app serves: another web app
    on the same host, a notebook on localhost:8888 say, is another origin). `token`: required
    by `check_token` when set (None: no token)."""

    hosts: frozenset[str] = field(default_factory=lambda: frozenset(LOOPBACK_NAMES))
    origins: frozenset[str] = frozenset()
    ports: frozenset[int] = frozenset()
    token: str | None = None
    token_required_for_reads: bool = False

    @classmethod
    def for_bind(
        cls,
        bind_host: str,
        token: str | None = None,
        allow_origins: tuple[str, ...] = (),
        ports: tuple[int, ...] = (),
    ) -> AccessPolicy:
        """The default for a server bound to `bind_host`: loopback names, plus the bind
        address itself and the hosts of `allow_origins` when those are not loopback. Bound to a
        wildcard (0.0.0.0, ::) any Host is accepted (the origin check still applies) and reads
        need the token too."""
        bind_host = bind_host.strip("[]").lower()
        hosts = set(LOOPBACK_NAMES)
        wildcard = bind_host in ("0.0.0.0", "::", "")
        if not wildcard:
            hosts.add(bind_host)
        origins = frozenset(o.rstrip("/").lower() for o in allow_origins)
        hosts.update(_origin_host(o) for o in origins)
        hosts.discard("")
        return cls(
            hosts=frozenset(["*"] if wildcard else hosts),
            origins=origins,
            ports=frozenset(ports),
            token=token or None,  # "" (an empty --token or $WHEELIE_TOKEN) is no token
            token_required_for_reads=not is_loopback(bind_host),
        )

    def check_host(self, host_header: str | None) -> None:
        if "*" in self.hosts:
            return
        name = _split_host(host_header or "")
        if name not in self.hosts:
            raise ForbiddenHostError(
                f"Host {host_header!r} is not served here (allowed: {sorted(self.hosts)})",
                evidence=str(host_header),
            )

    def check_origin(self, origin: str | None, host_header: str | None = None) -> None:
        """No Origin (a non-browser client) passes; `null` and foreign origins do not. With
        a wildcard bind, an origin equal to the request's own Host is same-origin."""
        if origin is None:
            return
        norm = origin.strip().rstrip("/").lower()
        if norm in self.origins:
            return
        try:
            parts = urlsplit(norm)
            host = parts.hostname or ""
        except ValueError:  # "http://[::1": a malformed origin is a foreign one, not a crash
            host, parts = "", urlsplit("")
        served = "*" not in self.hosts and host in self.hosts and self._served_port(parts)
        if served and parts.scheme in ("http", "https"):
            return
        same_origin = host_header and parts.netloc == host_header.strip().lower()
        if same_origin and parts.scheme in ("http", "https"):
            return
        raise ForbiddenOriginError(
            f"Origin {origin!r} is not allowed (pass --allow-origin {origin} to allow it)",
            evidence=origin,
        )

    def _served_port(self, parts) -> bool:
        if not self.ports:
            return True
        try:
            port = parts.port or {"http": 80, "https": 443}.get(parts.scheme)
        except ValueError:
            return False
        return port in self.ports

    def token_ok(self, given: str | None) -> bool:
        if self.token is None:
            return True
        if given is None:
            return False
        # surrogatepass: a header can't carry lone surrogates, a Python caller's string can
        return hmac.compare_digest(given.encode(errors="surrogatepass"), self.token.encode())

    def check_token(self, given: str | None) -> None:
        if not self.token_ok(given):
            raise MissingTokenError("missing or wrong token", evidence="")
