"""The browser UI (viser): a view of a `SimLoop` that writes commands into its command path.

    handle = start_ui(loop, host="127.0.0.1", port=8080)
    print(handle.url)
    ...
    handle.stop()

Threads. viser runs GUI and gizmo callbacks on its thread pool; they only build a validated
`server.commands` object and call `loop.submit(cmd)` (never blocks) — the same path as the HTTP
API. The loop's publisher thread calls `_on_snapshot`, which only stores the snapshot and wakes
the UI's own render thread: scene poses (≤ `scene_hz`), GUI text and observer sync (10 Hz) and
the live plots (4 Hz) are sent from there, batched with `server.atomic()`, so a slow browser
never delays the loop or the other subscribers.

Scene: shared by every browser (web/scene.py). GUI: built per client (`client.gui`), so that an
observer's controls can be disabled while the operator's stay live (web/roles.py). Values a
client sends are not re-checked by viser against slider bounds (field notes): every command is
built through pydantic and a ValidationError becomes a notification, never an exception.

View (issue 19): the panel is docked right, so the canvas is sized around it; the initial
camera frames the robot and a near goal (web/scene.py `framing_camera`), "Frame robot" (F) and
a robot switch aim each client's camera again; follow mode shifts a camera by the robot's
displacement, but never while its user orbits or drags (it catches up after). Gizmos send
their target once, on release (a goal sent mid-drag moved the robot and the followed camera
under the cursor). Keys: web/keys.py keeps W/A/S/D for teleop and arrow keys for panel inputs
(viser's camera also listens to both). Ctrl+drag on a body: `MousePerturb`, a spring sent as
the API's `Push`. Pushes acting and the PhysicsOverlays (contacts, support line, hands vs
targets) are drawn in the shared scene.

Robot / scenario switch: the Run folder's dropdowns send `LoadScenario`; when the snapshot's
`scene_version` moves on, the render thread rebuilds the robot's scene and gizmos, and every
client's panel (also rebuilt when the controller's task or MPC parameter names change).

Remote robot (`wheelie serve --remote`: the loop has `teleop_status()`, server.remote.RemoteLoop):
a "Remote robot" folder with Arm / Release (operator only) and E-stop (every client, observers
too: safety) calling `loop.arm()`, `loop.release()`, `loop.estop()` — the calls the
/api/teleop router makes, so UI and API share one path. The render thread shows the bridge's
mode, leaseholder, stop reason, command age and rejects at 10 Hz (read live from
`teleop_status()`, not from the last snapshot: a dead bridge sends no snapshots), a banner while
the link is down, while the robot is halted (why, in words: "stopped: the operator's connection
was lost — press Arm to resume") or after a bridge restart ("re-arm"), and notifies every client
once per such event. Sim-only controls (play/pause/reset/step, speed, controller, compare,
robot / scenario, push) are built disabled and without a callback: the bridge owns its clock
and its body.

Teleop: while this client's operator holds a non-zero speed, the render thread re-sends it every
`TELEOP_REFRESH_S` (12.5 Hz): the loop brakes to a stop when a drive is not refreshed within
its timeout (0.5 s), so a closed tab or a lost connection stops the robot.

Deadman (remote): the server pings every browser's websocket every `PING_INTERVAL_S`; the
browser's network stack answers while the page is open, so the answer is the tab's heartbeat.
Each client is registered with the RemoteLoop as its own source (`ui:<client id>`, through
`watch_client` with `client_silence_s`) and every command it gives names that source; when the
owner's tab closes (viser's disconnect callback: `forget_client` first thing) or stops answering
for server.remote.BROWSER_FRESH_S (300 ms), the app stops feeding the bridge and the bridge's
watchdog stops the robot (server/remote.py, "Deadman"). A socket whose ping stays unanswered for
`PING_TIMEOUT_S` is closed, so the role moves on: longer than the deadman's 300 ms, because a
tab that has just loaded its scene can lag that long (seen on the 2-core VM with software GL),
and a socket closed for it would reset the tab's GUI and its role, not only stop the robot.
The pong alone would keep a hidden tab alive (the network stack answers it), so the page also
beats while it is visible (web/liveness.py: a script of ours in viser's page, its own socket):
a tab is alive only while both are fresh, and a hidden one stops the robot at once. The same
script shows a banner when the tab's link to the app is lost.

Access (web/guard.py, `policy`: server.guard.AccessPolicy): every HTTP request and the websocket
handshake must carry a `Host` the UI serves under and no foreign `Origin` (else 403), so a web
page the user opens cannot drive the robot, DNS rebinding included. Off loopback with a token,
the UI needs it: `?token=T` sets an HttpOnly, SameSite=Strict cookie, the websocket needs that
cookie, anything else gets a login page (401).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser
from pydantic import ValidationError
from websockets.protocol import State as WsState

from robots import list_robots, list_scenarios
from server import commands as cmds
from server.guard import AccessPolicy
from web import WebError, presets
from web.guard import UiGate, start_guarded_viser
from web.keys import keys_script
from web.liveness import LIVENESS_PATH, PAGE_SILENCE_MAX_S, PageBeats, page_id, page_script
from web.plots import (
    PLOTS,
    PlotHistory,
    readout_markdown,
    sample_from_diagnostics,
    scales_config,
    uplot_kwargs,
)
from web.roles import RoleManager
from web.scene import (
    GHOST_COLOR,
    PUSH_ARROW_M_PER_N,
    PUSH_COLOR,
    SPRING_COLOR,
    ArrowSet,
    Kinematics,
    Overlays,
    PhysicsOverlays,
    RobotScene,
    add_environment,
    add_goal_marker,
    aim_initial_camera,
    framing_camera,
    goal_gizmo_options,
    matrix_from_wxyz,
    rpy_from_matrix,
    wxyz_from_matrix,
    wxyz_from_yaw,
    yaw_from_wxyz,
)

log = logging.getLogger(__name__)

GUI_PERIOD_S = 0.1
PLOT_PERIOD_S = 0.25
EE_GIZMO_PX = 55.0  # end-effector and gaze handles, screen pixels (smaller than the goal's)
RELEASE_HOLD_S = 0.5  # after a gizmo is let go, the snapshot does not move it for this long
CAMERA_REAIM_M = 0.25
EDIT_HOLD_S = 2.0  # after a client edits a control, the snapshot does not overwrite it for this
TELEOP_DV_MPS, TELEOP_DOMEGA_RADPS = 0.1, 0.2
TELEOP_REFRESH_S = 0.08  # re-send a held drive at 12.5 Hz (the loop's drive timeout is 0.5 s)
TELEOP_TAKEOVER_S = 0.5  # the loop's drive differs this long (API, timeout): stop refreshing
REMOTE_ACTIONS = ("arm", "release", "estop")  # RemoteLoop methods, as /api/teleop calls them
PING_INTERVAL_S = 0.1  # remote UI: websocket keepalive period; the pong is the tab's heartbeat
PING_TIMEOUT_S = 3.0  # unanswered this long: the socket is closed (the deadman acted long before)
HALTED_MODES = ("stopping", "stopped", "estop", "fallen")
STOP_CAUSES = {  # the bridge's stop reasons (docs/protocol.md "Modes and safety rules") in words
    "watchdog": "the bridge heard nothing from this app for 200 ms (app or link stalled)",
    "deadman": "the operator's connection was lost",
    "lease_lost": "the app holding the lease went away (its liveliness token is gone)",
    "released": "the lease was released",
    "io_lost": "the bridge's network process died",
    "overrun": "the bridge's control loop fell behind its deadline",
    "fall": "the robot fell: torques are off",
    "controller_failed": "the controller failed again and again: torques are off",
}
PANEL_WIDTH_PX = 360.0
TORQUE_LIMIT_SHOWN = 0.995  # |τ| / τ_lim from which a link is drawn at its limit
PERTURB_REFRESH_S = 0.05  # a mouse perturbation is re-sent as a push of this (sim) length
PERTURB_STIFFNESS_N_PER_M_PER_KG = 20.0  # spring per kg of robot: Krang, 0.2 m → ~150 N
OVERLAY_TOGGLES = (  # PhysicsOverlays parts: (part, label, hint); shared by every viewer
    ("contacts", "Contacts & forces", "contact points, normal force arrows (all viewers)"),
    ("support", "Support line & CoM", "wheel-axle line on the ground, CoM drop (all viewers)"),
    ("ee_error", "Hands: actual vs target", "end-effector sites against their targets"),
)
CAMERA_ECHO_S = 0.25  # a camera update this soon after our own write is its echo
CAMERA_USER_HOLD_S = 0.6  # after the user's last camera move, follow mode waits this long
CAMERA_LAND_S = 20.0  # the most a framing waits for the page to show it (first scene load)
START_HINT = (
    "**Start here** — drag the green **goal** marker's arrows to send the robot there; "
    "▶ **Play** in *Run*. Keys (operator): **W/S** faster/slower · **A/D** turn · "
    "**X** stop and hold · **G** back to the goal · **F** frame robot. "
    "Mouse: drag to orbit, right-drag to pan, wheel to zoom; **Ctrl+drag** a body to pull it "
    "with a spring (as in MuJoCo's simulate)."
)
NO_SCENARIO = "(none)"
DEFAULT_SCENARIO = "cup-tray"
CONTROLLER_KINDS = ("hierarchical", "decoupled")
DEFAULT_PRESETS_DIR = Path("presets")


class UiPortBusyError(WebError):
    """The UI could not listen on the port asked for (strict_port=True)."""

    def __init__(self, host: str, requested: int, bound: int):
        super().__init__(
            f"the UI port {host}:{requested} is in use (viser would have taken "
            f"{bound}); pass another --ui-port"
        )
        self.host, self.requested, self.bound = host, requested, bound


@dataclass
class UiHandle:
    """A running UI. `url` is what to open in a browser: the port viser actually bound."""

    server: viser.ViserServer
    url: str
    ui: WheelieUi
    port: int = 0
    requested_port: int = 0

    @property
    def moved(self) -> bool:
        """True when the requested port was busy and viser took the next free one."""
        return self.port != self.requested_port

    def stop(self) -> None:
        self.ui.stop()


def start_ui(
    loop: Any,
    host: str = "127.0.0.1",
    port: int = 8080,
    presets_dir: Path | None = None,
    scene_hz: float = 60.0,
    strict_port: bool = False,
    policy: AccessPolicy | None = None,
) -> UiHandle:
    """Serve the UI of `loop` (a `server.loop.SimLoop`) on host:port (no share URL).

    viser moves on to the next free port when `port` is busy: the handle's `url` and `port` say
    where it really listens (a warning is logged). `strict_port=True` raises UiPortBusyError
    instead. port 0: any free port. `policy` says which Host / Origin / token the UI accepts
    (web/guard.py); None: `AccessPolicy.for_bind(host)` (no token). Raises UiGuardError when
    the guard cannot be put in front of viser (the UI is then not served)."""
    policy = policy or AccessPolicy.for_bind(host)
    ui = WheelieUi(loop, host, port, presets_dir or DEFAULT_PRESETS_DIR, scene_hz, policy)
    bound = int(ui.server.get_port())
    if port and bound != port:
        if strict_port:
            ui.server.stop()
            raise UiPortBusyError(host, port, bound)
        log.warning("UI port %s:%d is in use; the UI listens on %d instead", host, port, bound)
    ui.start()
    shown = f"[{host}]" if ":" in host else host
    return UiHandle(ui.server, f"http://{shown}:{bound}", ui, bound, port)


def client_source(client_id: int) -> str:
    """A browser tab's name as a command source of the RemoteLoop (its deadman)."""
    return f"ui:{client_id}"


