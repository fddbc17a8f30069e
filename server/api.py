"""HTTP API (FastAPI): every UI control has a twin here, through the same command path.

Each mutating endpoint validates its body as a `server.commands` model and calls `loop.submit`;
nothing here touches the sim or the controller. Commands are applied by the loop between ticks,
so a mutating call answers 202 (queued); `GET /api/state` shows the effect within a few ms.
Names the models cannot check (task, end-effector, body, MPC parameter) are checked here against
the latest snapshot so a client gets a 422 right away (with the known names); the loop checks
them again.

What is checked, in order:
1. Every request, before any route (`_Guard`, ASGI middleware; server.guard.AccessPolicy):
   a `Host:` the server does not answer to (DNS rebinding) → 403; a mutating request
   (POST/PUT/PATCH/DELETE) whose `Origin` is present and not allowed (a foreign page's form
   POST) → 403 — no Origin (curl, scripts) passes; a body over 64 KiB → 413, from
   Content-Length or counted while a chunked body streams (never more is buffered).
2. The bearer token, when the server has one: on every mutating call, and on the GETs under
   /api too when the policy says so (a non-loopback bind) → 401.
3. The body: strict types (`true` or `"0.3"` for a number → 422), finite, in range, no unknown
   fields, known names → 422 `{"message": "field=value: why; ...", "detail": [...]}`. An error
   echoes at most 200 characters of an input, never the whole body. Malformed Unicode (invalid
   UTF-8, lone surrogates) → 400/422. `POST /api/runs` beyond the job queue's bound → 429.
   `POST /api/sweeps`: the body is a sweep spec (server/sweep.py, docs/sweeps.md) as JSON, its
   keys checked against the robot and scenario too (422 naming the bad key); 429 beyond the
   sweep queue's bound.

`POST /api/estop` is refused by nothing but steps 1-2. OpenAPI at /docs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import mujoco
from fastapi import Body, Depends, FastAPI, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from robots import list_robots, list_scenarios
from server import commands as cmds
from server.guard import AccessPolicy, GuardError
from server.jobs import BadJobError, JobManager, JobQueueFullError, UnknownJobError
from server.recording import RUNS_DIR, list_recordings
from server.sweep import (
    SpecError,
    SweepManager,
    SweepQueueFullError,
    SweepRequest,
    UnknownSweepError,
)
from web import presets

MAX_BODY_BYTES = 64 * 1024  # the largest command is well under 2 KiB
MAX_ECHO_CHARS = 200  # of one input value in an error
MAX_ECHO_ERRORS = 20  # errors listed in one 422
MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
# Refused by Host / Origin / token only: their routes read no body, so none is read or limited.
ESTOP_PATHS = frozenset({"/api/estop", "/api/teleop/estop"})

_bearer = HTTPBearer(auto_error=False, description="the server's --token")


# --- response models (OpenAPI: what each error looks like) ------------------------------------
class Problem(BaseModel):
    """400/401/403/404/413/429/503: why the request was refused."""

    detail: str


class FieldProblem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str
    input: Any = None


class ValidationProblem(BaseModel):
    """422: one line per problem in `message`, the same as a list in `detail`."""

    message: str
    detail: list[FieldProblem]


def problem(why: str) -> dict[str, Any]:
    return {"model": Problem, "description": why}


GUARD_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: problem("malformed request: Content-Length, body encoding or JSON"),
    403: problem("Host not served here, or Origin not allowed"),
    413: problem(f"body larger than {MAX_BODY_BYTES} bytes"),
    422: {"model": ValidationProblem, "description": "invalid body or parameter"},
}
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {401: problem("missing or wrong bearer token")}


# pydantic's `$` is end-of-text; web.presets' re.match would also take a trailing "\n"
PresetName = Annotated[str, PathParam(pattern=presets.PRESET_NAME_PATTERN.pattern)]


class RunRequest(BaseModel):
    """A headless scenario run (`wheelie run`) as a background job."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
    scenario: str = Field(pattern=cmds.NAME_PATTERN)
    robot: str | None = Field(None, pattern=cmds.NAME_PATTERN, description="default: served robot")
    controller: Literal["hierarchical", "decoupled"] = "hierarchical"
    duration_s: float | None = Field(None, gt=0.0, le=3600.0)


