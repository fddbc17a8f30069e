"""HTTP API (FastAPI): every UI control has a twin here, through the same command path.

Each mutating endpoint validates its body as a `server.commands` model and calls `loop.submit`;
nothing here touches the sim or the controller. Commands are applied by the loop between ticks,
so a mutating call answers 202 (queued); `GET /api/state` shows the effect within a few ms.
Names the models cannot check (task, end-effector, body, MPC parameter) are checked here against
the latest snapshot so a client gets a 422 right away; the loop checks them again.

Errors: 422 `{"message": "field=value: why; ...", "detail": [...]}` for bad bodies — including
NaN / ±∞ (Python's json accepts the `NaN` and `1e999` tokens; the models reject them) — unknown
fields and out-of-range values; 401 without the bearer token when one is configured.
OpenAPI at /docs.
"""

from __future__ import annotations

import hmac
import math
from pathlib import Path
from typing import Any, Literal

import mujoco
from fastapi import Body, Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from robots import list_robots, list_scenarios
from server import commands as cmds
from server.jobs import BadJobError, JobManager, UnknownJobError
from server.recording import RUNS_DIR, list_recordings

_bearer = HTTPBearer(auto_error=False, description="required when the server has a --token")


class RunRequest(BaseModel):
    """A headless scenario run (`wheelie run`) as a background job."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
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
) -> FastAPI:
    """`loop`: anything with submit(cmd), snapshot() and robot (SimLoop, RemoteLoop, ReplayLoop).
    `presets_dir`: where the task presets live (the UI's folder: web.ui.DEFAULT_PRESETS_DIR)."""
    app = FastAPI(
        title="Wheelie",
        version="0.1.0",
        description="Whole-body control of wheeled humanoids: sim loop API.",
    )
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(_BadValueError, _bad_value)
    auth = Depends(bearer_auth(token))

    def submit(cmd: cmds.Command) -> dict[str, Any]:
        loop.submit(cmd)
        return {"queued": cmds.command_to_dict(cmd), "seq": loop.snapshot().seq}

    def snapshot() -> Any:
        return loop.snapshot()

    # --- reading ----------------------------------------------------------------------
    @app.get("/api/health")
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

    @app.get("/api/state")
    def state() -> dict[str, Any]:
        return snapshot().to_dict()

    @app.get("/api/tasks")
    def get_tasks() -> dict[str, Any]:
        return snapshot().task_params

    @app.get("/api/scenario")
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
    @app.put("/api/scenario", status_code=202, dependencies=[auth])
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
    @app.put("/api/tasks", status_code=202, dependencies=[auth])
    def put_tasks(body: cmds.SetTask | list[cmds.SetTask]) -> dict[str, Any]:
        items = body if isinstance(body, list) else [body]
        known = snapshot().task_params
        for item in items:
            _require(item.name in known, "name", item.name, f"unknown task; known: {list(known)}")
        return {"queued": [submit(item)["queued"] for item in items]}

    @app.put("/api/goal", status_code=202, dependencies=[auth])
    def put_goal(cmd: cmds.SetGoal) -> dict[str, Any]:
        return submit(cmd)

    @app.put("/api/ee-target", status_code=202, dependencies=[auth])
    def put_ee_target(cmd: cmds.SetEeTarget) -> dict[str, Any]:
        known = list(loop.robot.frames.get("end_effectors", {}))
        _require(cmd.name in known, "name", cmd.name, f"unknown end-effector; known: {known}")
        return submit(cmd)

    @app.put("/api/gaze", status_code=202, dependencies=[auth])
    def put_gaze(cmd: cmds.SetGaze) -> dict[str, Any]:
        site = loop.robot.frames.get("gaze_site")
        _require(bool(site), "point", list(cmd.point), f"{loop.robot.name} has no gaze site")
        return submit(cmd)

    @app.put("/api/drive", status_code=202, dependencies=[auth])
    def put_drive(cmd: cmds.SetDrive) -> dict[str, Any]:
        return submit(cmd)

    @app.delete("/api/drive", status_code=202, dependencies=[auth])
    def delete_drive() -> dict[str, Any]:
        return submit(cmds.ClearDrive())

    @app.put("/api/mpc", status_code=202, dependencies=[auth])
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
    @app.post("/api/reset", status_code=202, dependencies=[auth])
    def reset() -> dict[str, Any]:
        return submit(cmds.Reset())

    @app.post("/api/pause", status_code=202, dependencies=[auth])
    def pause() -> dict[str, Any]:
        return submit(cmds.Pause())

    @app.post("/api/resume", status_code=202, dependencies=[auth])
    def resume() -> dict[str, Any]:
        return submit(cmds.Resume())

    @app.post("/api/step", status_code=202, dependencies=[auth])
    def step(cmd: cmds.Step | None = Body(None)) -> dict[str, Any]:  # noqa: B008 — FastAPI idiom
        return submit(cmd or cmds.Step())

    @app.post("/api/speed", status_code=202, dependencies=[auth])
    def speed(cmd: cmds.SetSpeed) -> dict[str, Any]:
        return submit(cmd)

    @app.post("/api/push", status_code=202, dependencies=[auth])
    def push(cmd: cmds.Push) -> dict[str, Any]:
        model = loop.robot.mj_model
        exists = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, cmd.body) >= 0
        _require(exists, "body", cmd.body, f"no such body in {loop.robot.name}")
        return submit(cmd)

    @app.post("/api/controller", status_code=202, dependencies=[auth])
    def controller(cmd: cmds.SetController) -> dict[str, Any]:
        return submit(cmd)

    @app.post("/api/compare", status_code=202, dependencies=[auth])
    def compare(cmd: cmds.SetCompare) -> dict[str, Any]:
        return submit(cmd)

    @app.post("/api/seek", status_code=202, dependencies=[auth])
    def seek(cmd: cmds.Seek) -> dict[str, Any]:
        """Replay only (`wheelie replay`); a live loop rejects it."""
        return submit(cmd)

    # --- task presets (the UI's Presets folder) ---------------------------------------
    @app.get("/api/presets")
    def get_presets() -> list[str]:
        from web import presets

        return presets.list_presets(Path(presets_dir))

    @app.put("/api/presets/{name}", dependencies=[auth])
    def save_preset(name: str) -> dict[str, Any]:
        """Save the live task parameters and MPC settings as presets/<name>.toml."""
        from web import presets

        snap = snapshot()
        try:
            path = presets.preset_path(Path(presets_dir), name)
            preset = presets.preset_from_snapshot(snap.robot, snap.task_params, snap.mpc_params)
            presets.save_preset(path, preset)
        except presets.PresetError as exc:
            raise _BadValueError("name", name, str(exc)) from exc
        return {"saved": str(path), "tasks": sorted(preset.tasks)}

    @app.post("/api/presets/{name}/load", status_code=202, dependencies=[auth])
    def load_preset(name: str) -> dict[str, Any]:
        """Apply presets/<name>.toml: one SetTask per task and a SetMpc, as the UI does."""
        from web import presets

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
    @app.post("/api/runs", status_code=202, dependencies=[auth])
    def post_run(req: RunRequest) -> dict[str, Any]:
        if jobs is None:
            raise HTTPException(503, "this server has no job manager")
        try:
            job_id = jobs.submit(
                req.robot or loop.robot.name, req.scenario, req.controller, req.duration_s
            )
        except BadJobError as exc:
            raise _BadValueError(exc.field, exc.value, str(exc)) from exc
        return {"id": job_id, **jobs.get(job_id)}

    @app.get("/api/runs")
    def list_runs() -> list[dict[str, Any]]:
        return [] if jobs is None else jobs.list()

    @app.get("/api/runs/{job_id}")
    def get_run(job_id: str) -> dict[str, Any]:
        if jobs is None:
            raise HTTPException(404, f"no run job {job_id!r}")
        try:
            return jobs.get(job_id)
        except UnknownJobError as exc:
            raise HTTPException(404, str(exc)) from exc

    @app.get("/api/recordings")
    def recordings() -> list[dict[str, Any]]:
        return list_recordings(runs_dir)

    return app