def _fmt(value: Any, spec: str = ".3g") -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float):
        return format(value, spec)
    return str(value)


def diagnostics_markdown(snap: Any) -> str:
    """The Diagnostics folder: QP, limits, residuals, MPC, rate, fall / cup state."""
    d = snap.diagnostics or {}
    cup = getattr(snap, "cup_on_tray", None)
    cup = d.get("cup_on_tray") if cup is None else cup
    timeouts = getattr(snap, "drive_timeouts", 0)
    residuals = d.get("task_residuals") or {}
    res_lines = "".join(f"| {k} | {_fmt(v)} |\n" for k, v in sorted(residuals.items()))
    active = d.get("active_limits") or []
    binding = d.get("limits_binding") or []
    lines = [
        f"**t** {snap.t_s:.3f} s · **RTF** {_fmt(snap.realtime_factor, '.2f')} · "
        f"**tick** {_fmt(snap.tick_us_p50, '.0f')} µs · "
        f"{'**paused**' if snap.paused else 'running'}",
        f"**robot** {getattr(snap, 'robot', '?')} · **scenario** "
        f"{getattr(snap, 'scenario', None) or NO_SCENARIO} · "
        f"**controller** {getattr(snap, 'controller_kind', '?')}"
        + (" · compare on" if getattr(snap, "compare", False) else ""),
        f"**QP** {_fmt(d.get('qp_status'))} · iter {_fmt(d.get('qp_iter'))} · "
        f"{_fmt(d.get('qp_solve_us'), '.0f')} µs",
        f"**MPC** cost {_fmt(d.get('mpc_cost'))} · {_fmt(d.get('mpc_solve_ms'), '.2f')} ms",
        f"**torque limits active** {', '.join(map(str, active)) if active else 'none'}",
        f"**physical limits binding** {', '.join(map(str, binding)) if binding else 'none'}",
        f"**fallen** {'**YES**' if snap.fallen else 'no'} · **cup on tray** {_fmt(cup)}",
        f"**drive timeouts** {timeouts}"
        + (" (teleop not refreshed: braked to a stop)" if timeouts else ""),
        f"**commands** rejected {snap.rejected_commands}"
        + (f" — last: {snap.last_rejection}" if getattr(snap, "last_rejection", None) else ""),
    ]
    if d.get("controller_error"):
        lines.append(f"**controller error** {d['controller_error']}")
    text = "  \n".join(lines)
    if res_lines:
        text += "\n\n| task | residual |\n|---|---|\n" + res_lines
    return text


def remote_markdown(view: dict[str, Any]) -> str:
    """The Remote robot folder's live text, from `RemoteLoop.teleop_status()`."""
    rejected = view.get("rejected") or {}
    by_reason = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items()) if v)
    leaseholder = view.get("operator")
    deadman = view.get("deadman") or {}
    lines = [
        f"**{view.get('robot_id', '?')}** · mode **{_fmt(view.get('mode'))}** · "
        f"{'connected' if view.get('connected') else '**not connected**'}",
        f"**leaseholder** {_fmt(leaseholder)}"
        + (" (this app)" if view.get("we_hold_lease") else "")
        + f" · app operator {_fmt(view.get('app_operator'))}",
        f"**stop reason** {_fmt(view.get('stop_reason'))}"
        + (f" — {words}" if (words := stop_words(view)) else ""),
        f"**commanded by** {_fmt(deadman.get('owner'))}"
        + (
            f" · silent {_fmt(deadman.get('silence_ms'), '.0f')} ms "
            f"(stops past {_fmt(deadman.get('fresh_ms'), '.0f')})"
            if deadman.get("watched")
            else ""
        )
        + f" · drive timeouts {_fmt(view.get('drive_timeouts', 0))}",
        f"**bridge loop** RTF {_fmt(view.get('realtime_factor'), '.2f')} · "
        f"overruns {_fmt(view.get('overruns'))} · deadline misses "
        f"{_fmt(view.get('deadline_misses'))} · resyncs {_fmt(view.get('resyncs'))}",
        f"**last command** {_fmt(view.get('last_cmd_age_ms'), '.0f')} ms ago · "
        f"**status age** {_fmt(view.get('status_age_ms'), '.0f')} ms",
        link_words(view.get("link") or {}),
        f"**rejected** bridge {_fmt(view.get('rejected_total', 0))}"
        + (f" ({by_reason})" if by_reason else "")
        + f" · app {_fmt(view.get('local_rejected', 0))}",
        f"**bridge restarts** {_fmt(view.get('bridge_restarts', 0))} · boot "
        f"{_fmt(view.get('boot_id'))}",
    ]
    return "  \n".join(lines)


def link_words(link: dict[str, Any]) -> str:
    """The round trip app↔bridge and the ack of the operator's last command (server/remote.py
    "Figures"), one line."""
    text = (
        f"**round trip** app↔bridge {_fmt(link.get('rtt_ms'), '.0f')} ms "
        f"(median {_fmt(link.get('rtt_p50_ms'), '.0f')}, max {_fmt(link.get('rtt_max_ms'), '.0f')}"
        f" of {_fmt(link.get('rtt_samples', 0))})"
    )
    last = link.get("last_command")
    if last is not None:
        text += (
            f" · **operator's last command** {last['kind']}: key→bridge ack "
            f"≈ {_fmt(last.get('key_to_ack_ms'), '.0f')} ms (app→ack "
            f"{_fmt(last.get('app_to_ack_ms'), '.0f')}, "
            f"tab ping {_fmt(last.get('link_rtt_ms'), '.0f')})"
        )
    if link.get("unacked_ms") is not None:
        text += f" · **not yet acknowledged** for {link['unacked_ms']:.0f} ms"
    return text


def stop_words(view: dict[str, Any]) -> str | None:
    """Why the remote robot is halted and what brings it back, in words; None unless halted."""
    mode = view.get("mode")
    if mode not in HALTED_MODES:
        return None
    reason = view.get("stop_reason") or ""
    lapse = (view.get("deadman") or {}).get("lapse")
    if reason in ("deadman", "watchdog") and lapse is not None:
        why = lapse.get("why")
        cause = "the operator's connection was lost" + (f" ({why})" if why else "")
    elif reason == "estop":
        by = view.get("estop_by")
        cause = "e-stop" + (f" by {by}" if by else "")
    else:
        cause = STOP_CAUSES.get(reason, reason or "no reason given")
    action = "reset the twin or restart the bridge" if mode == "fallen" else "press Arm to resume"
    return f"{mode}: {cause} — {action}"


@dataclass
class RemoteWatch:
    """What the render thread remembers of the bridge between frames: the link (up / down)
    and its restarts, to notify each event once and to keep the "re-arm" banner until the
    app holds the lease again."""

    connected: bool | None = None
    restarts: int = 0
    rearm_needed: bool = False
    stop_shown: str | None = None  # the halted state last notified (its words)

    def update(self, view: dict[str, Any]) -> list[tuple[str, str, str]]:
        """The notifications (title, body, color) this view's changes call for."""
        events = []
        connected, restarts = bool(view.get("connected")), int(view.get("bridge_restarts", 0))
        if restarts > self.restarts:
            self.rearm_needed = True
            events.append(
                (
                    "Bridge restarted: re-arm",
                    f"bridge {view.get('robot_id')!r} restarted (boot "
                    f"{view.get('boot_id')}); it is idle until you arm it again",
                    "yellow",
                )
            )
        if connected is False and self.connected is not False:
            events.append(("Bridge not connected", _link_problem(view), "red"))
        words = stop_words(view) if connected else None
        if words is not None and _stop_key(words) != _stop_key(self.stop_shown):
            events.append(("Robot stopped", words, "red"))
        if connected:
            self.stop_shown = words
        if view.get("mode") == "armed" and view.get("we_hold_lease"):
            self.rearm_needed = False
        self.connected, self.restarts = connected, restarts
        return events

    def banner(self, view: dict[str, Any]) -> str:
        if not view.get("connected"):
            return f"⚠️ **Bridge not connected** — {_link_problem(view)}"
        words = stop_words(view)
        if words is not None:
            return f"⛔ **{words}**"
        if self.rearm_needed:
            return "⚠️ **Bridge restarted: re-arm** — it came back idle; press Arm to drive."
        return ""


def _stop_key(words: str | None) -> str | None:
    """Halted states differ by cause, not by stopping → stopped (one notice per stop)."""
    if words is None:
        return None
    mode, _, rest = words.partition(": ")
    return rest if mode in ("stopping", "stopped") else words


def _link_problem(view: dict[str, Any]) -> str:
    if view.get("session_open") is False:
        return (
            f"the app cannot reach bridge {view.get('robot_id')!r} (or its router) yet; "
            "retrying every second"
        )
    if not view.get("bridge_alive"):
        return f"no liveliness token from bridge {view.get('robot_id')!r}"
    age = view.get("status_age_ms")
    return "no status yet" if age is None else f"last status {age:.0f} ms ago"


