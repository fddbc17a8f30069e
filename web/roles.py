"""One operator, many observers (like Spot's single lease owner).

The first browser to connect while the role is free becomes the operator; everyone else
observes read-only and may request the role. A request is granted at once when the role is
free, otherwise queued and granted when the operator releases it or disconnects. Nobody gets
the role without asking for it except a client connecting while it is free, and one exception
for a tab that reconnects: its new socket can open before the server has noticed the old one is
dead (a short network drop: the old socket lingers until its ping times out), so it joins as an
observer of its own dead self. When the operator disconnects with nobody asking, the role goes
to the client that connected last, if it connected after that operator took the role and at most
`RECONNECT_GRACE_S` before it left; otherwise it stays free.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

RECONNECT_GRACE_S = 2.0  # a client this new when the operator drops is taken for its reconnect
RoleListener = Callable[[int | None, int | None], None]  # (old operator, new operator)


class RoleManager:
    """Thread-safe: viser calls back from its thread pool."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._operator: int | None = None
        self._operator_since_s = 0.0
        self._joined_s: dict[int, float] = {}  # when each client connected
        self._clients: list[int] = []
        self._requests: list[int] = []
        self._listeners: list[RoleListener] = []

    @property
    def operator(self) -> int | None:
        return self._operator

    def is_operator(self, client_id: int | None) -> bool:
        return client_id is not None and client_id == self._operator

    def requests(self) -> list[int]:
        with self._lock:
            return list(self._requests)

    def on_change(self, listener: RoleListener) -> None:
        self._listeners.append(listener)

    def connect(self, client_id: int) -> None:
        with self._lock:
            if client_id not in self._clients:
                self._clients.append(client_id)
                self._joined_s[client_id] = self._clock()
            change = self._grant_if_free(client_id)
        self._notify(change)

    def disconnect(self, client_id: int) -> None:
        with self._lock:
            if client_id in self._clients:
                self._clients.remove(client_id)
            self._joined_s.pop(client_id, None)
            if client_id in self._requests:
                self._requests.remove(client_id)
            change = self._hand_over(reconnect=True) if self._operator == client_id else None
        self._notify(change)

    def request(self, client_id: int) -> bool:
        """True when granted now; otherwise queued (the operator is told)."""
        with self._lock:
            if client_id not in self._clients or self._operator == client_id:
                return self._operator == client_id
            change = self._grant_if_free(client_id)
            if change is None and client_id not in self._requests:
                self._requests.append(client_id)
        self._notify(change)
        return change is not None

    def release(self, client_id: int) -> None:
        with self._lock:
            change = self._hand_over() if self._operator == client_id else None
        self._notify(change)

    def _grant_if_free(self, client_id: int) -> tuple[int | None, int] | None:
        if self._operator is not None:
            return None
        self._set_operator(client_id)
        if client_id in self._requests:
            self._requests.remove(client_id)
        return (None, client_id)

    def _hand_over(self, reconnect: bool = False) -> tuple[int | None, int | None]:
        """To the first requester; else, when the operator dropped (`reconnect`), to its own
        tab reconnecting, if any (module docstring); else free."""
        old = self._operator
        if self._requests:
            self._set_operator(self._requests.pop(0))
        else:
            self._set_operator(self._reconnected_tab() if reconnect else None)
        return (old, self._operator)

    def _reconnected_tab(self) -> int | None:
        if not self._clients:
            return None
        newest = max(self._clients, key=lambda c: self._joined_s.get(c, -1.0))
        joined_s = self._joined_s.get(newest, -1.0)
        recent = self._clock() - joined_s <= RECONNECT_GRACE_S
        return newest if recent and joined_s > self._operator_since_s else None

    def _set_operator(self, client_id: int | None) -> None:
        self._operator = client_id
        self._operator_since_s = self._clock()

    def _notify(self, change: tuple[int | None, int | None] | None) -> None:
        if change is None:
            return
        for listener in list(self._listeners):
            listener(*change)