class _BadValueError(Exception):
    """A well-formed value the served robot/controller does not know (unknown task name...)."""

    def __init__(self, field: str, value: Any, why: str):
        super().__init__(f"{field}={value!r}: {why}")
        self.field, self.value, self.why = field, value, why


def _require(ok: bool, field: str, value: Any, why: str) -> None:
    if not ok:
        raise _BadValueError(field, value, why)


async def _bad_value(request: Request, exc: _BadValueError) -> JSONResponse:
    detail = [
        {
            "loc": ["body", *exc.field.split(".")],
            "msg": exc.why,
            "type": "unknown_name",
            "input": _safe(exc.value),
        }
    ]
    return JSONResponse(status_code=422, content={"message": str(exc), "detail": detail})


def bearer_auth(token: str | None):
    """FastAPI dependency: the bearer token is required only when the server has one."""

    def check(creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:  # noqa: B008
        if token is None:
            return
        given = "" if creds is None else creds.credentials
        if not hmac.compare_digest(given.encode(), token.encode()):
            raise HTTPException(
                401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
            )

    return check


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with a readable message. The default handler echoes the input, and an input of NaN/∞
    cannot be written as strict JSON (it would become a 500): inputs are made JSON-safe."""
    detail, parts = [], []
    for err in exc.errors():
        loc = [str(p) for p in err.get("loc", ())]
        field = ".".join(p for p in loc if p != "body") or "(body)"
        value = _safe(err.get("input"))
        parts.append(f"{field}={value!r}: {err.get('msg')}")
        detail.append(
            {"loc": loc, "msg": str(err.get("msg")), "type": str(err.get("type")), "input": value}
        )
    return JSONResponse(status_code=422, content={"message": "; ".join(parts), "detail": detail})


def _safe(value: Any) -> Any:
    """JSON-safe echo of an input: non-finite floats as strings, containers recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_safe(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return repr(value)