class WheelieUi:
    """Owns the viser server, the shared scene, the gizmos, the roles and the client panels."""

    def __init__(
        self,
        loop: Any,
        host: str,
        port: int,
        presets_dir: Path,
        scene_hz: float,
        policy: AccessPolicy | None = None,
    ):
        self.loop = loop
        self.robot = loop.robot
        self.presets_dir = Path(presets_dir)
        self.remote = hasattr(loop, "teleop_status")  # a server.remote.RemoteLoop
        self.deadman = self.remote and hasattr(loop, "watch_client")  # per-client sources
        self.remote_watch = RemoteWatch()
        self.scene_period_s = 1.0 / scene_hz
        self.policy = policy or AccessPolicy.for_bind(host)
        pings = {"ping_interval": PING_INTERVAL_S, "ping_timeout": PING_TIMEOUT_S}
        self.page_beats = PageBeats() if self.deadman else None  # tabs' visible heartbeats
        self.server = start_guarded_viser(
            UiGate(self.policy),
            websocket_options=pings if self.remote else None,
            page_script=page_script() if self.page_beats else None,
            sockets={LIVENESS_PATH: self.page_beats.handler} if self.page_beats else None,
            host=host,
            port=port,
            label="Wheelie",
            verbose=False,
        )
        if self.deadman and self._live_connections() is None:
            self.server.stop()
            raise WebError(
                f"viser {viser.__version__} no longer exposes its client connections "
                "(_websock_server._live_connections): the remote UI cannot watch its tabs' "
                "heartbeats (web/ui.py client_silence_s); not served"
            )
        self.server.gui.configure_theme(
            control_layout="floating",
            control_width="large",
            show_share_button=False,
            brand_color=(40, 120, 230),
            titlebar_content=None,
        )
        # Docked, the panel takes its column and the canvas is sized to the rest (floating, it
        # covered the right quarter of the view, gizmos included); the dock collapses to a rail.
        main_panel = getattr(self.server.gui, "main_panel", None)
        if main_panel is not None:
            main_panel.dock_right()
            main_panel.set_width(PANEL_WIDTH_PX)
        self._latest = loop.snapshot()
        self.scene_version = getattr(self._latest, "scene_version", 0)
        self.overlay_shown = {"contacts": False, "support": True, "ee_error": True}
        self._build_robot_views()
        self.kin.update(self._latest.qpos)
        add_environment(self.server, self.kin.com_world_m())
        aim_initial_camera(self.server, self.kin.com_world_m(), goal_xy(self._latest))
        self.overlays = Overlays(self.server.scene)
        self.push_arrows = ArrowSet(self.server.scene, "/overlay/pushes", PUSH_COLOR, 0.025)
        self.spring_line = ArrowSet(self.server.scene, "/overlay/spring", SPRING_COLOR, 0.012)
        self.history = PlotHistory()
        self.roles = RoleManager()
        self.roles.on_change(self._on_role_change)
        self.panels: dict[int, ClientPanel] = {}
        self._panels_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._render_loop, name="web-render", daemon=True)
        self._unsubscribe: Callable[[], None] | None = None
        self._last_rejected = self._latest.rejected_commands
        self.render_cpu_s = 0.0
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    def _build_robot_views(self) -> None:
        """Kinematics, robot + ghost scene and gizmos of `self.robot` (again after a switch)."""
        self.kin = Kinematics(self.robot)
        self.ghost_kin = Kinematics(self.robot)
        # The initial camera is re-aimed as the robot travels (new clients see it); each
        # client's camera then follows the robot from there (ClientPanel._follow_robot).
        self.camera_aim_xy_m = self.kin.base_ground_xy_m()
        self.robot_scene = RobotScene(self.server.scene, self.kin, "/robot")
        self.ghost_scene = RobotScene(
            self.server.scene, self.ghost_kin, "/ghost", color=GHOST_COLOR, opacity=0.35
        )
        self.ghost_scene.set_visible(False)
        self.gizmos = Gizmos(self)
        self.perturb = MousePerturb(self)
        self.physics = PhysicsOverlays(self.server.scene, self.kin)
        for part, shown in getattr(self, "overlay_shown", {}).items():
            self.physics.set_visible(part, shown)

    def _rebuild_for_new_robot(self, snap: Any) -> bool:
        """The loop switched robot / scenario: rebuild scene, gizmos and every panel. False
        while the loop's robot does not match the snapshot yet (try again next frame)."""
        robot = self.loop.robot
        if robot.mj_model.nq != len(snap.qpos):
            return False
        with self.server.atomic():
            self.robot_scene.remove()
            self.ghost_scene.remove()
            self.gizmos.remove()
            self.physics.remove()
            self.robot = robot
            self._build_robot_views()
        self.scene_version = snap.scene_version
        self.history.clear()
        self.kin.update(snap.qpos)
        aim_initial_camera(self.server, self.kin.com_world_m(), goal_xy(snap))
        for panel in self._panel_list():
            self._rebuild_panel(panel, snap)
        for panel in self._panel_list():
            panel.frame_robot()  # another robot, another place: every view starts on it
        return True

    def _rebuild_panel(self, panel: ClientPanel, snap: Any) -> None:
        """A fresh GUI for one client (another robot, or another controller's parameters)."""
        panel.closed = True
        client = panel.client
        client.gui.reset()
        new = ClientPanel(self, client, snap)
        new.camera_anchor_xy = panel.camera_anchor_xy
        with self._panels_lock:
            if self.panels.get(client.client_id) is panel:
                self.panels[client.client_id] = new
        new.set_operator(self.roles.is_operator(client.client_id))

    # --- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        self._unsubscribe = self.loop.subscribe(self._on_snapshot)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._unsubscribe is not None:
            self._unsubscribe()
        self._thread.join(5.0)
        self.server.stop()

    def _on_snapshot(self, snap: Any) -> None:
        self._latest = snap  # publisher thread: store and wake, nothing more
        self._wake.set()

    # --- clients and roles --------------------------------------------------------------
    def _on_connect(self, client: viser.ClientHandle) -> None:
        client_id = client.client_id
        if self.deadman:
            source = client_source(client_id)
            self.loop.watch_client(
                source,
                lambda: self.client_silence_s(client_id),
                why=lambda: self.client_silence_why(client_id),
                rtt_s=lambda: self.client_rtt_s(client_id),
            )
        panel = ClientPanel(self, client, self._latest)
        # The camera this first report carries may be viser's default, not initial_camera: the
        # page reports 50 ms after its socket opens, and applies the replayed initial camera
        # only when its render loop drains the scene (seconds with software GL), if ever.
        # Follow mode would then shift that default with the robot. Written here, the view is
        # the framed one whatever the page reported.
        panel.frame_robot(from_default_side=True)
        with self._panels_lock:
            self.panels[client.client_id] = panel
        self.roles.connect(client.client_id)
        panel.set_operator(self.roles.is_operator(client.client_id))

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        if self.deadman:  # first: the tab that commanded is gone, the robot must not wait
            self.loop.forget_client(client_source(client.client_id))
        with self._panels_lock:
            panel = self.panels.pop(client.client_id, None)
        if panel is not None:
            panel.closed = True
        self.gizmos.forget_client(client.client_id)
        self.perturb.forget_client(client.client_id)
        self.roles.disconnect(client.client_id)

    def _on_role_change(self, old: int | None, new: int | None) -> None:
        for panel in self._panel_list():
            panel.set_operator(panel.client_id == new)
            if panel.client_id == new and old is not None:
                panel.notify("Operator", "You now hold the operator role.", "green")

    def _panel_list(self) -> list[ClientPanel]:
        with self._panels_lock:
            return [p for p in self.panels.values() if not p.closed]

    def client_ids(self) -> list[int]:
        with self._panels_lock:
            return sorted(self.panels)

    # --- the tabs' heartbeats (remote deadman) ---------------------------------------------
    def _live_connections(self) -> dict[int, Any] | None:
        """viser's websocket connection of each live client (viser 1.1.1 internals)."""
        live = getattr(getattr(self.server, "_websock_server", None), "_live_connections", None)
        return live if isinstance(live, dict) else None

    def client_silence_s(self, client_id: int) -> float | None:
        """At most how long ago this client's browser answered a keepalive ping AND its page
        said it is visible [s]; None once its socket is closed (tab closed, browser killed) or
        not open, or while its page is hidden or has not said it is visible for
        PAGE_SILENCE_MAX_S (web/liveness.py). The
        browser answers pings while the page's socket lives; websockets keeps each ping's
        send time in `pending_pings` until its pong, and pings every PING_INTERVAL_S, so the
        pong's silence is bounded by the oldest unanswered ping's wait plus one interval."""
        connection = (self._live_connections() or {}).get(client_id)
        if connection is None or connection.state is not WsState.OPEN:
            return None
        sent_s = [sent for _, sent in list(connection.pending_pings.values())]
        waited_s = time.monotonic() - min(sent_s) if sent_s else 0.0
        pong_silence_s = waited_s + PING_INTERVAL_S
        if self.page_beats is None:
            return pong_silence_s
        page_silence_s = self.page_beats.silence_s(page_id(connection.request.path))
        if page_silence_s is None or page_silence_s > PAGE_SILENCE_MAX_S:
            return None  # hidden, or its page has stopped saying it is visible
        return pong_silence_s

    def client_rtt_s(self, client_id: int) -> float | None:
        """The round trip of this client's websocket [s]: websockets times each ping to its
        pong (`latency`, 0 before the first); None when not measured or not open."""
        connection = (self._live_connections() or {}).get(client_id)
        if connection is None or connection.state is not WsState.OPEN:
            return None
        latency_s = getattr(connection, "latency", None)
        return float(latency_s) if isinstance(latency_s, int | float) and latency_s > 0 else None

    def client_silence_why(self, client_id: int) -> str:
        """Why `client_silence_s` says the tab is not a live operator, in words."""
        connection = (self._live_connections() or {}).get(client_id)
        if connection is None or connection.state is not WsState.OPEN:
            return "tab's connection closed"
        from server.remote import BROWSER_FRESH_S  # remote mode only: zenoh is loaded there

        silence_s = self.client_silence_s(client_id)
        if silence_s is not None and silence_s <= BROWSER_FRESH_S:
            return "tab is alive"
        if self.page_beats is not None:
            page = page_id(connection.request.path)
            page_s = self.page_beats.silence_s(page)
            if page_s is None or page_s > PAGE_SILENCE_MAX_S:
                return self.page_beats.why_silent(page)
        return "tab stopped answering its pings"

    def loop_submit(self, client_id: int | None, cmd: Any) -> None:
        """Hand `cmd` to the loop, naming the client as its source where the loop watches
        sources (a RemoteLoop: the deadman)."""
        if self.deadman and client_id is not None:
            self.loop.submit(cmd, source=client_source(client_id))
        else:
            self.loop.submit(cmd)

    # --- the command path ----------------------------------------------------------------
    def submit(self, client_id: int | None, build: Callable[[], Any]) -> bool:
        """Build a command (pydantic validates) and hand it to the loop; operator only."""
        panel = self.panels.get(client_id) if client_id is not None else None
        if not self.roles.is_operator(client_id):
            if panel is not None:
                panel.notify("Read-only", "Request the operator role to control the robot.")
            return False
        try:
            cmd = build()
        except ValidationError as exc:
            if panel is not None:
                panel.notify("Command rejected", cmds.describe_error(exc), "red")
            return False
        except (TypeError, ValueError) as exc:
            if panel is not None:
                panel.notify("Command rejected", str(exc), "red")
            return False
        self.loop_submit(client_id, cmd)
        return True

    def remote_action(self, client_id: int | None, action: str) -> bool:
        """Arm / Release (operator only) or E-stop (anyone: safety) on the remote bridge, by
        the RemoteLoop calls server.api_teleop makes. Every panel drops its held drive: an
        e-stop must not be undone by a refresh, and an arm starts from a hold."""
        if action not in REMOTE_ACTIONS or not self.remote:
            raise WebError(f"no remote action {action!r} (remote loop: {self.remote})")
        panel = self.panels.get(client_id) if client_id is not None else None
        if action != "estop" and not self.roles.is_operator(client_id):
            if panel is not None:
                panel.notify("Read-only", f"Request the operator role to {action}.")
            return False
        for other in self._panel_list():
            other.hold_drive()
        # estop is sent even when the bridge looks gone; arm is refused then (as the API's 503)
        if action == "arm" and self.deadman:
            refusal = self.loop.arm(source=client_source(client_id))  # this tab owns the motion
        else:
            refusal = getattr(self.loop, action)()  # arm's reason, or None (estop, release)
        if refusal is not None:
            if panel is not None:
                panel.notify("Not armed", refusal, "red")
            return False
        log.info("remote %s from UI client %s", action, client_id)
        if action == "estop":
            for other in self._panel_list():
                if other.client_id != client_id:
                    other.notify("E-stop", f"client {client_id} pressed E-stop", "red")
        return True

    # --- rendering ------------------------------------------------------------------------
    def _render_loop(self) -> None:
        last_seq, last_gui, last_plot, last_teleop = None, 0.0, 0.0, 0.0
        last_perturb = 0.0
        while not self._stop.is_set():
            self._wake.wait(GUI_PERIOD_S)  # a dead bridge sends no snapshots: still 10 Hz
            self._wake.clear()
            t0 = time.perf_counter()
            self.render_cpu_s = time.thread_time()  # CPU this thread used (for benchmarks)
            snap = self._latest
            try:
                if snap.seq != last_seq:
                    last_seq = snap.seq
                    self._render_scene(snap)
                if t0 - last_gui >= GUI_PERIOD_S:
                    last_gui = t0
                    self._render_gui(snap)
                if t0 - last_plot >= PLOT_PERIOD_S:
                    last_plot = t0
                    self._render_plots()
                if t0 - last_teleop >= TELEOP_REFRESH_S:
                    last_teleop = t0
                    self._refresh_teleop()
                if t0 - last_perturb >= PERTURB_REFRESH_S:
                    last_perturb = t0
                    self.perturb.refresh(snap)
            except Exception:  # noqa: BLE001 — the view must survive anything a snapshot holds
                log.exception("web render failed at t=%s", getattr(snap, "t_s", "?"))
            self._stop.wait(max(0.0, self.scene_period_s - (time.perf_counter() - t0)))

    def _render_scene(self, snap: Any) -> None:
        if getattr(
            snap, "scene_version", 0
        ) != self.scene_version and not self._rebuild_for_new_robot(snap):
            return
        self.kin.update(snap.qpos)
        diag = snap.diagnostics or {}
        self.history.append(snap.t_s, self._plot_sample(snap, diag))
        com = getattr(snap, "com_world_m", None)
        com = self.kin.com_world_m() if com is None else np.asarray(com, dtype=float)
        plan_xy = getattr(snap, "plan_xy", None)
        mpc_xy = getattr(snap, "mpc_pred_xy", None)
        with self.server.atomic():
            self.robot_scene.update()
            self.overlays.update(
                com,
                diag.get("ddp_plan_xy") if plan_xy is None else plan_xy,
                diag.get("mpc_pred_xy") if mpc_xy is None else mpc_xy,
            )
            if snap.ghost_qpos is not None:
                self.ghost_kin.update(snap.ghost_qpos)
                self.ghost_scene.update()
                self.ghost_scene.set_visible(True)
            else:
                self.ghost_scene.set_visible(False)
            self.gizmos.refresh(snap)
            self.push_arrows.set(self._push_arrows(snap))
            self.spring_line.set(self.perturb.spring())
            self.physics.update(snap, com, [h.position for h in self.gizmos.ee.values()])
            self.robot_scene.highlight(self._bodies_at_torque_limit(snap))

    def _bodies_at_torque_limit(self, snap: Any) -> set[int]:
        """The links driven by an actuator whose last torque is at its limit (|τ| ≥ 99.5 %
        of τ_lim), from the snapshot's torques: any controller, the same rule everywhere."""
        tau, limits = getattr(snap, "tau_nm", None), getattr(snap, "tau_limit_nm", None)
        model = self.robot.mj_model
        if tau is None or limits is None or np.shape(tau) != (model.nu,):
            return set()
        at_limit = np.abs(np.asarray(tau)) >= TORQUE_LIMIT_SHOWN * np.asarray(limits)
        return {int(model.jnt_bodyid[model.actuator_trnid[i, 0]]) for i in np.flatnonzero(at_limit)}

    def set_overlay(self, part: str, shown: bool) -> None:
        """Show / hide one of PhysicsOverlays.PARTS (the scene is shared: for every viewer)."""
        self.overlay_shown[part] = bool(shown)
        with self.server.atomic():
            self.physics.set_visible(part, shown)

    def _push_arrows(self, snap: Any) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each push acting now (scenario, API, panel, mouse) as an arrow into its body's CoM,
        PUSH_ARROW_M_PER_N long per newton."""
        arrows = []
        for body, force in getattr(snap, "pushes_world_n", None) or ():
            try:
                com = self.kin.data.xipos[self.kin.body_id(body)]
            except KeyError:
                continue
            arrows.append((com - PUSH_ARROW_M_PER_N * np.asarray(force), com.copy()))
        return arrows

    def _plot_sample(self, snap: Any, diag: dict) -> dict[str, float | None]:
        """The plots' channels: the snapshot's views (x, plan x, torques vs limits) first, the
        controller's diagnostics where a loop has no such view, the state last."""
        tau = getattr(snap, "tau_nm", None)
        limits = getattr(snap, "tau_limit_nm", None)
        limits = self.robot.torque_limits_nm if limits is None else np.asarray(limits)
        sample = sample_from_diagnostics(
            diag if tau is None else {**diag, "tau": tau}, limits, self.gizmos.wheel_idx
        )
        # world x for both (the path coordinate x_m of a spatial WIPM is not world x); where
        # the loop has no WIPM view, the controller's own pair, else the state's x alone
        if getattr(snap, "x_world_m", None) is not None:
            sample["x"] = float(snap.x_world_m)
            sample["x_plan"] = getattr(snap, "x_plan_world_m", None)
        if sample.get("x") is None:
            sample["x"] = float(self.kin.base_ground_xy_m()[0])
            sample["x_plan"] = None
        if sample.get("xdot") is None and len(snap.qvel) == self.robot.mj_model.nv:
            sample["xdot"] = self.kin.forward_speed_mps(snap.qvel)
        return sample

    def _refresh_teleop(self) -> None:
        """Re-send the operator's held drive (the loop's drive timeout stops a stale one)."""
        for panel in self._panel_list():
            panel.refresh_drive()

    def _render_gui(self, snap: Any) -> None:
        self._reaim_initial_camera()
        text = diagnostics_markdown(snap)
        rejected_now = snap.rejected_commands > self._last_rejected
        self._last_rejected = snap.rejected_commands
        remote = self._remote_view()
        for panel in self._panel_list():
            if panel.layout_key != layout_key(snap) or panel.failed:
                self._rebuild_panel(panel, snap)
                continue
            try:
                panel.update(snap, text)
                if remote is not None:
                    panel.update_remote(*remote)
                if rejected_now and self.roles.is_operator(panel.client_id):
                    panel.notify("Command rejected by the loop", str(snap.last_rejection), "red")
            except Exception:  # noqa: BLE001 — one panel's failure must not stop the others
                self._panel_failed(panel, "update")

    def _remote_view(self) -> tuple[str, str, list[tuple[str, str, str]]] | None:
        """(status text, banner, new notifications) of the remote bridge; None for a sim."""
        if not self.remote:
            return None
        view = self.loop.teleop_status()
        events = self.remote_watch.update(view)
        return remote_markdown(view), self.remote_watch.banner(view), events

    def _reaim_initial_camera(self) -> None:
        base_xy = self.kin.base_ground_xy_m()
        if np.linalg.norm(base_xy - self.camera_aim_xy_m) > CAMERA_REAIM_M:
            self.camera_aim_xy_m = base_xy
            aim_initial_camera(self.server, self.kin.com_world_m(), goal_xy(self._latest))

    def _render_plots(self) -> None:
        if len(self.history) == 0:
            return
        data = {spec.key: self.history.data(spec) for spec in PLOTS}
        for panel in self._panel_list():
            try:
                panel.update_plots(data)
            except Exception:  # noqa: BLE001
                self._panel_failed(panel, "plot update")

    def _panel_failed(self, panel: ClientPanel, what: str) -> None:
        """A panel's update raised. A client that just left is not news (its panel goes with
        it). Anything else is a bug that used to freeze the panel silently: logged at WARNING
        with its traceback, and the panel is rebuilt at the next GUI update, from the loop's
        state, so it recovers whatever was left half-set."""
        if panel.closed or panel.client_id not in self.server.get_clients():
            log.debug("panel %s %s failed (client gone)", panel.client_id, what, exc_info=True)
            return
        panel.failed = True
        log.warning(
            "panel of client %s: %s failed; rebuilding it", panel.client_id, what, exc_info=True
        )


