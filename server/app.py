"""`wheelie serve`: the sim loop, the HTTP API (FastAPI on uvicorn) and the browser UI (viser).

    wheelie serve [--robot krang] [--scenario cup-tray] [--host 127.0.0.1] [--ui-port 8080]
                  [--api-port 8000] [--token T] [--allow-origin ORIGIN ...]
                  [--remote ROBOT_ID [--zenoh-config FILE] [--zenoh-connect EP] [--operator NAME]]

Binding is loopback by default. A non-loopback --host needs --token (or WHEELIE_TOKEN): every
mutating API call then needs `Authorization: Bearer <token>`, and so do the API's reads and the
browser UI (it asks for the token). Both answer only to the Host names they serve under and,
for a browser's mutating requests, to allowed Origins (server.guard.AccessPolicy: the served
host's own, plus each --allow-origin); a wildcard bind (0.0.0.0) accepts any Host and checks
the Origin against it. viser's share-URL feature is never enabled. Every session is recorded
under runs/ (MCAP).

With --remote the app drives a robot bridge (`wheelie bridge`, docs/protocol.md) instead of its
local sim: server.remote.RemoteLoop takes SimLoop's place behind the same UI and API (commands
go over Zenoh, the browser shows the bridge's telemetry), and server.api_teleop adds the
operator's lease and e-stop endpoints under /api/teleop. Scenarios are the bridge's business:
the app loads the robot with its default scene, as the bridge does.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import Any
from urllib.parse import urlsplit

from server.guard import AccessPolicy, is_loopback

DEFAULT_SCENARIO = "cup-tray"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="krang", help="robot folder under robots/")
    parser.add_argument(
        "--scenario",
        default=None,
        help=f"scenario of the robot (default: {DEFAULT_SCENARIO} where it exists;"
        " 'none' for a free session)",
    )
    parser.add_argument("--host", default="127.0.0.1", help="bind address of the UI and the API")
    parser.add_argument("--ui-port", type=int, default=8080)
    parser.add_argument("--api-port", type=int, default=8000)
    parser.add_argument(
        "--token",
        default=os.environ.get("WHEELIE_TOKEN"),
        help="bearer token of the API's mutating calls (of every call and of the UI when "
        "--host is not loopback; default: $WHEELIE_TOKEN)",
    )
    parser.add_argument(
        "--allow-origin",
        action="append",
        default=None,
        metavar="ORIGIN",
        help="a browser origin (scheme://host[:port]) allowed to send mutating requests, "
        "besides the served host's own; repeatable",
    )
    parser.add_argument(
        "--remote",
        metavar="ROBOT_ID",
        default=None,
        help="drive a robot bridge over Zenoh instead of the local sim",
    )
    parser.add_argument("--zenoh-config", default=None, help="Zenoh config file (with --remote)")
    parser.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint of the bridge or router (with --remote; default "
        "the profile's, or tcp/127.0.0.1:7447)",
    )
    parser.add_argument(
        "--operator", default="app", help="operator name on the bridge's lease (with --remote)"
    )
    parser.add_argument("--runs-dir", default="runs", help="where recordings and runs go")
    parser.add_argument("--no-record", action="store_true", help="do not record the session")
    parser.add_argument("--no-ui", action="store_true", help="serve the API only")
    from server.recording import DEFAULT_RATE_HZ, record_rate_hz

    parser.add_argument(
        "--record-rate",
        type=record_rate_hz,
        default=DEFAULT_RATE_HZ,
        metavar="HZ",
        help="state channels of the session recording per second of sim time (default "
        f"{DEFAULT_RATE_HZ:g}; the live loop samples its state at 100 Hz: docs/recordings.md)",
    )
    parser.add_argument(
        "--foxglove-port",
        type=int,
        default=None,
        metavar="PORT",
        help="serve the session live to Foxglove (WebSocket; on a non-loopback --host a "
        "client opens ws://HOST:PORT/?token=T: docs/recordings.md)",
    )


def main(args: argparse.Namespace) -> int:
    if not is_loopback(args.host) and not args.token:
        print(
            f"wheelie serve: --host {args.host} is not loopback; pass --token T (or set "
            "WHEELIE_TOKEN) so that mutating API calls need 'Authorization: Bearer T'",
            file=sys.stderr,
        )
        return 2
    try:
        parts = _build(args)
    except _UsageError as exc:
        print(f"wheelie serve: {exc}", file=sys.stderr)
        return 2
    return _serve(args, **parts)


class _UsageError(Exception):
    pass


def _build(args: argparse.Namespace) -> dict[str, Any]:
    from robots import RobotError, list_robots, list_scenarios, load_robot
    from server.api import create_app
    from server.jobs import JobManager
    from server.recording import Recorder
    from server.scenarios import Scenario, ScenarioError, load_scenario

    policy = access_policy(args)  # before anything is opened: a usage error leaks nothing
    if args.robot not in list_robots():
        raise _UsageError(f"unknown robot {args.robot!r}; known: {', '.join(list_robots())}")
    picked = None if args.remote else _pick_scenario(args.scenario, list_scenarios(args.robot))
    scenario: Scenario | None = None
    try:
        if picked is not None:
            scenario = load_scenario(args.robot, picked)
            robot = load_robot(args.robot, tray=scenario.tray, cup=scenario.cup)
        else:
            robot = load_robot(args.robot)
    except (RobotError, ScenarioError) as exc:
        raise _UsageError(str(exc)) from exc
    scenario_name = None if scenario is None else scenario.name
    recorder = (
        None
        if args.no_record
        else Recorder.open_session(
            robot.name,
            scenario_name,
            args.runs_dir,
            remote=args.remote,
            tray=robot.scene.tray,
            cup=robot.scene.cup,
        )
    )
    loop = _make_loop(args, robot, scenario, recorder)
    jobs = JobManager(args.runs_dir)
    app = create_app(loop, policy.token, jobs, runs_dir=args.runs_dir, policy=policy)
    if args.remote:
        from server.api_teleop import create_teleop_router

        app.include_router(create_teleop_router(loop, policy=policy))
    return {"loop": loop, "app": app, "jobs": jobs, "recorder": recorder, "policy": policy}


def access_policy(args: argparse.Namespace) -> AccessPolicy:
    """Who may call the API and the UI: from --host, --token and --allow-origin."""
    origins = tuple(args.allow_origin or ())
    for origin in origins:
        if not _is_origin(origin):
            raise _UsageError(
                f"--allow-origin {origin!r} is not an origin (scheme://host[:port], "
                "e.g. http://robot.local:8080)"
            )
    ports = (args.api_port, args.ui_port)
    return AccessPolicy.for_bind(args.host, args.token, origins, ports)


def _is_origin(text: str) -> bool:
    try:
        parts = urlsplit(text)
        _ = parts.port  # raises for a port that is no number
    except ValueError:
        return False
    return parts.scheme in ("http", "https") and bool(parts.hostname) and not parts.path.strip("/")


def _pick_scenario(requested: str | None, known: list[str]) -> str | None:
    if requested == "none":
        return None
    if requested is None:
        return DEFAULT_SCENARIO if DEFAULT_SCENARIO in known else None
    if requested not in known:
        raise _UsageError(f"unknown scenario {requested!r}; known: {', '.join(known) or '(none)'}")
    return requested


def _make_loop(args: argparse.Namespace, robot: Any, scenario: Any, recorder: Any) -> Any:
    if args.remote:
        try:
            from server.remote import RemoteLoop
        except ImportError as exc:
            raise _UsageError(f"--remote needs server.remote.RemoteLoop: {exc}") from exc
        from server import protocol as proto

        try:
            return RemoteLoop(
                robot,
                args.remote,
                args.zenoh_config,
                operator=args.operator,
                connect=args.zenoh_connect,
                recorder=recorder,
            )
        except proto.ProtocolError as exc:  # a robot id or operator name that is not a key chunk
            raise _UsageError(str(exc)) from exc
    from controllers.errors import ModelError
    from robots import RobotError
    from server.loop import ControllerUnavailableError, SimLoop, make_controller

    try:
        return SimLoop(robot, make_controller, scenario=scenario, recorder=recorder)
    except (ControllerUnavailableError, RobotError, ModelError) as exc:  # (robot.toml [limits])
        raise _UsageError(str(exc)) from exc


class ApiStartError(RuntimeError):
    def __init__(self, host: str, port: int):
        super().__init__(f"the API server could not listen on {host}:{port} (port in use?)")
        self.host, self.port = host, port


def _start_api(
    app: Any, host: str, port: int, timeout_s: float = 20.0
) -> tuple[Any, threading.Thread]:
    """uvicorn in a thread; returns once it listens, or raises ApiStartError."""
    import time

    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning"))
    # the main thread handles Ctrl-C: uvicorn (>= 0.29) sets signal handlers from it only
    thread = threading.Thread(target=server.run, name="api", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            raise ApiStartError(host, port)
        time.sleep(0.02)
    return server, thread


def _start_ui(loop: Any, host: str, port: int, policy: AccessPolicy | None = None) -> Any:
    """The browser UI, or None (said why) with the API served alone: viser missing, or its
    access guard not installable (web.guard: never an unguarded UI)."""
    try:
        from web import WebError
        from web.ui import start_ui
    except ImportError as exc:
        print(
            f"warning: browser UI unavailable (web.ui.start_ui: {exc}); serving the API only",
            file=sys.stderr,
        )
        return None
    try:
        return start_ui(loop, host, port, policy=policy)
    except WebError as exc:
        print(f"error: browser UI not started: {exc}; serving the API only", file=sys.stderr)
        return None


def _check_bridge(remote: Any, timeout_s: float = 2.0) -> None:
    """Say which bridge answered (or that none did yet: the app keeps waiting for it)."""
    if not remote.session_open:  # no router / bridge reachable: RemoteLoop keeps trying
        print(
            f"warning: bridge {remote.keys.robot_id!r} not reachable yet "
            f"({remote.connect_error}); the app keeps connecting and shows it once it answers",
            file=sys.stderr,
        )
        return
    config = remote.query_config(timeout_s)
    if config is None:
        print(
            f"warning: no bridge {remote.keys.robot_id!r} answered yet; the app shows it "
            "once its liveliness token appears",
            file=sys.stderr,
        )
        return
    print(
        f"bridge: {config.get('robot')} as {config.get('robot_id')} "
        f"(boot {config.get('boot_id')}, backend {config.get('backend')})"
    )
    if config.get("robot") != remote.robot.name:
        print(
            f"warning: the bridge runs {config.get('robot')!r} but the app loaded "
            f"{remote.robot.name!r}; pass --robot {config.get('robot')}",
            file=sys.stderr,
        )


def _url(host: str, port: int) -> str:
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}"


def _serve(
    args: argparse.Namespace, loop: Any, app: Any, jobs: Any, recorder: Any, policy: AccessPolicy
) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        api_server, api_thread = _start_api(app, args.host, args.api_port)
    except ApiStartError as exc:
        print(f"wheelie serve: {exc}", file=sys.stderr)
        jobs.close()
        if recorder is not None:
            recorder.close()
        return 2
    loop.start()
    from server import foxglove_live

    foxglove = foxglove_live.start(args, loop, recorder)  # recording extras, live Foxglove
    if args.remote:
        _check_bridge(loop)
    ui = None if args.no_ui else _start_ui(loop, args.host, args.ui_port, policy)
    if ui is not None and not is_loopback(args.host):
        print(f"the browser UI at {ui.url} asks for the token before it shows the robot")
    if ui is not None:
        print(f"UI:  {ui.url}")
    print(
        f"API: {_url(args.host, args.api_port)}/api  (docs: {_url(args.host, args.api_port)}/docs)"
    )
    if recorder is not None:
        print(f"recording: {recorder.path}")
    print("Ctrl-C to stop.", flush=True)
    while not stop.is_set() and api_thread.is_alive():
        stop.wait(0.2)
    code = 0 if stop.is_set() else 1
    if code:
        print("wheelie serve: the API server stopped unexpectedly", file=sys.stderr)
    foxglove.stop()
    _shutdown(ui, api_server, api_thread, loop, jobs, recorder)
    return code


def _shutdown(
    ui: Any, api_server: Any, api_thread: threading.Thread, loop: Any, jobs: Any, recorder: Any
) -> None:
    for handle in (ui,):
        stop = getattr(handle, "stop", None)
        if callable(stop):
            stop()
    api_server.should_exit = True
    api_thread.join(5)
    loop.stop()
    jobs.close()
    if recorder is not None:
        recorder.close()
