"""Background headless scenario runs (`POST /api/runs`), one at a time, each in its own process.

A separate process, not a thread: a run steps its own sim as fast as it can, and in this process
it would compete for the GIL with the 1 kHz interactive loop. The child calls
`server.runner.run_scenario(robot_name, scenario_name, controller=..., duration_s=...,
out_dir=..., progress=callable(fraction)) -> dict` (the same metrics as `wheelie run`) and
reports progress and the result over a multiprocessing queue.

    jobs = JobManager(runs_dir="runs")
    job_id = jobs.submit("krang", "cup-tray", controller="hierarchical")
    jobs.get(job_id)  # {"id", "status": queued|running|done|failed, "progress", "metrics", ...}
"""

from __future__ import annotations

import importlib
import itertools
import multiprocessing as mp
import queue
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from robots import list_robots, list_scenarios

CONTROLLERS = ("hierarchical", "decoupled")
DEFAULT_RUNNER = "server.runner:run_scenario"


class JobError(Exception):
    """Base of the job errors (server package)."""


class UnknownJobError(JobError):
    def __init__(self, job_id: str):
        super().__init__(f"no run job {job_id!r}")
        self.job_id = job_id


class JobQueueFullError(JobError):
    """Too many runs queued or running: each one is minutes of a CPU; the API answers 429."""

    def __init__(self, pending: int, max_pending: int):
        super().__init__(
            f"{pending} runs already queued or running (at most {max_pending}); "
            "wait for one to finish"
        )
        self.pending, self.max_pending = pending, max_pending


class BadJobError(JobError):
    """A run request naming a robot, scenario or controller that does not exist."""

    def __init__(self, field: str, value: str, message: str):
        super().__init__(message)
        self.field, self.value = field, value