class Gizmos:
    """Shared transform controls: ground goal, end-effector targets, gaze point.

    Poses follow the snapshot's targets except while some client drags them. Updates from a
    client that is not the operator are answered by snapping the gizmo back."""

    def __init__(self, ui: WheelieUi):
        self.ui = ui
        robot = ui.robot
        scene = ui.server.scene
        self.wheel_idx = [i for i, n in enumerate(robot.actuator_names) if n in robot.wheel_joints]
        self._dragging: dict[str, set[int]] = {}
        self._released_s: dict[str, float] = {}
        self._goal_yaw_shown = 0.0
        self.root = scene.add_frame("/gizmo", show_axes=False)  # remove() takes every gizmo
        goal_options = goal_gizmo_options(robot.planar)
        self.goal_px = float(goal_options["scale"])  # the handles' length on screen
        self.goal = scene.add_transform_controls("/gizmo/goal", **goal_options)
        add_goal_marker(scene, "/gizmo/goal")
        self._wire(self.goal, "goal", self._on_goal)
        self.ee: dict[str, viser.TransformControlsHandle] = {}
        for name, site in robot.frames.get("end_effectors", {}).items():
            handle = scene.add_transform_controls(
                f"/gizmo/ee_{name}",
                fixed=True,
                scale=EE_GIZMO_PX,
                line_width=2.0,
                disable_sliders=True,  # arrows and rings are enough at the hand; planes crowd it
                opacity=0.85,
            )
            scene.add_icosphere(f"/gizmo/ee_{name}/dot", radius=0.025, color=(230, 60, 60))
            self.ee[name] = handle
            self._wire(handle, f"ee_{name}", self._ee_callback(name, site))
        self.gaze: viser.TransformControlsHandle | None = None
        if robot.frames.get("gaze_site"):
            self.gaze = scene.add_transform_controls(
                "/gizmo/gaze",
                fixed=True,
                scale=EE_GIZMO_PX,
                disable_rotations=True,
                disable_sliders=True,
                opacity=0.85,
            )
            scene.add_icosphere("/gizmo/gaze/dot", radius=0.04, color=(40, 80, 230))
            self._wire(self.gaze, "gaze", self._on_gaze)

    def remove(self) -> None:
        self.root.remove()
        self.ee, self.gaze, self._dragging, self._released_s = {}, None, {}, {}

    # --- drag bookkeeping ---------------------------------------------------------------
    def _wire(self, handle, key: str, on_pose: Callable[[Any], None]) -> None:
        """One callback for the drag phases: start / update / end (viser's `event.phase`)."""
        self._dragging[key] = set()

        # async: viser awaits it on its event loop, so start / update / end run in the order
        # the browser sent them (sync callbacks go to a thread pool, where a late update could
        # overtake the end). The work is short: a pydantic model and a non-blocking submit.
        async def on_event(event) -> None:
            if event.phase == "start":
                if event.client_id is not None:
                    self._dragging[key].add(event.client_id)
                return
            on_pose(event)
            if event.phase == "end":
                self._dragging[key].discard(event.client_id)
                # the loop applies the command within a tick or two: until then the snapshot
                # still has the old target, which would snap the gizmo back for a frame
                self._released_s[key] = time.perf_counter()

        handle.on_update(on_event)

    def forget_client(self, client_id: int) -> None:
        """A client that leaves mid-drag never sends drag-end: drop its drags here."""
        for clients in self._dragging.values():
            clients.discard(client_id)

    def _dragged(self, key: str) -> bool:
        released_s = self._released_s.get(key, -1e9)
        return bool(self._dragging.get(key)) or time.perf_counter() - released_s < RELEASE_HOLD_S

    def dragged_by(self, client_id: int) -> bool:
        """This client holds some gizmo: its camera must not move under the cursor."""
        return any(client_id in clients for clients in list(self._dragging.values()))

    def _allowed(self, event) -> bool:
        if self.ui.roles.is_operator(event.client_id):
            return True
        self.forget_client(event.client_id)  # observers' drags never pin a gizmo
        self.refresh(self.ui._latest)
        panel = self.ui.panels.get(event.client_id)
        if panel is not None:
            panel.notify("Read-only", "Request the operator role to move targets.")
        return False

    # --- gizmo → command ------------------------------------------------------------------
    def _on_goal(self, event) -> None:
        """The goal is sent once, where the user lets go: a goal sent while dragging moved the
        robot, the camera following it, and so the point under the cursor (the goal chased
        the cursor). An update outside a drag (a client that sends no drag phases) is sent."""
        if event.client_id is None or not self._allowed(event):
            return
        if event.phase == "update" and event.client_id in self._dragging["goal"]:
            return
        pos = event.target.position
        heading = self._goal_heading(event.target.wxyz)
        self.ui.submit(
            event.client_id,
            lambda: cmds.SetGoal(
                x=float(pos[0]), y=0.0 if self.ui.robot.planar else float(pos[1]), heading=heading
            ),
        )

    def _goal_heading(self, wxyz) -> float | None:
        """The goal's heading: the gizmo's yaw once the user has turned it; else the current
        goal's (None: keep the heading, planar WIPM planning)."""
        if self.ui.robot.planar:
            return None
        yaw = yaw_from_wxyz(wxyz)
        goal = (self.ui._latest.targets or {}).get("goal") or {}
        if abs(yaw - self._goal_yaw_shown) < 1e-3:
            return goal.get("heading")
        return yaw

    def _ee_callback(self, name: str, site: str) -> Callable[[Any], None]:
        def on_pose(event) -> None:
            if event.client_id is None or not self._allowed(event):
                return
            frame = self.ui.kin.heading_frame()
            p_h, r_h = frame.to_heading(event.target.position, matrix_from_wxyz(event.target.wxyz))
            rpy = rpy_from_matrix(r_h)
            self.ui.submit(
                event.client_id,
                lambda: cmds.SetEeTarget(name=name, position=tuple(float(c) for c in p_h), rpy=rpy),
            )

        return on_pose

    def _on_gaze(self, event) -> None:
        if event.client_id is None or not self._allowed(event):
            return
        point = tuple(float(c) for c in event.target.position)
        self.ui.submit(event.client_id, lambda: cmds.SetGaze(point=point))

    # --- snapshot → gizmo pose --------------------------------------------------------------
    def refresh(self, snap: Any) -> None:
        targets = snap.targets or {}
        kin = self.ui.kin
        frame = kin.heading_frame()
        if not self._dragged("goal"):
            goal = targets.get("goal")
            if goal is not None:
                pos = (goal["x"], goal.get("y", 0.0), 0.0)
                yaw = goal["heading"] if goal.get("heading") is not None else frame.heading_rad
            else:
                pos, yaw = (frame.origin_world_m[0], frame.origin_world_m[1], 0.0), 0.0
            self._goal_yaw_shown = float(yaw)
            _set_pose(self.goal, pos, wxyz_from_yaw(yaw))
        for name, handle in self.ee.items():
            if self._dragged(f"ee_{name}"):
                continue
            target = (targets.get("ee") or {}).get(name)
            if target is not None:
                p_w, r_w = frame.to_world(
                    np.array(target["position"]), np.array(target["rotation"])
                )
            else:
                p_w, r_w = kin.site_pose_world(self.ui.robot.frames["end_effectors"][name])
            _set_pose(handle, p_w, wxyz_from_matrix(r_w))
        if self.gaze is not None and not self._dragged("gaze"):
            point = targets.get("gaze")
            if point is None:
                p_site, r_site = kin.site_pose_world(self.ui.robot.frames["gaze_site"])
                point = p_site + 2.0 * r_site[:, 0]  # 2 m along the line of sight
            _set_pose(self.gaze, point, (1.0, 0.0, 0.0, 0.0))