def create_app(
    loop: Any,
    token: str | None = None,
    jobs: JobManager | None = None,
    runs_dir: str = str(RUNS_DIR),
    presets_dir: str | Path = "presets",
    policy: AccessPolicy | None = None,
    sweeps: SweepManager | None = None,
) -> FastAPI:
    """`loop`: anything with submit(cmd), snapshot() and robot (SimLoop, RemoteLoop, ReplayLoop).
    `presets_dir`: where the task presets live (the UI's folder: web.ui.DEFAULT_PRESETS_DIR).
    `sweeps`: the background sweeps' manager (default: one made at the first POST /api/sweeps,
    writing under runs_dir/sweeps).
    `policy`: who may call (default: a loopback server's, with `token`); its token is the one
    checked, so `token` must be None or the same."""
    policy = resolve_policy(policy, token)
    app = FastAPI(
        title="Wheelie",
        version="0.1.0",
        description="Whole-body control of wheeled humanoids: sim loop API.",
        responses=GUARD_RESPONSES,
    )
    app.add_middleware(_Guard, policy=policy)
    # (ignores: Starlette types a handler as taking any Exception; it calls it for its class only)
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(_BadValueError, _bad_value)  # type: ignore[arg-type]
    write = write_guard(policy)
    read = read_guard(policy)

    def submit(cmd: cmds.Command) -> dict[str, Any]:
        loop.submit(cmd)
        return {"queued": cmds.command_to_dict(cmd), "seq": loop.snapshot().seq}

    def snapshot() -> Any:
        return loop.snapshot()

    def route(method: str, path: str, **kwargs: Any):
        """app.<method>(path) with the guard and its 401 for that kind of call."""
        guard = write if method in ("post", "put", "delete") else read
        responses = {**kwargs.pop("responses", {}), **guard.responses}
        return getattr(app, method)(
            path, dependencies=guard.dependencies, responses=responses, **kwargs
        )

    # --- reading ----------------------------------------------------------------------
    @route("get", "/api/health")
    def health() -> dict[str, Any]:
        snap = snapshot()
        return {
            "ok": True,
            "robot": loop.robot.name,
            "t_s": snap.t_s,
            "seq": snap.seq,
            "paused": snap.paused,
            "fallen": snap.fallen,
            "tick_count": snap.tick_count,
        }

    @route("get", "/api/state")
    def state() -> dict[str, Any]:
        return snapshot().to_dict()

    @route("get", "/api/tasks")
    def get_tasks() -> dict[str, Any]:
        return snapshot().task_params

    @route("get", "/api/scenario")
    def get_scenario() -> dict[str, Any]:
        """The served robot and scenario, and the choices of `PUT /api/scenario`."""
        snap = snapshot()
        robot = snap.robot or loop.robot.name
        return {
            "robot": robot,
            "scenario": getattr(snap, "scenario", None),
            "robots": list_robots(),
            "scenarios": list_scenarios(robot),
        }

    # --- robot and scenario -----------------------------------------------------------
    @route("put", "/api/scenario", status_code=202)
    def put_scenario(cmd: cmds.LoadScenario) -> dict[str, Any]:
        """Switch robot and scenario (the UI's Robot / Scenario dropdowns); `scenario` null: a
        free session. The loop rebuilds robot, backend and controller between ticks."""
        robots = list_robots()
        _require(cmd.robot in robots, "robot", cmd.robot, f"unknown robot; known: {robots}")
        known = list_scenarios(cmd.robot)
        _require(
            cmd.scenario is None or cmd.scenario in known,
            "scenario",
            cmd.scenario,
            f"unknown scenario of {cmd.robot}; known: {known}",
        )
        return submit(cmd)

    # --- controller targets and parameters --------------------------------------------
    @route("put", "/api/tasks", status_code=202)
    def put_tasks(body: cmds.SetTask | list[cmds.SetTask]) -> dict[str, Any]:
        items = body if isinstance(body, list) else [body]
        known = snapshot().task_params
        for item in items:
            _require(item.name in known, "name", item.name, f"unknown task; known: {list(known)}")
        return {"queued": [submit(item)["queued"] for item in items]}

    @route("put", "/api/goal", status_code=202)
    def put_goal(cmd: cmds.SetGoal) -> dict[str, Any]:
        return submit(cmd)

    @route("put", "/api/ee-target", status_code=202)
    def put_ee_target(cmd: cmds.SetEeTarget) -> dict[str, Any]:
        known = list(loop.robot.frames.get("end_effectors", {}))
        _require(cmd.name in known, "name", cmd.name, f"unknown end-effector; known: {known}")
        return submit(cmd)

    @route("put", "/api/gaze", status_code=202)
    def put_gaze(cmd: cmds.SetGaze) -> dict[str, Any]:
        site = loop.robot.frames.get("gaze_site")
        _require(bool(site), "point", list(cmd.point), f"{loop.robot.name} has no gaze site")
        return submit(cmd)

    @route("put", "/api/drive", status_code=202)
    def put_drive(cmd: cmds.SetDrive) -> dict[str, Any]:
        return submit(cmd)

    @route("delete", "/api/drive", status_code=202)
    def delete_drive() -> dict[str, Any]:
        return submit(cmds.ClearDrive())

    @route("post", "/api/estop", status_code=202)
    def estop() -> dict[str, Any]:
        """Balanced stop. A remote bridge: its e-stop (latched until arm; sent even when the
        bridge looks gone: a stale view must never swallow an e-stop). The local sim: drive
        (0, 0), which overrides the goal — the loop's own drive-timeout stop."""
        remote_estop = getattr(loop, "estop", None)
        if callable(remote_estop):
            remote_estop()
            return {"queued": {"type": "estop"}, "seq": loop.snapshot().seq}
        return submit(cmds.SetDrive(v=0.0, omega=0.0))

    @route("put", "/api/mpc", status_code=202)
    def put_mpc(cmd: cmds.SetMpc) -> dict[str, Any]:
        known = snapshot().mpc_params
        if known:  # empty: a controller without MPC parameters; the loop rejects and counts it
            for name in cmd.weights:
                _require(
                    name in known,
                    f"weights.{name}",
                    name,
                    f"unknown MPC parameter; known: {list(known)}",
                )
        return submit(cmd)

    # --- sim control ------------------------------------------------------------------
    @route("post", "/api/reset", status_code=202)
    def reset() -> dict[str, Any]:
        return submit(cmds.Reset())

    @route("post", "/api/pause", status_code=202)
    def pause() -> dict[str, Any]:
        return submit(cmds.Pause())

    @route("post", "/api/resume", status_code=202)
    def resume() -> dict[str, Any]:
        return submit(cmds.Resume())

    @route("post", "/api/step", status_code=202)
    def step(cmd: cmds.Step | None = Body(None)) -> dict[str, Any]:  # noqa: B008 — FastAPI idiom
        return submit(cmd or cmds.Step())

    @route("post", "/api/speed", status_code=202)
    def speed(cmd: cmds.SetSpeed) -> dict[str, Any]:
        return submit(cmd)

    @route("post", "/api/push", status_code=202)
    def push(cmd: cmds.Push) -> dict[str, Any]:
        known = _body_names(loop.robot.mj_model)
        _require(cmd.body in known, "body", cmd.body, f"unknown body; known: {known}")
        return submit(cmd)

    @route("post", "/api/controller", status_code=202)
    def controller(cmd: cmds.SetController) -> dict[str, Any]:
        return submit(cmd)

    @route("post", "/api/compare", status_code=202)
    def compare(cmd: cmds.SetCompare) -> dict[str, Any]:
        return submit(cmd)

    @route("post", "/api/seek", status_code=202)
    def seek(cmd: cmds.Seek) -> dict[str, Any]:
        """Replay only (`wheelie replay`); a live loop rejects it."""
        return submit(cmd)

    # --- task presets (the UI's Presets folder) ---------------------------------------
    @route("get", "/api/presets")
    def get_presets() -> list[str]:
        return presets.list_presets(Path(presets_dir))

    @route("put", "/api/presets/{name}")
    def save_preset(name: PresetName) -> dict[str, Any]:
        """Save the live task parameters and MPC settings as presets/<name>.toml."""
        snap = snapshot()
        try:
            path = presets.preset_path(Path(presets_dir), name)
            preset = presets.preset_from_snapshot(snap.robot, snap.task_params, snap.mpc_params)
            presets.save_preset(path, preset)
        except presets.PresetError as exc:
            raise _BadValueError("name", name, str(exc)) from exc
        return {"saved": str(path), "tasks": sorted(preset.tasks)}

    @route("post", "/api/presets/{name}/load", status_code=202)
    def load_preset(name: PresetName) -> dict[str, Any]:
        """Apply presets/<name>.toml: one SetTask per task and a SetMpc, as the UI does."""
        try:
            preset = presets.load_preset(presets.preset_path(Path(presets_dir), name))
            commands = presets.preset_commands(preset)
        except presets.PresetError as exc:
            raise _BadValueError("name", name, str(exc)) from exc
        except ValidationError as exc:
            raise _BadValueError("name", name, cmds.describe_error(exc)) from exc
        known = snapshot().task_params
        for cmd in commands:
            if isinstance(cmd, cmds.SetTask):
                _require(
                    cmd.name in known,
                    "name",
                    name,
                    f"preset task {cmd.name!r} unknown; known: {list(known)}",
                )
        return {"queued": [submit(cmd)["queued"] for cmd in commands]}

    # --- runs and recordings ----------------------------------------------------------
    @route(
        "post",
        "/api/runs",
        status_code=202,
        responses={429: problem("too many runs queued"), 503: problem("no job manager")},
    )
    def post_run(req: RunRequest) -> dict[str, Any]:
        if jobs is None:
            raise HTTPException(503, "this server has no job manager")
        try:
            job_id = jobs.submit(
                req.robot or loop.robot.name, req.scenario, req.controller, req.duration_s
            )
        except BadJobError as exc:
            raise _BadValueError(exc.field, exc.value, str(exc)) from exc
        except JobQueueFullError as exc:
            raise HTTPException(429, str(exc)) from exc
        return {"id": job_id, **jobs.get(job_id)}

    @route("get", "/api/runs")
    def list_runs() -> list[dict[str, Any]]:
        return [] if jobs is None else jobs.list()

    @route("get", "/api/runs/{job_id}", responses={404: problem("no such run job")})
    def get_run(job_id: str) -> dict[str, Any]:
        if jobs is None:
            raise HTTPException(404, f"no run job {_text(job_id)!r}")
        try:
            return jobs.get(job_id)
        except UnknownJobError as exc:
            raise HTTPException(404, _text(str(exc))) from exc

    # --- sweeps (`wheelie sweep` as a background job) ----------------------------------
    made: list[SweepManager] = [sweeps] if sweeps is not None else []

    def sweep_manager() -> SweepManager:
        if not made:  # made on first use: an app that never sweeps starts no thread for it
            made.append(SweepManager(Path(runs_dir) / "sweeps"))
        return made[0]

    @route(
        "post",
        "/api/sweeps",
        status_code=202,
        responses={429: problem("too many sweeps queued")},
    )
    def post_sweep(req: SweepRequest) -> dict[str, Any]:
        """Queue a sweep: its points run in worker processes; progress in GET /api/sweeps/{id}."""
        manager = sweep_manager()
        try:
            sweep_id = manager.submit(req)
        except SpecError as exc:  # the handler of body errors: loc kept whole, value echoed short
            err = {"loc": ("body", *exc.loc), "msg": exc.why, "type": "value_error"}
            raise RequestValidationError([{**err, "input": exc.value}]) from exc
        except SweepQueueFullError as exc:
            raise HTTPException(429, str(exc)) from exc
        return {"id": sweep_id, **manager.get(sweep_id)}

    @route("get", "/api/sweeps")
    def list_sweeps() -> list[dict[str, Any]]:
        return sweep_manager().list() if made else []

    @route("get", "/api/sweeps/{sweep_id}", responses={404: problem("no such sweep")})
    def get_sweep(sweep_id: str) -> dict[str, Any]:
        """A sweep's status, points done and failed, progress, ETA, and at the end its summary."""
        try:
            if not made:
                raise UnknownSweepError(sweep_id)
            return made[0].get(sweep_id)
        except UnknownSweepError as exc:
            raise HTTPException(404, _text(str(exc))) from exc

    @route("get", "/api/recordings")
    def recordings() -> list[dict[str, Any]]:
        return list_recordings(runs_dir)

    return app