@dataclass
class Job:
    id: str
    robot: str
    scenario: str
    controller: str
    duration_s: float | None
    out_dir: str
    status: str = "queued"  # queued | running | done | failed
    progress: float = 0.0
    metrics: dict[str, Any] | None = None
    error: str | None = None
    created: str = field(default_factory=lambda: datetime.now().isoformat())
    started: str | None = None
    finished: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class JobManager:
    def __init__(
        self,
        runs_dir: Path | str = "runs",
        max_wall_s: float = 3600.0,
        runner: str = DEFAULT_RUNNER,
        max_pending: int = 8,
    ):
        """`runner`: "module:function" the child process calls (tests pass their own).
        `max_pending`: at most this many jobs queued or running; `submit` refuses more."""
        self.runs_dir = Path(runs_dir)
        self.runner = runner
        self.max_wall_s = max_wall_s
        self.max_pending = max_pending
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._ids = itertools.count(1)
        self._ctx = mp.get_context("spawn")  # no fork of a process that holds threads / GL
        self._process: Any = None
        self._closed = False
        self._worker = threading.Thread(target=self._work, name="run-jobs", daemon=True)
        self._worker.start()

    def submit(
        self,
        robot: str,
        scenario: str,
        controller: str = "hierarchical",
        duration_s: float | None = None,
    ) -> str:
        """Queue a run; raises BadJobError (unknown names) or JobQueueFullError."""
        self._check(robot, scenario, controller)
        job_id = f"{datetime.now():%Y%m%d-%H%M%S}-{next(self._ids)}"
        out_dir = self.runs_dir / f"{job_id}-{robot}-{scenario}"
        job = Job(job_id, robot, scenario, controller, duration_s, str(out_dir))
        with self._lock:  # count and insert under one lock: concurrent submits can't overshoot
            pending = sum(j.status in ("queued", "running") for j in self._jobs.values())
            if pending >= self.max_pending:
                raise JobQueueFullError(pending, self.max_pending)
            self._jobs[job_id] = job
        self._queue.put(job_id)
        return job_id

    def get(self, job_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise UnknownJobError(job_id)
            return job.to_dict()

    def list(self) -> list[dict[str, Any]]:
        with self._lock:
            return [j.to_dict() for j in self._jobs.values()]

    def close(self) -> None:
        self._closed = True
        self._queue.put(None)
        if self._process is not None and self._process.is_alive():
            self._process.terminate()
        self._worker.join(5)

    @staticmethod
    def _check(robot: str, scenario: str, controller: str) -> None:
        if robot not in list_robots():
            known = ", ".join(list_robots())
            raise BadJobError("robot", robot, f"unknown robot {robot!r}; known: {known}")
        if scenario not in list_scenarios(robot):
            known = ", ".join(list_scenarios(robot))
            raise BadJobError(
                "scenario", scenario, f"unknown scenario {scenario!r} for {robot}; known: {known}"
            )
        if controller not in CONTROLLERS:
            known = ", ".join(CONTROLLERS)
            raise BadJobError(
                "controller", controller, f"unknown controller {controller!r}; known: {known}"
            )

    # --- worker thread ----------------------------------------------------------------
    def _work(self) -> None:
        while True:
            job_id = self._queue.get()
            if job_id is None or self._closed:
                return
            self._run(job_id)

    def _update(self, job_id: str, **changes: Any) -> None:
        with self._lock:
            job = self._jobs[job_id]
            for key, value in changes.items():
                setattr(job, key, value)

    def _run(self, job_id: str) -> None:
        with self._lock:
            job = self._jobs[job_id]
            spec = {
                k: getattr(job, k)
                for k in ("robot", "scenario", "controller", "duration_s", "out_dir")
            }
            spec["runner"] = self.runner
        self._update(job_id, status="running", started=datetime.now().isoformat())
        reports = self._ctx.Queue()
        self._process = self._ctx.Process(target=_child_main, args=(spec, reports), daemon=True)
        self._process.start()
        status, payload = self._follow(job_id, reports)
        self._process.join(5)
        changes: dict[str, Any] = {"status": status, "finished": datetime.now().isoformat()}
        if status == "done":
            changes.update(metrics=payload, progress=1.0)
        else:
            changes["error"] = payload
        self._update(job_id, **changes)

    def _follow(self, job_id: str, reports: Any) -> tuple[str, Any]:
        deadline = time.monotonic() + self.max_wall_s
        while time.monotonic() < deadline:
            try:
                kind, payload = reports.get(timeout=0.2)
            except queue.Empty:
                if not self._process.is_alive():
                    code = self._process.exitcode
                    return "failed", f"run process exited with code {code} without a result"
                continue
            if kind == "progress":
                self._update(job_id, progress=min(1.0, max(0.0, float(payload))))
            else:
                return kind, payload
        self._process.terminate()
        return "failed", f"run exceeded {self.max_wall_s:.0f} s of wall time"


def _child_main(spec: dict[str, Any], reports: Any) -> None:
    """Runs in the child process: scenario run → ("done", metrics) | ("failed", message)."""
    module_name, _, function_name = spec["runner"].partition(":")
    try:
        run_scenario = getattr(importlib.import_module(module_name), function_name)
    except (ImportError, AttributeError) as exc:
        reports.put(("failed", f"runner unavailable: {spec['runner']} ({exc})"))
        return
    try:
        Path(spec["out_dir"]).mkdir(parents=True, exist_ok=True)
        metrics = run_scenario(
            spec["robot"],
            spec["scenario"],
            controller=spec["controller"],
            duration_s=spec["duration_s"],
            out_dir=spec["out_dir"],
            progress=lambda fraction: reports.put(("progress", float(fraction))),
        )
        reports.put(("done", _jsonable(metrics)))
    except Exception as exc:  # noqa: BLE001 — the parent gets the evidence instead of a dead pipe
        reports.put(("failed", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=5)}"))


def _jsonable(value: Any) -> Any:
    from server.loop import jsonable

    return jsonable(value)