@dataclass
class _Grab:
    client_id: int
    body: str
    body_id: int
    anchor_body_m: np.ndarray  # the grabbed point in the body's frame
    cursor_world_m: np.ndarray  # the mouse on viser's camera-facing drag plane


class MousePerturb:
    """Ctrl+drag on a robot body pulls it with a spring, as Ctrl+right-drag in MuJoCo's
    simulate: force = k (cursor - grabbed point), k per kg of robot. It goes through the API's
    own command: the render thread re-sends `Push(body, force, PERTURB_REFRESH_S)` while the
    drag lasts (never while paused: pushes last sim time, they would pile up), so letting go
    ends it within one refresh. Push acts at the body's CoM (its force only: no torque about
    the grabbed point). Operator only; the spring is drawn from the point to the cursor."""

    def __init__(self, ui: WheelieUi):
        self.ui = ui
        model = ui.robot.mj_model
        base = ui.kin.body_id(ui.robot.frames["base_body"])
        self.stiffness_n_per_m = PERTURB_STIFFNESS_N_PER_M_PER_KG * float(
            model.body_subtreemass[base]
        )
        self.grab: _Grab | None = None
        self.body_names: list[str] = []
        import mujoco

        for body_id, handles in ui.robot_scene.geom_handles.items():
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body_id)
            self.body_names.append(name)
            for handle in handles:
                handle.on_drag("left", modifier="cmd/ctrl")(self._callback(name, body_id))

    def _callback(self, body: str, body_id: int):
        async def on_drag(event) -> None:  # async: phases in order (see Gizmos._wire)
            if event.phase == "start":
                if not self.ui.roles.is_operator(event.client_id):
                    panel = self.ui.panels.get(event.client_id)
                    if panel is not None:
                        panel.notify("Read-only", "Request the operator role to push.")
                    return
                pos, rot = self._body_pose(body_id)
                anchor = rot.T @ (np.asarray(event.start_position, dtype=float) - pos)
                self.grab = _Grab(
                    event.client_id, body, body_id, anchor, np.asarray(event.end_position, float)
                )
                return
            grab = self.grab
            if grab is None or grab.client_id != event.client_id:
                return
            if event.phase == "end":
                self.grab = None
            else:
                grab.cursor_world_m = np.asarray(event.end_position, dtype=float)

        return on_drag

    def _body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        data = self.ui.kin.data
        return data.xpos[body_id].copy(), data.xmat[body_id].reshape(3, 3).copy()

    def dragging(self, client_id: int) -> bool:
        grab = self.grab
        return grab is not None and grab.client_id == client_id

    def forget_client(self, client_id: int) -> None:
        if self.dragging(client_id):
            self.grab = None

    def _anchor_world_m(self, grab: _Grab) -> np.ndarray:
        pos, rot = self._body_pose(grab.body_id)
        return pos + rot @ grab.anchor_body_m

    def spring(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The spring to draw: grabbed point → cursor; none while nothing is grabbed."""
        grab = self.grab
        return [] if grab is None else [(self._anchor_world_m(grab), grab.cursor_world_m)]

    def force_world_n(self) -> np.ndarray | None:
        grab = self.grab
        if grab is None:
            return None
        force = self.stiffness_n_per_m * (grab.cursor_world_m - self._anchor_world_m(grab))
        norm = float(np.linalg.norm(force))
        if not np.isfinite(norm):
            return None
        cap = 0.999 * cmds.MAX_PUSH_FORCE_N
        return force if norm <= cap else force * (cap / norm)

    def refresh(self, snap: Any) -> None:
        """Render thread, every PERTURB_REFRESH_S: the spring's force as a short push."""
        grab, force = self.grab, self.force_world_n()
        if grab is None or force is None or snap.paused:
            return
        if not self.ui.roles.is_operator(grab.client_id):
            self.grab = None
            return
        duration_s = PERTURB_REFRESH_S * float(snap.speed or 1.0)
        self.ui.submit(
            grab.client_id,
            lambda: cmds.Push(
                body=grab.body,
                force=tuple(float(f) for f in force),
                duration_s=min(duration_s, cmds.MAX_PUSH_DURATION_S),
            ),
        )


def _set_pose(handle, position, wxyz) -> None:
    """Send a pose only when it changed (each assignment is a websocket message)."""
    position, wxyz = np.asarray(position, dtype=float), np.asarray(wxyz, dtype=float)
    if not (np.isfinite(position).all() and np.isfinite(wxyz).all()):
        return
    if np.abs(handle.position - position).max() > 1e-4:
        handle.position = position
    if min(np.abs(handle.wxyz - wxyz).max(), np.abs(handle.wxyz + wxyz).max()) > 1e-4:
        handle.wxyz = wxyz


class ClientPanel:
    """One browser's GUI: folders Run, Tasks, MPC, Teleop, Perturb, Diagnostics, Live plots."""

    def __init__(self, ui: WheelieUi, client: viser.ClientHandle, snap: Any):
        self.ui, self.client, self.gui = ui, client, client.gui
        self.client_id = client.client_id
        self.closed = False
        self.failed = False  # an update raised: the render thread rebuilds this panel
        self.controls: list[Any] = []  # disabled while this client observes
        self._edited_s: dict[int, float] = {}
        self._notified_s: dict[str, float] = {}
        self._markdown = ""
        self._remote_text: tuple[str, str] = ("", "")
        self._is_operator: bool | None = None
        self.layout_key = layout_key(snap)
        self.drive_v, self.drive_omega = 0.0, 0.0
        self.teleop_active = False  # this client holds a non-zero drive: refresh it
        self._drive_mismatch_s: float | None = None
        self.camera_anchor_xy: np.ndarray | None = ui.camera_aim_xy_m.copy()
        self._camera_user_s = -1e9  # when this client's user last moved the camera
        self._camera_written_s = -1e9  # when the server last moved it (its echo is not the user)
        self._framed: tuple[np.ndarray, np.ndarray] | None = None  # not yet shown by the page
        with client.atomic():
            self._build_role()
            self.gui.add_markdown(START_HINT)
            if ui.remote:
                self._build_remote()
            self._build_view()
            self._build_run(snap)
            self._build_tasks(snap)
            self._build_mpc(snap)
            self._build_teleop()
            self._build_perturb()
            self._build_diagnostics()
            self._build_plots()

    # --- helpers ----------------------------------------------------------------------
    def notify(self, title: str, body: str, color: str | None = None) -> None:
        now = time.perf_counter()
        if now - self._notified_s.get(title + body, -10.0) < 1.0:
            return  # a drag sends dozens of updates per second: one notification is enough
        self._notified_s[title + body] = now
        self.client.add_notification(title, body, auto_close_seconds=4.0, color=color)

    def _control(self, handle, on_update: Callable[[Any], None] | None = None):
        """Register an operator-only control; `on_update(event)` runs for client edits only
        (viser also calls back, with client_id None, when we set a value from the snapshot)."""
        self.controls.append(handle)
        if on_update is not None:

            def callback(event) -> None:
                if event.client_id is None:
                    return
                self._edited_s[id(handle)] = time.perf_counter()
                if on_update(event) is False:
                    self._edited_s.pop(id(handle), None)  # rejected: show the loop's value again

            if hasattr(handle, "on_click"):
                handle.on_click(callback)
            else:
                handle.on_update(callback)
        return handle

    def _sim_control(self, handle, on_update: Callable[[Any], None] | None = None):
        """A control of the local sim only. Remote: disabled for everyone and not wired (viser
        does not enforce `disabled`: without a callback a sent value does nothing)."""
        if not self.ui.remote:
            return self._control(handle, on_update)
        handle.disabled = True
        return handle

    def _submit(self, event, build: Callable[[], Any]) -> bool:
        return self.ui.submit(event.client_id, build)

    def _sync(self, handle, value) -> None:
        """Show the loop's value unless this client edited the control a moment ago."""
        edited_s = self._edited_s.get(id(handle), -1e9)
        if value is None or time.perf_counter() - edited_s < EDIT_HOLD_S:
            return
        if handle.value != value:
            handle.value = value

    # --- role ---------------------------------------------------------------------------
    def _build_role(self) -> None:
        self.role_md = self.gui.add_markdown("")
        self.role_button = self.gui.add_button("Request control", icon=viser.Icon.HAND_STOP)
        self.role_button.on_click(self._on_role_button)

    def _on_role_button(self, event) -> None:
        roles = self.ui.roles
        if roles.is_operator(self.client_id):
            roles.release(self.client_id)
            return
        if roles.request(self.client_id):
            return
        self.notify("Requested", "The operator has been asked to release control.")
        op_panel = self.ui.panels.get(roles.operator)
        if op_panel is not None:
            op_panel.notify(
                "Control requested",
                f"Client {self.client_id} asks for control: press 'Release control'.",
            )

    def set_operator(self, is_operator: bool) -> None:
        if is_operator == self._is_operator:
            return
        self._is_operator = is_operator
        with self.client.atomic():
            for handle in self.controls:
                handle.disabled = not is_operator
            self.role_button.label = "Release control" if is_operator else "Request control"
            self.install_keys(is_operator)
            self.role_md.content = (
                "**Operator** — your controls are live."
                if is_operator
                else "**Observer** — read-only. Request control to operate."
            )

    # --- Remote robot ---------------------------------------------------------------------
    def _build_remote(self) -> None:
        with self.gui.add_folder("Remote robot"):
            self.remote_banner = self.gui.add_markdown("")
            self.remote_md = self.gui.add_markdown("waiting for the bridge…")
            self.arm_button = self._control(
                self.gui.add_button(
                    "Arm",
                    color="green",
                    icon=viser.Icon.PLAYER_PLAY,
                    hint="take the lease / re-arm after a stop",
                ),
                lambda e: self.ui.remote_action(e.client_id, "arm"),
            )
            self.release_button = self._control(
                self.gui.add_button(
                    "Release", icon=viser.Icon.HAND_STOP, hint="give the lease back (balanced stop)"
                ),
                lambda e: self.ui.remote_action(e.client_id, "release"),
            )
            # not a _control: every client, observers too, can stop the robot
            self.estop_button = self.gui.add_button(
                "E-stop",
                color="red",
                icon=viser.Icon.ALERT_OCTAGON,
                hint="balanced stop, latched until Arm (any client)",
            )
            self.estop_button.on_click(lambda e: self.ui.remote_action(e.client_id, "estop"))

    def update_remote(self, text: str, banner: str, events: list[tuple[str, str, str]]) -> None:
        """Render thread, 10 Hz: the bridge's live status, the banner, event notifications."""
        with self.client.atomic():
            if (text, banner) != self._remote_text:
                self._remote_text = (text, banner)
                self.remote_md.content = text
                self.remote_banner.content = banner
            for title, body, color in events:
                self.notify(title, body, color)

    # --- Run ------------------------------------------------------------------------------
    def _build_run(self, snap: Any) -> None:
        robot = self.ui.robot
        scenario = _scenario_name(getattr(self.ui.loop, "scenario", None))
        replay = hasattr(self.ui.loop, "duration_s")
        with self.gui.add_folder("Run"):
            robots = list_robots() or [robot.name]
            if robot.name not in robots:
                robots.append(robot.name)
            scenarios = (
                [NO_SCENARIO, *list_scenarios(robot.name)]
                if robot.name in list_robots()
                else [NO_SCENARIO]
            )
            if scenario not in scenarios:
                scenarios.append(scenario)
            if replay or self.ui.remote:  # a recording / a real robot cannot switch robot
                self.gui.add_dropdown("Robot", robots, initial_value=robot.name, disabled=True)
                self.gui.add_dropdown("Scenario", scenarios, initial_value=scenario, disabled=True)
            else:
                self.robot_dropdown = self._control(
                    self.gui.add_dropdown(
                        "Robot",
                        robots,
                        initial_value=robot.name,
                        hint="Loads the robot with its default scenario.",
                    ),
                    lambda e: self._load(e, str(e.target.value), None),
                )
                self.scenario_dropdown = self._control(
                    self.gui.add_dropdown(
                        "Scenario",
                        scenarios,
                        initial_value=scenario,
                        hint="Reloads the robot with this scenario.",
                    ),
                    lambda e: self._load(e, self.ui.robot.name, str(e.target.value)),
                )
            self._build_timeline()
            for label, build, icon in (
                ("Play", cmds.Resume, viser.Icon.PLAYER_PLAY),
                ("Pause", cmds.Pause, viser.Icon.PLAYER_PAUSE),
                ("Reset", cmds.Reset, viser.Icon.REFRESH),
            ):
                self._sim_control(
                    self.gui.add_button(label, icon=icon), lambda e, b=build: self._submit(e, b)
                )
            self.step_ticks = self._sim_control(
                self.gui.add_number("Step ticks", 10, min=1, max=cmds.MAX_STEP_TICKS, step=1)
            )
            self._sim_control(
                self.gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT), self._on_step
            )
            self.speed = self._sim_control(
                self.gui.add_slider("Speed ×", 0.05, 4.0, 0.05, float(snap.speed or 1.0)),
                lambda e: self._submit(e, lambda: cmds.SetSpeed(factor=float(e.target.value))),
            )
            self.controller = self._sim_control(
                self.gui.add_dropdown(
                    "Controller",
                    CONTROLLER_KINDS,
                    initial_value=getattr(snap, "controller_kind", "hierarchical"),
                ),
                lambda e: self._submit(e, lambda: cmds.SetController(kind=e.target.value)),
            )
            self.compare = self._sim_control(
                self.gui.add_checkbox(
                    "Compare (decoupled ghost)",
                    snap.ghost_qpos is not None,
                    hint="Runs the decoupled controller in a second sim from "
                    "the same state, drawn translucent.",
                ),
                lambda e: self._submit(e, lambda: cmds.SetCompare(enabled=bool(e.target.value))),
            )

    def _build_timeline(self) -> None:
        """Replay mode (server.replay.ReplayLoop has `duration_s`): a timeline → Seek(t_s)."""
        self.timeline = None
        loop = self.ui.loop
        if not hasattr(loop, "duration_s"):
            return
        t0, span = float(loop.t_start_s), max(float(loop.duration_s), 1e-3)
        self.timeline = self._control(
            self.gui.add_slider("Timeline [s]", t0, t0 + span, span / 1000.0, t0),
            lambda e: self._submit(e, lambda: cmds.Seek(t_s=float(e.target.value))),
        )

    def _load(self, event, robot: str, scenario: str | None) -> bool:
        """LoadScenario; a robot alone gets its default scenario (cup-tray, else the first)."""
        if scenario is None:
            known = list_scenarios(robot) if robot in list_robots() else []
            scenario = (
                DEFAULT_SCENARIO
                if DEFAULT_SCENARIO in known
                else (known[0] if known else NO_SCENARIO)
            )
        if robot == self.ui.robot.name and scenario == _scenario_name(
            getattr(self.ui.loop, "scenario", None)
        ):
            return True  # the panel showing the loop's value again: nothing to load
        name = None if scenario == NO_SCENARIO else scenario
        self.notify("Loading", f"{robot} / {scenario}…")
        return self._submit(event, lambda: cmds.LoadScenario(robot=robot, scenario=name))

    def _on_step(self, event) -> None:
        self._submit(event, lambda: cmds.Step(n=int(self.step_ticks.value)))

    # --- Tasks -----------------------------------------------------------------------------
    def _build_tasks(self, snap: Any) -> None:
        self.task_handles: dict[str, dict[str, Any]] = {}
        with self.gui.add_folder("Tasks"):
            for name, params in sorted((snap.task_params or {}).items()):
                with self.gui.add_folder(name, expand_by_default=False):
                    self.task_handles[name] = self._task_controls(name, params)
            with self.gui.add_folder("Presets", expand_by_default=False):
                self.preset_name = self._control(
                    self.gui.add_text(
                        "Preset name",
                        self.ui.robot.name,
                        hint=f"saved as {self.ui.presets_dir}/<name>.toml",
                    )
                )
                self._control(self.gui.add_button("Save preset"), self._on_save_preset)
                self._control(self.gui.add_button("Load preset"), self._on_load_preset)

    def _task_controls(self, name: str, params: dict) -> dict[str, Any]:
        handles = {
            "enabled": self._control(
                self.gui.add_checkbox("enabled", bool(params.get("enabled", True))),
                lambda e: self._submit(
                    e, lambda: cmds.SetTask(name=name, enabled=bool(e.target.value))
                ),
            )
        }
        for key in ("weight", "kp", "kv"):
            value = float(params.get(key) or 0.0)
            handles[key] = self._control(
                self.gui.add_number(key, value, min=0.0, max=cmds.MAX_GAIN, step=1e-3),
                self._task_setter(name, key),
            )
            lo, hi = LOG_RANGES[key]
            handles[f"{key}_log10"] = self._control(
                self.gui.add_slider(
                    f"{key} (log)",
                    lo,
                    hi,
                    LOG_STEP,
                    log10_clipped(value, lo, hi),
                    marks=log_marks(lo, hi),
                    hint=f"{key} = 10^slider; type the exact value above (0 allowed there)",
                ),
                self._task_log_setter(name, key),
            )
        return handles

    def _task_log_setter(self, name: str, key: str) -> Callable[[Any], None]:
        def on_update(event) -> bool:
            value = float(10.0 ** float(event.target.value))
            value = float(f"{value:.3g}")  # the slider's precision: no 12.589254117941675
            if self._submit(event, lambda: cmds.SetTask(name=name, **{key: value})):
                self._edited_s[id(self.task_handles[name][key])] = time.perf_counter()
                self.task_handles[name][key].value = value
                return True
            return False

        return on_update

    def _task_setter(self, name: str, key: str) -> Callable[[Any], None]:
        def on_update(event) -> bool:
            return self._submit(
                event, lambda: cmds.SetTask(name=name, **{key: float(event.target.value)})
            )

        return on_update

    def _on_save_preset(self, event) -> None:
        if not self.ui.roles.is_operator(event.client_id):
            return
        snap = self.ui._latest
        try:
            path = presets.preset_path(self.ui.presets_dir, self.preset_name.value)
            preset = presets.preset_from_snapshot(
                self.ui.robot.name, snap.task_params, snap.mpc_params
            )
            presets.save_preset(path, preset)
        except (presets.PresetError, OSError) as exc:
            self.notify("Preset not saved", str(exc), "red")
            return
        self.notify("Preset saved", str(path), "green")

    def _on_load_preset(self, event) -> None:
        if not self.ui.roles.is_operator(event.client_id):
            return
        try:
            path = presets.preset_path(self.ui.presets_dir, self.preset_name.value)
            preset = presets.load_preset(path)
        except presets.PresetError as exc:
            self.notify("Preset not loaded", str(exc), "red")
            return
        known = self.ui._latest.task_params or {}
        for cmd in presets_commands_or_notify(self, preset):
            if isinstance(cmd, cmds.SetTask) and cmd.name not in known:
                continue  # another controller's task: skip it, load the others
            self._submit(event, lambda c=cmd: c)
        self._edited_s.clear()  # show the loaded values as soon as the loop has them
        self.notify("Preset loaded", str(path), "green")

    # --- MPC ----------------------------------------------------------------------------------
    def _build_mpc(self, snap: Any) -> None:
        mpc = snap.mpc_params or {}
        self.mpc_handles: dict[str, Any] = {}
        with self.gui.add_folder("MPC", expand_by_default=False):
            if not mpc:
                self.gui.add_markdown("This controller exposes no MPC parameters.")
                return
            if isinstance(mpc.get("horizon_steps"), int):
                self.mpc_handles["horizon_steps"] = self._control(
                    self.gui.add_slider(
                        "horizon [10 ms steps]", 1, 200, 1, int(mpc["horizon_steps"])
                    ),
                    lambda e: self._submit(
                        e, lambda: cmds.SetMpc(horizon_steps=int(e.target.value))
                    ),
                )
            for name, value in mpc_weights(mpc).items():
                self.mpc_handles[name] = self._control(
                    self.gui.add_number(name, float(value), min=0.0, step=0.01),
                    self._mpc_setter(name),
                )
            for name, values in mpc_diagonals(mpc).items():
                labels = mpc_state_labels(name, len(values))
                for i, (label, value) in enumerate(zip(labels, values, strict=True)):
                    self.mpc_handles[f"{name}[{i}]"] = self._control(
                        self.gui.add_number(f"{name} {label}", float(value), min=0.0),
                        self._mpc_diagonal_setter(name, i),
                    )

    def _mpc_diagonal_setter(self, name: str, index: int) -> Callable[[Any], None]:
        """One diagonal entry of Q / R / Qf: sends the whole diagonal with that entry changed."""

        def on_update(event) -> bool:
            def command():
                values = list(mpc_diagonals(self.ui.loop.snapshot().mpc_params)[name])
                values[index] = float(event.target.value)
                return cmds.SetMpc(weights={name: values})

            return self._submit(event, command)

        return on_update

    def _mpc_setter(self, name: str) -> Callable[[Any], None]:
        def on_update(event) -> bool:
            return self._submit(
                event, lambda: cmds.SetMpc(weights={name: float(event.target.value)})
            )

        return on_update

    # --- Teleop -------------------------------------------------------------------------------
    def _build_teleop(self) -> None:
        with self.gui.add_folder("Teleop", expand_by_default=False):
            self.gui.add_markdown(
                "Keys: **W/S** faster/slower · **A/D** turn · **X** stop · "
                "**G** follow goal (Ctrl/Cmd+K lists commands)"
            )
            vmax, wmax = cmds.MAX_DRIVE_V_MPS, cmds.MAX_DRIVE_OMEGA_RADPS
            self.v_slider = self._control(
                self.gui.add_slider("forward speed [m/s]", -vmax, vmax, 0.05, 0.0),
                lambda e: self._drive(e, float(e.target.value), self.drive_omega),
            )
            self.omega_slider = self._control(
                self.gui.add_slider("turn rate [rad/s]", -wmax, wmax, 0.05, 0.0),
                lambda e: self._drive(e, self.drive_v, float(e.target.value)),
            )
            for label, action in (
                ("Faster ▲", "▲"),
                ("Slower ▼", "▼"),
                ("Left ◀", "◀"),
                ("Right ▶", "▶"),
                ("Stop ■", "■"),
            ):
                self._control(
                    self.gui.add_button(label), lambda e, a=action: self._drive_action(e, a)
                )
            self._control(self.gui.add_button("Follow goal (clear drive)"), self._follow_goal)
        for label, key, action in (
            ("Drive faster", "W", "▲"),
            ("Drive slower", "S", "▼"),
            ("Turn left", "A", "◀"),
            ("Turn right", "D", "▶"),
            ("Stop", "X", "■"),
        ):
            command = self.gui.add_command(label, hotkey=key, description="teleop")
            self._control(command, None)
            command.on_trigger(lambda e, a=action: self._drive_action(e, a))
        goal_cmd = self.gui.add_command("Follow goal", hotkey="G", description="teleop")
        self._control(goal_cmd, None)
        goal_cmd.on_trigger(self._follow_goal)

    def _follow_goal(self, event) -> bool:
        self.teleop_active = False
        return self._submit(event, cmds.ClearDrive)

    def _drive_action(self, event, action: str) -> None:
        v, w = self.drive_v, self.drive_omega
        if action == "▲":
            v += TELEOP_DV_MPS
        elif action == "▼":
            v -= TELEOP_DV_MPS
        elif action == "◀":
            w += TELEOP_DOMEGA_RADPS
        elif action == "▶":
            w -= TELEOP_DOMEGA_RADPS
        else:
            v, w = 0.0, 0.0
        vmax, wmax = cmds.MAX_DRIVE_V_MPS, cmds.MAX_DRIVE_OMEGA_RADPS
        self._drive(event, float(np.clip(v, -vmax, vmax)), float(np.clip(w, -wmax, wmax)))

    def _drive(self, event, v: float, omega: float) -> None:
        if self._submit(event, lambda: cmds.SetDrive(v=round(v, 3), omega=round(omega, 3))):
            self.drive_v, self.drive_omega = round(v, 3), round(omega, 3)
            self.teleop_active = (self.drive_v, self.drive_omega) != (0.0, 0.0)
            self._drive_mismatch_s = None
            self._edited_s[id(self.v_slider)] = self._edited_s[id(self.omega_slider)] = 0.0

    def hold_drive(self) -> None:
        """Stop re-sending this client's drive (before an arm, a release or an e-stop)."""
        self.teleop_active = False
        self.drive_v, self.drive_omega = 0.0, 0.0
        self._drive_mismatch_s = None

    def refresh_drive(self) -> None:
        """Render thread, every TELEOP_REFRESH_S: re-send the held drive while this client is
        the operator (the loop brakes a drive that is not refreshed)."""
        if not self.teleop_active or self.closed:
            return
        if not self.ui.roles.is_operator(self.client_id):
            self.teleop_active = False
            return
        self.ui.loop_submit(self.client_id, cmds.SetDrive(v=self.drive_v, omega=self.drive_omega))

    def _sync_drive(self, snap: Any) -> None:
        """Sliders show the loop's drive; while teleoperating, this client's drive is the
        source, until the loop's differs for TELEOP_TAKEOVER_S (another client, the API, a
        goal, or a timeout took over)."""
        drive = (snap.targets or {}).get("drive")
        loop_vw = (0.0, 0.0) if drive is None else (float(drive["v"]), float(drive["omega"]))
        if self.teleop_active:
            now = time.perf_counter()
            if loop_vw == (self.drive_v, self.drive_omega):
                self._drive_mismatch_s = None
            elif self._drive_mismatch_s is None:
                self._drive_mismatch_s = now
            elif now - self._drive_mismatch_s > TELEOP_TAKEOVER_S:
                self.teleop_active = False
        if not self.teleop_active:
            self.drive_v, self.drive_omega = loop_vw

    # --- Perturb ------------------------------------------------------------------------------
    def _build_perturb(self) -> None:
        model = self.ui.robot.mj_model
        import mujoco

        bodies = [
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, model.nbody)
        ]
        default = self.ui.robot.frames.get("push_body") or bodies[0]
        with self.gui.add_folder("Perturb", expand_by_default=False):
            if self.ui.remote:
                self.gui.add_markdown("Pushes act on the local sim only.")
            self.push_body = self._sim_control(
                self.gui.add_dropdown("body", bodies, initial_value=default)
            )
            self.push_dir = self._sim_control(
                self.gui.add_vector3("direction (world)", (1.0, 0.0, 0.0), step=0.1)
            )
            self.push_force = self._sim_control(
                self.gui.add_slider("force [N]", 0.0, cmds.MAX_PUSH_FORCE_N, 5.0, 120.0)
            )
            self.push_duration = self._sim_control(
                self.gui.add_slider("duration [s]", 0.01, cmds.MAX_PUSH_DURATION_S, 0.01, 0.2)
            )
            self._sim_control(
                self.gui.add_button("Push", color="red", icon=viser.Icon.HAND_FINGER), self._on_push
            )

    def _on_push(self, event) -> None:
        direction = np.asarray(self.push_dir.value, dtype=float)
        norm = float(np.linalg.norm(direction))
        if not np.isfinite(norm) or norm < 1e-9:
            self.notify("Push not sent", f"direction {tuple(direction)} has no length", "red")
            return
        force = tuple(float(c) for c in direction / norm * float(self.push_force.value))
        self._submit(
            event,
            lambda: cmds.Push(
                body=str(self.push_body.value),
                force=force,
                duration_s=float(self.push_duration.value),
            ),
        )

    # --- Diagnostics and plots -----------------------------------------------------------------
    def _build_diagnostics(self) -> None:
        with self.gui.add_folder("Diagnostics"):
            self.diag_md = self.gui.add_markdown("waiting for the loop…")

    def _build_plots(self) -> None:
        self.plots: dict[str, Any] = {}
        with self.gui.add_folder("Live plots (10 s)", expand_by_default=False):
            self.plot_readout = self.gui.add_markdown("")
            for spec in PLOTS:
                self.plots[spec.key] = self.gui.add_uplot(
                    **uplot_kwargs(spec, self.ui.history.data)
                )

    # --- periodic ---------------------------------------------------------------------------
    def update(self, snap: Any, diagnostics_text: str) -> None:
        with self.client.atomic():
            if diagnostics_text != self._markdown:
                self._markdown = diagnostics_text
                self.diag_md.content = diagnostics_text
            self._sync_controls(snap)
            self._follow_robot(self.ui.kin.base_ground_xy_m())

    def _follow_robot(self, base_xy_m: np.ndarray) -> None:
        """Translate this client's camera by the robot's ground displacement (orbit kept).
        Not while the user orbits / pans / zooms or drags a gizmo: a write then would fight
        the gesture (and shift the point under the cursor); the displacement is caught up
        once the user lets go."""
        anchor = self.camera_anchor_xy
        if anchor is None or not self.follow.value:
            self.camera_anchor_xy = base_xy_m
            return
        if (
            self._user_moving_camera()
            or self.ui.gizmos.dragged_by(self.client_id)
            or self.ui.perturb.dragging(self.client_id)
            or not self._framing_shown(self.client.camera)
        ):
            return  # the anchor stays: the robot's motion meanwhile is applied afterwards
        delta = np.array([*(base_xy_m - anchor), 0.0])
        if np.abs(delta).max() < 1e-3 or not np.isfinite(delta).all():
            return  # accumulate small moves
        self.camera_anchor_xy = base_xy_m
        camera = self.client.camera
        self._camera_written_s = time.perf_counter()
        look_at = camera.look_at + delta
        camera.position = camera.position + delta
        camera.look_at = look_at

    def _on_camera(self, camera) -> None:
        """viser: this client's camera changed (the user, or the echo of our own write)."""
        now = time.perf_counter()
        if self._framed is not None:
            self._framing_shown(camera)
            return  # from before the framing reached the page, or its echo: not the user
        if now - self._camera_written_s > CAMERA_ECHO_S:
            self._camera_user_s = now

    def _framing_shown(self, camera) -> bool:
        """The page shows the last framing (or waited too long for it). Until it does, its
        reports are older than the framing: follow mode shifting them would undo it."""
        framed = self._framed
        if framed is None:
            return True
        shown = np.allclose(camera.position, framed[0], atol=1e-3) and np.allclose(
            camera.look_at, framed[1], atol=1e-3
        )
        if shown or time.perf_counter() - self._camera_written_s > CAMERA_LAND_S:
            self._framed = None
            return True
        return False

    def _user_moving_camera(self) -> bool:
        return time.perf_counter() - self._camera_user_s < CAMERA_USER_HOLD_S

    def frame_robot(self, from_default_side: bool = False) -> None:
        """Aim this client's camera at the robot and a near goal as a page load does, from
        the side the user is looking from now (`from_default_side`: initial_camera's side)."""
        camera = self.client.camera
        com = self.ui.kin.com_world_m()
        side = None if from_default_side else camera.position - camera.look_at
        look_at, eye = framing_camera(com, side, goal_xy(self.ui._latest))
        self._camera_written_s = time.perf_counter()
        self.camera_anchor_xy = self.ui.kin.base_ground_xy_m()
        camera.position = eye  # first: viser's position setter drags look_at along
        camera.look_at = look_at
        camera.up_direction = (0.0, 0.0, 1.0)
        self._framed = (camera.position.copy(), camera.look_at.copy())

    # --- View -------------------------------------------------------------------------------
    def _build_view(self) -> None:
        """View controls: this client's camera only, so observers have them too."""
        with self.gui.add_folder("View"):
            self.frame_button = self.gui.add_button(
                "Frame robot (F)",
                icon=viser.Icon.FOCUS_CENTERED,
                hint="aim the camera at the robot (as at page load)",
            )
            self.frame_button.on_click(lambda _e: self.frame_robot())
            self.follow = self.gui.add_checkbox(
                "Camera follows robot",
                True,
                hint="view only: shifts your camera with the robot (not while you orbit)",
            )
            self.overlay_boxes = {}
            for part, label, hint in OVERLAY_TOGGLES:
                self.overlay_boxes[part] = self._control(
                    self.gui.add_checkbox(label, self.ui.overlay_shown[part], hint=hint),
                    lambda e, part=part: self.ui.set_overlay(part, bool(e.target.value)),
                )
        frame_cmd = self.gui.add_command("Frame robot", hotkey="F", description="view")
        frame_cmd.on_trigger(lambda _e: self.frame_robot())
        self.client.camera.on_update(self._on_camera)
        self.install_keys(False)

    def install_keys(self, teleop: bool) -> None:
        """The page's key handling (web/keys.py): teleop keys drive and never move the camera
        while `teleop` (this client operates); arrow keys on panel inputs never orbit."""
        send = getattr(getattr(self.gui, "_websock_interface", None), "queue_message", None)
        if send is None:
            log.warning(
                "viser %s: no per-client message queue; camera keys stay on", viser.__version__
            )
            return
        from viser import _messages

        send(_messages.RunJavascriptMessage(source=keys_script(teleop)))

    def _sync_controls(self, snap: Any) -> None:
        for name, handles in self.task_handles.items():
            params = (snap.task_params or {}).get(name) or {}
            for key, handle in handles.items():
                if key.endswith("_log10"):
                    value = params.get(key.removesuffix("_log10"))
                    if isinstance(value, int | float):
                        self._sync(handle, log10_clipped(value, handle.min, handle.max))
                    continue
                value = params.get(key)
                self._sync(handle, None if value is None else type(handle.value)(value))
        self._sync(self.speed, None if snap.speed is None else float(snap.speed))
        if self.timeline is not None:
            self._sync(
                self.timeline, float(np.clip(snap.t_s, self.timeline.min, self.timeline.max))
            )
        self._sync(self.controller, getattr(snap, "controller_kind", None))
        self._sync(self.compare, bool(snap.ghost_qpos is not None))
        mpc = snap.mpc_params or {}
        weights = mpc_weights(mpc)
        for name, handle in self.mpc_handles.items():
            value = mpc.get("horizon_steps") if name == "horizon_steps" else weights.get(name)
            if isinstance(value, int | float):
                self._sync(handle, type(handle.value)(value))
        for part, box in self.overlay_boxes.items():
            self._sync(box, self.ui.overlay_shown[part])
        self._sync_drive(snap)
        self._sync(self.v_slider, self.drive_v)
        self._sync(self.omega_slider, self.drive_omega)

    def update_plots(self, data: dict[str, tuple]) -> None:
        """New windows; a chart's y range only when it changes (a new chart in the browser);
        the current values as text above the charts."""
        with self.client.atomic():
            for spec in PLOTS:
                handle, values = self.plots[spec.key], data[spec.key]
                handle.data = values
                scales = scales_config(values, spec)
                if scales != handle.scales:
                    handle.scales = scales
            readout = readout_markdown(data)
            if readout != self.plot_readout.content:
                self.plot_readout.content = readout