def resolve_policy(policy: AccessPolicy | None, token: str | None) -> AccessPolicy:
    """`policy`, or a loopback server's with `token`; refuses a `token` that is not the policy's."""
    if policy is None:
        return AccessPolicy.for_bind("127.0.0.1", token)
    if (token or None) not in (None, policy.token):
        raise ValueError("create_app: `token` differs from `policy.token`; pass one of them")
    return policy


def _body_names(model: Any) -> list[str]:
    """The robot's MuJoCo body names (world excluded): what `POST /api/push` may name."""
    names = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, model.nbody))
    return [n for n in names if n]


# --- access: Host / Origin / body size (middleware), token (dependencies) ---------------------
class _Guard:
    """ASGI middleware: Host and Origin (server.guard.AccessPolicy) and the body size, on every
    HTTP request before routing. The body is read here, at most `max_body_bytes` of it, and
    replayed to the app, so no route ever sees (or buffers) more."""

    def __init__(self, app: ASGIApp, policy: AccessPolicy, max_body_bytes: int = MAX_BODY_BYTES):
        self.app, self.policy, self.max_body_bytes = app, policy, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        refusal = self._refusal(scope)
        if refusal is None and scope["path"] in ESTOP_PATHS:
            await self.app(scope, receive, send)
            return
        body = b""
        if refusal is None:
            read, refusal = await _read_body(receive, self.max_body_bytes)
            if read is None:  # the client went away
                return
            body = read
        if refusal is not None:
            status, why = refusal
            await JSONResponse({"detail": why}, status_code=status)(scope, receive, send)
            return
        await self.app(scope, _replay(body, receive), send)

    def _refusal(self, scope: Scope) -> tuple[int, str] | None:
        headers = Headers(scope=scope)
        host = headers.get("host")
        try:
            self.policy.check_host(host)
            if scope["method"] in MUTATING_METHODS:
                self.policy.check_origin(headers.get("origin"), host)
        except GuardError as exc:
            return exc.status, _text(str(exc))
        if scope["path"] in ESTOP_PATHS:
            return None
        return _length_refusal(headers.get("content-length"), self.max_body_bytes)


