"""Units of the remote UI, no sockets: the operator role goes back to a reconnecting tab, stop
reasons read as words, and the remote panel's banner / notices follow the bridge."""

from __future__ import annotations

from web.roles import RECONNECT_GRACE_S, RoleManager
from web.ui import RemoteWatch, diagnostics_markdown, remote_markdown, stop_words


class Clock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def test_a_tab_reconnecting_before_its_old_socket_died_gets_the_role_back():
    clock = Clock()
    roles = RoleManager(clock)
    roles.connect(1)
    assert roles.operator == 1
    clock.now_s += 30.0
    roles.connect(2)  # the same tab, reconnected: its old socket (1) still looks alive
    assert roles.operator == 1
    clock.now_s += RECONNECT_GRACE_S / 2
    roles.disconnect(1)  # ... until its ping times out
    assert roles.operator == 2


def test_an_observer_who_joined_long_before_does_not_get_the_role_unasked():
    clock = Clock()
    roles = RoleManager(clock)
    roles.connect(1)
    clock.now_s += 1.0
    roles.connect(2)
    clock.now_s += RECONNECT_GRACE_S + 1.0
    roles.disconnect(1)
    assert roles.operator is None  # nobody asked, and 2 is no reconnect
    roles.connect(3)
    assert roles.operator == 3  # connecting while free
    roles.connect(4)
    clock.now_s += 0.5
    assert roles.request(4) is False
    roles.release(3)  # a release hands over to the requester, never to a recent joiner
    assert roles.operator == 4


def view(**fields) -> dict:
    base = {
        "robot_id": "krang-01",
        "connected": True,
        "bridge_alive": True,
        "session_open": True,
        "mode": "armed",
        "stop_reason": "",
        "deadman": {"owner": "ui:1", "watched": True, "lapse": None},
    }
    return {**base, **fields}


def test_stop_reasons_in_words():
    lapse = {"source": "ui:1", "gone": True, "age_ms": 40.0}
    lost = view(mode="stopped", stop_reason="watchdog", deadman={"lapse": lapse})
    assert stop_words(lost) == ("stopped: the operator's connection was lost — press Arm to resume")
    told = view(
        mode="stopping",
        stop_reason="deadman",
        deadman={"lapse": {**lapse, "why": "tab was hidden"}},
    )
    assert stop_words(told) == (
        "stopping: the operator's connection was lost (tab was hidden) — press Arm to resume"
    )
    assert "heard nothing from this app" in stop_words(
        view(mode="stopping", stop_reason="watchdog")
    )
    assert stop_words(view(mode="estop", stop_reason="estop", estop_by="observer")) == (
        "estop: e-stop by observer — press Arm to resume"
    )
    assert "restart the bridge" in stop_words(view(mode="fallen", stop_reason="fall"))
    assert stop_words(view(mode="armed")) is None and stop_words(view(mode="idle")) is None
    assert "the operator's connection was lost" in remote_markdown(lost)


def test_the_banner_says_why_and_each_stop_is_notified_once():
    watch = RemoteWatch()
    assert watch.update(view()) == [] and watch.banner(view()) == ""
    lapse = {"source": "ui:1", "gone": False, "age_ms": 10.0}
    stopping = view(mode="stopping", stop_reason="watchdog", deadman={"lapse": lapse})
    stopped = {**stopping, "mode": "stopped"}
    events = watch.update(stopping)
    assert [title for title, _, _ in events] == ["Robot stopped"]
    assert watch.update(stopped) == [], "stopping → stopped is the same stop"
    assert "the operator's connection was lost" in watch.banner(stopped)
    assert watch.update(view()) == []  # re-armed
    assert [t for t, _, _ in watch.update(view(mode="estop", stop_reason="estop"))] == [
        "Robot stopped"
    ]
    down = view(connected=False, session_open=False, bridge_alive=False)
    assert "cannot reach bridge" in watch.banner(down)


def test_remote_figures_are_shown_as_measured_or_not_at_all():
    class Snap:
        t_s, realtime_factor, tick_us_p50, paused, fallen = 1.0, None, None, False, False
        diagnostics, rejected_commands = {}, 0

    text = diagnostics_markdown(Snap())
    assert "**RTF** –" in text and "**tick** – µs" in text
    shown = remote_markdown(view(realtime_factor=0.98, overruns=3, deadline_misses=7, resyncs=0))
    assert "RTF 0.98 · overruns 3 · deadline misses 7 · resyncs 0" in shown