LOG_RANGES = {"weight": (-3.0, 3.0), "kp": (-2.0, 4.0), "kv": (-2.0, 4.0)}  # log10 of the value
LOG_STEP = 0.01  # 2.3 % per step


def log10_clipped(value: float, lo: float, hi: float) -> float:
    """A log slider's position for `value`: 0 and values below the range sit at its end."""
    if not np.isfinite(value) or value <= 0.0:
        return lo
    return round(float(np.clip(np.log10(value), lo, hi)), 2)


def log_marks(lo: float, hi: float) -> tuple[tuple[float, str], ...]:
    """One mark per decade, labelled with the value (1e-3 … 1e3), not the exponent."""
    return tuple((float(e), f"{10.0**e:g}") for e in range(int(np.ceil(lo)), int(hi) + 1))


MPC_FIXED = ("horizon_steps", "dt")  # the horizon has its own slider; dt is the MPC period
STATE_LABELS = {8: ("x", "ψ", "θ", "ẋ", "ψ̇", "θ̇", "X0", "Y0"), 4: ("θ", "θ̇", "x", "ẋ")}
CONTROL_LABELS = {2: ("θ̈_ref", "τ0"), 1: ("θ̈_ref",)}


def mpc_weights(mpc: dict) -> dict[str, float]:
    """Tunable scalar MPC settings: a nested `weights` table, or top-level numbers."""
    nested = mpc.get("weights")
    if isinstance(nested, dict):
        return {k: float(v) for k, v in nested.items() if isinstance(v, int | float)}
    return {
        k: float(v)
        for k, v in mpc.items()
        if k not in MPC_FIXED and isinstance(v, int | float) and not isinstance(v, bool)
    }