def _length_refusal(value: str | None, limit: int) -> tuple[int, str] | None:
    if value is None:
        return None
    if not value.strip().isdigit():
        return 400, f"Content-Length {_text(value)!r} is not a byte count"
    if int(value) > limit:
        return 413, f"body of {int(value)} bytes exceeds the {limit}-byte limit"
    return None


async def _read_body(receive: Receive, limit: int) -> tuple[bytes | None, tuple[int, str] | None]:
    """(body, None), (b"", (413, why)) once more than `limit` bytes arrive (chunked bodies
    have no Content-Length), or (None, None) if the client disconnected."""
    chunks, size = [], 0
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None, None
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            return b"", (413, f"body exceeds the {limit}-byte limit")
        chunks.append(chunk)
        if not message.get("more_body", False):
            return b"".join(chunks), None


def _replay(body: bytes, receive: Receive) -> Receive:
    """A `receive` that gives the app the body read already, then the client's own events."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if sent:
            return await receive()
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return replay


class RouteGuard:
    """The token check of one kind of call: FastAPI dependencies and their documented 401.
    Without a token to check there is neither (the spec declares no auth that is not there)."""

    def __init__(self, token: str | None):
        self.token = token
        self.dependencies = [] if token is None else [Depends(bearer_auth(token))]
        self.responses = {} if token is None else dict(AUTH_RESPONSES)


def write_guard(policy: AccessPolicy) -> RouteGuard:
    """Mutating calls: the token whenever the server has one."""
    return RouteGuard(policy.token)


def read_guard(policy: AccessPolicy) -> RouteGuard:
    """GETs under /api: the token only where the policy asks for it (a non-loopback bind)."""
    return RouteGuard(policy.token if policy.token_required_for_reads else None)


def bearer_auth(token: str | None):
    """FastAPI dependency: the bearer token is required only when the server has one."""
    checker = AccessPolicy(token=token)

    def check(creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:  # noqa: B008
        if not checker.token_ok(None if creds is None else creds.credentials):
            raise HTTPException(
                401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
            )

    return check


# --- 422s: readable, JSON-safe, short ---------------------------------------------------------
class _BadValueError(Exception):
    """A well-formed value the served robot/controller does not know (unknown task name...)."""

    def __init__(self, field: str, value: Any, why: str):
        super().__init__(f"{field}={_echo(value)!r}: {why}")
        self.field, self.value, self.why = field, value, why


def _require(ok: bool, field: str, value: Any, why: str) -> None:
    if not ok:
        raise _BadValueError(field, value, why)


async def _bad_value(request: Request, exc: _BadValueError) -> JSONResponse:
    detail = [
        {
            "loc": ["body", *exc.field.split(".")],
            "msg": _text(exc.why, 2000),
            "type": "unknown_name",
            "input": _echo(exc.value),
        }
    ]
    return JSONResponse(
        status_code=422, content={"message": _text(str(exc), 4000), "detail": detail}
    )


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with a readable message. The default handler echoes the input (the whole body, twice
    for a top-level error), and an input of NaN/∞ or a lone surrogate cannot be written as
    JSON (it would become a 500): each input is made JSON-safe and cut to MAX_ECHO_CHARS."""
    errors = exc.errors()
    detail, parts = [], []
    for err in errors[:MAX_ECHO_ERRORS]:
        loc = [p if isinstance(p, int) else _text(str(p)) for p in err.get("loc", ())]
        field = ".".join(str(p) for p in loc if p != "body") or "(body)"
        value = _echo(err.get("input"))
        msg = _text(str(err.get("msg")))
        parts.append(f"{field}={value!r}: {msg}")
        detail.append({"loc": loc, "msg": msg, "type": str(err.get("type")), "input": value})
    if len(errors) > MAX_ECHO_ERRORS:
        parts.append(f"... and {len(errors) - MAX_ECHO_ERRORS} more")
    return JSONResponse(status_code=422, content={"message": "; ".join(parts), "detail": detail})


