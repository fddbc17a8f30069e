"""Unit tier: the page heartbeat's server side (web/liveness.py), the guard's index-page script
(web/guard.py), and the link figures' arithmetic (server/remote.py "Figures"), no servers."""

from __future__ import annotations

import asyncio
import gzip
import time

import pytest
from websockets.datastructures import Headers
from websockets.http11 import Response

from web import guard
from web.liveness import PageBeats, page_id, page_script
from web.ui import link_words

PAGE = "0123456789abcdef0123456789abcdef"


@pytest.mark.parametrize(
    ("path", "expected"),
    [
        (f"/?wheelie_page={PAGE}", PAGE),
        (f"/__wheelie/liveness?x=1&wheelie_page={PAGE}", PAGE),
        ("/", None),
        (f"/?wheelie_page={PAGE.upper()}", None),  # lowercase hex only
        (f"/?wheelie_page={PAGE[:-1]}", None),
        (f"/?wheelie_page={PAGE}&wheelie_page={PAGE}", None),  # which one? neither
        ("/?wheelie_page=", None),
    ],
)
def test_page_id_is_one_well_formed_id(path, expected):
    assert page_id(path) == expected


class FakeSocket:
    """What PageBeats.handler uses of a websockets ServerConnection."""

    def __init__(self, path: str):
        self.request = type("R", (), {"path": path})()
        self.frames: asyncio.Queue = asyncio.Queue()
        self.closed: tuple[int, str] | None = None

    def __aiter__(self):
        return self

    async def __anext__(self):
        frame = await self.frames.get()
        if frame is None:
            raise StopAsyncIteration
        return frame

    async def close(self, code: int, reason: str) -> None:
        self.closed = (code, reason)


def test_a_page_is_alive_only_while_it_says_visible():
    beats = PageBeats()

    async def scenario():
        sock = FakeSocket(f"/__wheelie/liveness?wheelie_page={PAGE}")
        task = asyncio.ensure_future(beats.handler(sock))
        await asyncio.sleep(0)
        assert beats.silence_s(PAGE) is None  # no beat yet: not alive
        assert beats.why_silent(PAGE) == "tab has not sent a heartbeat yet"
        await sock.frames.put("visible")
        await asyncio.sleep(0.01)
        first = beats.silence_s(PAGE)
        assert first is not None and first < 0.5
        # no message at all: the silence grows by itself (nothing has to arrive to stop)
        await asyncio.sleep(0.06)
        assert beats.silence_s(PAGE) >= first + 0.05
        await sock.frames.put("hidden")
        await asyncio.sleep(0.01)
        assert beats.silence_s(PAGE) is None and beats.why_silent(PAGE) == "tab was hidden"
        await sock.frames.put("visible")
        await asyncio.sleep(0.01)
        assert beats.silence_s(PAGE) is not None
        await sock.frames.put(None)  # the socket closes
        await task
        assert beats.silence_s(PAGE) is None and beats.pages() == 0
        assert beats.why_silent(PAGE) == "tab's heartbeat connection closed"
        assert beats.why_silent(None).startswith("tab has no page heartbeat")

    asyncio.run(scenario())


def test_a_bad_id_or_frame_closes_the_heartbeat_socket():
    beats = PageBeats(max_pages=1)

    async def scenario():
        bad = FakeSocket("/__wheelie/liveness?wheelie_page=nope")
        await beats.handler(bad)
        assert bad.closed[0] == 1008 and beats.refused == 1
        sock = FakeSocket(f"/__wheelie/liveness?wheelie_page={PAGE}")
        task = asyncio.ensure_future(beats.handler(sock))
        await asyncio.sleep(0)
        extra = FakeSocket(f"/__wheelie/liveness?wheelie_page={'f' * 32}")
        await beats.handler(extra)  # one page at most here
        assert extra.closed == (1008, "too many pages")
        await sock.frames.put("VISIBLE")  # strict: no coercion of the two words
        await task
        assert sock.closed[0] == 1008 and beats.refused == 3 and beats.pages() == 0

    asyncio.run(scenario())