def mpc_diagonals(mpc: dict) -> dict[str, list[float]]:
    """The cost diagonals (Q, R, Qf of `MpcParams`) as lists of numbers."""
    return {
        k: [float(x) for x in v]
        for k, v in (mpc or {}).items()
        if isinstance(v, list) and v and all(isinstance(x, int | float) for x in v)
    }


def mpc_state_labels(name: str, n: int) -> tuple[str, ...]:
    """Names of a diagonal's entries: WIPM states for Q/Qf, controls for R."""
    table = CONTROL_LABELS if name == "R" else STATE_LABELS
    return table.get(n, tuple(str(i) for i in range(n)))


def layout_key(snap: Any) -> tuple:
    """What a panel's layout depends on: the robot (scene version), the controller's task and
    MPC parameter names. A change rebuilds the panel."""
    return (
        getattr(snap, "scene_version", 0),
        tuple(sorted(snap.task_params or {})),
        tuple(sorted(snap.mpc_params or {})),
    )


def presets_commands_or_notify(panel: ClientPanel, preset: presets.Preset) -> list[Any]:
    try:
        return presets.preset_commands(preset)
    except ValidationError as exc:
        panel.notify("Preset not loaded", cmds.describe_error(exc), "red")
        return []


__all__ = [
    "RemoteWatch",
    "UiHandle",
    "UiPortBusyError",
    "WheelieUi",
    "diagnostics_markdown",
    "layout_key",
    "link_words",
    "remote_markdown",
    "start_ui",
]


def goal_xy(snap: Any) -> tuple[float, float] | None:
    """The snapshot's ground goal [m, world], None when there is none."""
    goal = (getattr(snap, "targets", None) or {}).get("goal")
    if not goal:
        return None
    return float(goal["x"]), float(goal.get("y", 0.0))


def _scenario_name(scenario) -> str:
    """The loop's scenario: a server.scenarios.Scenario, a dict (replay metadata) or None."""
    if scenario is None:
        return NO_SCENARIO
    if isinstance(scenario, str):
        return scenario or NO_SCENARIO
    if isinstance(scenario, dict):
        return scenario.get("name") or NO_SCENARIO
    return getattr(scenario, "name", None) or NO_SCENARIO