def _echo(value: Any) -> Any:
    """A JSON-safe echo of an input, at most MAX_ECHO_CHARS of JSON: small values as they are
    (non-finite floats as strings), a longer string cut, a longer container as its JSON text,
    cut."""
    if isinstance(value, str):
        return _text(value)
    safe = _jsonable(value, depth=8)
    text = json.dumps(safe, ensure_ascii=False)
    return safe if len(text) <= MAX_ECHO_CHARS else f"{text[:MAX_ECHO_CHARS]}… (cut)"


def _jsonable(value: Any, depth: int) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return _text(value, 2 * MAX_ECHO_CHARS)
    if value is None or isinstance(value, (bool, int, float)):
        return value
    if depth <= 0:  # a deeply nested input: json.dumps would recurse as deep
        return "…"
    if isinstance(value, dict):
        items = list(value.items())[:MAX_ECHO_CHARS]
        return {_text(str(k)): _jsonable(v, depth - 1) for k, v in items}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, depth - 1) for v in list(value)[:MAX_ECHO_CHARS]]
    return _text(repr(value))


def _text(value: str, limit: int = MAX_ECHO_CHARS) -> str:
    """`value` writable as UTF-8 (a lone surrogate becomes `\\ud800`), cut to `limit` chars."""
    safe = value.encode("utf-8", "backslashreplace").decode("utf-8")
    return safe if len(safe) <= limit else f"{safe[:limit]}… ({len(safe)} chars)"