def test_the_script_goes_first_into_viser_index_page_only():
    html = b"<!doctype html><html><head><meta charset='utf-8'></head><body></body></html>"
    script = page_script().encode()
    for encoding, body in (("gzip", gzip.compress(html)), ("identity", html)):
        headers = Headers(
            {"Content-Type": "text/html", "Content-Length": str(len(body))},
        )
        headers["Content-Encoding"] = encoding
        served = guard._with_script(Response(200, "OK", headers, body), script)
        assert served.body == html.replace(b"<head>", b"<head>" + script)
        assert served.headers["Content-Length"] == str(len(served.body))
        assert "Content-Encoding" not in served.headers
    ok = Response(200, "OK", Headers(), b"")
    assert guard._is_index("/", ok) and guard._is_index("/index.html?token=x", ok)
    assert not guard._is_index("/assets/index.js", ok)
    assert not guard._is_index("/", Response(404, "NOT FOUND", Headers(), b""))
    with pytest.raises(guard.UiGuardError):
        guard._with_script(Response(200, "OK", Headers(), b"<html></html>"), script)


def test_link_words():
    assert link_words({}) == "**round trip** app↔bridge – ms (median –, max – of 0)"
    text = link_words(
        {
            "rtt_ms": 3.2,
            "rtt_p50_ms": 2.9,
            "rtt_max_ms": 11.0,
            "rtt_samples": 40,
            "last_command": {
                "kind": "drive",
                "key_to_ack_ms": 61.0,
                "app_to_ack_ms": 55.0,
                "link_rtt_ms": 12.0,
            },
            "unacked_ms": None,
        }
    )
    assert "app↔bridge 3 ms (median 3, max 11 of 40)" in text
    assert "drive: key→bridge ack ≈ 61 ms (app→ack 55, tab ping 12)" in text


@pytest.fixture(scope="module")
def loop():
    from robots import load_robot
    from server.remote import RemoteLoop

    return RemoteLoop(load_robot("wip7"), "wip-units", operator="app")  # never started


def test_round_trip_removes_the_bridges_hold_and_counts_each_seq_once(loop):
    now = time.monotonic()
    loop._sent.extend([(7, now - 0.050), (8, now - 0.030)])
    status = {"operator": "app", "last_cmd_seq": 7, "last_cmd_age_ms": 20.0, "mode": "armed"}
    loop._take_figures(status, now)
    assert list(loop._rtts_s) == [pytest.approx(0.030)]  # 50 ms there and back, less 20 held
    loop._take_figures({**status, "last_cmd_age_ms": 40.0}, now + 0.02)  # the same seq again
    assert len(loop._rtts_s) == 1
    loop._take_figures({**status, "operator": "someone"}, now)  # not our lease: not our seq
    loop._take_figures({**status, "last_cmd_seq": 8.0}, now)  # a float is not a seq
    loop._take_figures({**status, "last_cmd_seq": True}, now)
    assert len(loop._rtts_s) == 1


def test_the_ack_waits_for_the_bridge_to_have_taken_that_command(loop):
    now = time.monotonic()
    loop._await_ack(12, "drive", None)
    status = {"operator": "app", "last_cmd_seq": 11, "last_cmd_age_ms": 1.0, "mode": "armed"}
    loop._take_figures(status, now + 0.01)
    assert loop._last_ack is None or loop._last_ack["seq"] != 12
    loop._take_figures({**status, "last_cmd_seq": 13}, now + 0.02)
    assert loop._last_ack["seq"] == 12 and loop._pending_ack is None
    loop._await_ack(14, "estop", None)
    loop._take_figures({**status, "last_cmd_seq": 99}, now + 0.03)  # seq: no, mode: estop
    assert loop._pending_ack is not None
    loop._take_figures({**status, "mode": "estop"}, now + 0.04)
    assert loop._last_ack["kind"] == "estop" and loop._pending_ack is None
    view = loop._figures_view()["last_command"]
    assert view["kind"] == "estop" and view["key_to_ack_ms"] == view["app_to_ack_ms"] > 0


def test_a_lapse_read_before_an_arm_is_not_that_arms(loop):
    """The heartbeat thread read the owner silent, then an arm came before it recorded the
    lapse: the new arm's drive stays, and no stale words explain its later stop."""

    def silent_then_armed() -> None:
        loop._arms += 1  # what arm() does meanwhile, on another thread
        return None

    loop.watch_client("ui:1", silent_then_armed)
    loop._owner, loop._lapse, loop._drive = "ui:1", None, (0.2, 0.0)
    assert not loop._owner_alive()
    assert loop._lapse is None and loop._drive == (0.2, 0.0)
    loop.watch_client("ui:1", lambda: None)
    assert not loop._owner_alive()  # no arm meanwhile: the lapse is recorded
    assert loop._lapse["source"] == "ui:1" and loop._drive == (0.0, 0.0)
