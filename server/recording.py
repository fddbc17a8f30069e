"""MCAP recordings of sessions and runs in Foxglove's schemas: Foxglove opens them and shows the
robot in 3D, its joints by name and the controller's diagnostics by field.

    rec = Recorder.open_session("krang", "cup-tray")   # runs/<timestamp>-krang-cup-tray.mcap
    rec.record_state(t_s, qpos, qvel, tau_nm)          # any thread, never blocks
    rec.record_command(t_s, {"type": "set_drive", ...}, reason=None)  # reason: why rejected
    rec.record_diagnostics(t_s, {...})
    rec.record_views(t_s, targets, plan_xy, mpc_pred_xy)  # goal / ee / gaze, DDP plan, MPC path
    rec.record_parameters({...}); rec.record_metrics({...})
    rec.close()
    for topic, t_s, message in read_recording(path): ...

Channels: the table of server.foxglove_messages (/tf, /scene, /joints, /state, /diagnostics,
/commands, /markers/*). /state and /joints are written at `rate_hz` of sim time at most
(`--record-rate`; producers may call every tick), /tf and /diagnostics at 100 Hz at most (the 3D
view needs no more; the MPC runs at 100 Hz), /markers/mpc at 10 Hz, the targets and the plan
when they change.

MCAP conventions: log time = wall-clock time [ns since the epoch] when the sample was taken (one
log time for all messages of a sample), sim time inside the messages; per-channel sequence
numbers from 1; run information in metadata records (`wheelie.run` at the start: robot,
scenario, controller, commit, record rate; `wheelie.parameters`; a run's `wheelie.metrics`;
`wheelie.session` at close); the robot's MJCF as loaded (scene options applied) and its
robot.toml (and the scenario's TOML) as attachments; summary and indexes written on close.

Crash tolerance: the writer thread finishes a chunk and flushes the file every `flush_period_s`
(0.5 s), so a killed process loses at most that much (and the <= 50 ms of samples queued).
`read_recording` / `read_file` read a file without its summary (a killed writer) up to its
last complete chunk and say what they recovered;
`wheelie recover FILE` (server.recording_recover) rewrites such a file with its summary.
Files of older versions (JSON /state, /meta channels) read the same way.
"""

from __future__ import annotations

import functools
import json
import logging
import queue
import struct
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import foxglove
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from server import foxglove_messages as fx

log = logging.getLogger(__name__)

RUNS_DIR = Path("runs")
REPO_DIR = Path(__file__).resolve().parents[1]
DEFAULT_RATE_HZ = 100.0  # docs/recordings.md: size per minute and loop cost at 100 / 1000 Hz
DIAGNOSTICS_MAX_HZ = 100.0
TF_MAX_HZ = 100.0  # /tf is the costliest channel (kinematics, ~2 kB), and the 3D view needs no more
RUN_METADATA = "wheelie.run"
CHUNK_SIZE_BYTES = 512 * 1024
BATCH_PERIOD_S = 0.05  # the writer sleeps this long between bursts of samples


class RecordingError(Exception):
    """Base of the recording errors (recording, recovery, replay, the live Foxglove server)."""


class NotMcapError(RecordingError):
    """A file that is not MCAP (no magic at its start)."""


def session_path(robot: str, scenario: str | None, runs_dir: Path | str = RUNS_DIR) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path(runs_dir) / f"{stamp}-{robot}-{scenario or 'free'}.mcap"


MAX_RATE_HZ = 1000.0  # the control rate: a faster recording repeats ticks


def record_rate_hz(text: str) -> float:
    """argparse type of --record-rate: a rate in (0, 1000] Hz."""
    import argparse

    try:
        rate = float(text)
    except ValueError:
        rate = float("nan")
    if not 0.0 < rate <= MAX_RATE_HZ:
        raise argparse.ArgumentTypeError(f"{text!r}: a rate in (0, {MAX_RATE_HZ:g}] Hz")
    return rate


# --- command naming ---------------------------------------------------------------------------
def canonical_command(command: Mapping[str, Any]) -> dict[str, Any]:
    """One naming for every recorder and reader: server.commands' type names ("set_goal").
    Older files and transports used others: the class name ("SetGoal", `wheelie run` before
    this) and the Zenoh kinds ("remote/goal", the app driving a bridge) map to it; a remote
    command keeps `"via": "remote"`."""
    from server import commands as cmds

    out = dict(command)
    kind = str(out.get("type", ""))
    by_class = {cls.__name__: name for cls, name in cmds.COMMAND_NAMES.items()}
    if kind in by_class:
        out["type"] = by_class[kind]
    elif kind.startswith("remote/"):
        out.update(_remote_command(kind.removeprefix("remote/"), out))
    return out


_REMOTE_KINDS = {
    "drive": "set_drive",
    "goal": "set_goal",
    "ee-target": "set_ee_target",
    "gaze": "set_gaze",
}


def _remote_command(kind: str, body: dict[str, Any]) -> dict[str, Any]:
    tasks = body.get("tasks")
    if kind == "tasks" and isinstance(tasks, list) and len(tasks) == 1:
        body.pop("tasks")
        return {"type": "set_task", **tasks[0], "via": "remote"}
    return {"type": _REMOTE_KINDS.get(kind, kind), "via": "remote"}


# --- writing ----------------------------------------------------------------------------------
class Recorder:
    """Writes an MCAP file from a background thread; `record_*` only enqueue (and decimate).

    meta: run information (robot, scenario, controller, tray, cup, ...) for the `wheelie.run`
    metadata record; robot: a robots.Robot for /tf, /joints, /scene and the attachments (None:
    loaded by the writer thread from meta's robot, tray and cup; unknown: state only)."""

    def __init__(
        self,
        path: Path | str,
        meta: dict[str, Any] | None = None,
        flush_period_s: float = 0.5,
        *,
        robot: Any | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
    ):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta or {})
        self.rate_hz = float(rate_hz)
        self.dropped = 0
        self._flush_period_s = flush_period_s
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._last_state_t_s: float | None = None
        self._last_diag_t_s: float | None = None
        self._writer = _McapSink(self.path)
        self._thread = threading.Thread(
            target=self._run, args=(robot,), name="mcap-writer", daemon=True
        )
        self._thread.start()

    @classmethod
    def open_session(
        cls,
        robot: str,
        scenario: str | None,
        runs_dir: Path | str = RUNS_DIR,
        rate_hz: float = DEFAULT_RATE_HZ,
        **meta: Any,
    ) -> Recorder:
        return cls(
            session_path(robot, scenario, runs_dir),
            {"robot": robot, "scenario": scenario, **meta},
            rate_hz=rate_hz,
        )

    # --- producers (any thread) -------------------------------------------------------
    def record_state(self, t_s: float, qpos: Any, qvel: Any, tau: Any | None = None) -> None:
        """qpos, qvel (MuJoCo's) and the actuator torques [N·m] at sim time t_s; calls closer
        than 1/rate_hz of sim time to the last recorded one are dropped (a reset, time going
        back, starts again)."""
        if not self._due(t_s, self._last_state_t_s, self.rate_hz):
            return
        self._last_state_t_s = t_s
        parts = (qpos, qvel) if tau is None else (qpos, qvel, tau)
        flat = np.concatenate(parts, dtype=float)  # one copy of the three: the loop pays it
        self._put(("state", t_s, flat, len(qpos), len(qvel)))

    def record_command(self, t_s: float, command: dict[str, Any], reason: str | None) -> None:
        self._put(("command", t_s, canonical_command(command), reason))

    def record_diagnostics(self, t_s: float, diagnostics: Mapping[str, Any]) -> None:
        if not self._due(t_s, self._last_diag_t_s, DIAGNOSTICS_MAX_HZ):
            return
        self._last_diag_t_s = t_s
        self._put(("diagnostics", t_s, dict(diagnostics)))

    def record_views(
        self,
        t_s: float,
        targets: Mapping[str, Any] | None = None,
        plan_xy: Any | None = None,
        mpc_pred_xy: Any | None = None,
    ) -> None:
        """What the UI draws besides the robot: targets (a Snapshot's `targets`), the DDP plan's
        and the MPC prediction's ground paths (world x, y [m]). Written when they change."""
        self._put(("views", t_s, targets, plan_xy, mpc_pred_xy))

    def record_parameters(self, parameters: Mapping[str, Any]) -> None:
        """The controller's parameters (tasks, MPC) as the `wheelie.parameters` metadata."""
        self._put(("metadata", "wheelie.parameters", dict(parameters)))

    def record_metrics(self, metrics: Mapping[str, Any]) -> None:
        """A run's metrics (`wheelie run`'s metrics.json) as the `wheelie.metrics` metadata."""
        self._put(("metadata", "wheelie.metrics", dict(metrics)))

    _due = staticmethod(fx.due)

    def _put(self, item: tuple) -> None:
        if self._closed or not self._thread.is_alive():  # closed, or the writer died (disk?)
            self.dropped += 1
            return
        self._queue.put((time.time_ns(), item))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join(10)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- writer thread ----------------------------------------------------------------
    def _run(self, robot: Any | None) -> None:
        writer = _SampleWriter(self._writer, self.meta, self.rate_hz)
        try:
            writer.start(robot)
            self._drain(writer)
        except Exception:  # noqa: BLE001 — a writer error must not pass silently
            log.exception("recording %s failed", self.path)
        finally:
            writer.finish(self.dropped)

    def _drain(self, writer: _SampleWriter) -> None:
        """Samples in bursts: take what is queued, write it, sleep BATCH_PERIOD_S (the queue
        holds ~50 ms of samples meanwhile): fewer wake-ups and GIL handovers than a sample at a
        time, each of which costs the loop thread the GIL too."""
        next_flush = time.monotonic() + self._flush_period_s
        while True:
            batch = self._batch(max(0.0, next_flush - time.monotonic()))
            closing = bool(batch) and batch[-1] is None
            writer.write_batch(batch[:-1] if closing else batch)
            if closing:
                return
            if time.monotonic() >= next_flush:
                self._writer.flush()  # finish the chunk: what is on disk is readable
                next_flush = time.monotonic() + self._flush_period_s
            time.sleep(BATCH_PERIOD_S)

    def _batch(self, timeout_s: float) -> list:
        """Everything queued, waiting up to timeout_s for a first item ([] if none came)."""
        try:
            batch = [self._queue.get(timeout=timeout_s)]
        except queue.Empty:
            return []
        while batch[-1] is not None:
            try:
                batch.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return batch


class _McapSink:
    """The foxglove-sdk MCAP writer of one file (its own Context: files never share channels)
    and its channels, created on first use."""

    def __init__(self, path: Path):
        self.context = foxglove.Context()
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd,
            chunk_size=CHUNK_SIZE_BYTES,
            compression_threads=0,  # compress on the writer thread: the loop keeps its cores
            profile="",
        )
        self._mcap = foxglove.open_mcap(
            str(path), allow_overwrite=True, context=self.context, writer_options=options
        )
        self._channels: dict[str, foxglove.Channel] = {}

    def channel(self, topic: str, schema: foxglove.Schema | None = None) -> foxglove.Channel:
        if topic not in self._channels:
            schema = schema or fx.PROTOBUF_TOPICS[topic]
            encoding = "json" if schema.encoding == "jsonschema" else schema.encoding
            self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding=encoding, context=self.context
            )
        return self._channels[topic]

    def has(self, topic: str) -> bool:
        return topic in self._channels

    def log(self, topic: str, data: bytes, wall_ns: int) -> None:
        # the SDK channel's `base` logs bytes as they are: Channel.log first reads the channel's
        # encoding through a Rust property, ~2 µs a message at 1 kHz
        self.channel(topic).base.log(data, wall_ns, None)

    def metadata(self, name: str, values: Mapping[str, Any]) -> None:
        self._mcap.write_metadata(name, metadata_strings(values))

    def attach(self, name: str, media_type: str, data: bytes, wall_ns: int) -> None:
        self._mcap.attach(
            log_time=wall_ns, create_time=wall_ns, name=name, media_type=media_type, data=data
        )

    def flush(self) -> None:
        self._mcap.flush()

    def close(self) -> None:
        self._mcap.close()


def _layout(item: tuple) -> tuple[int, int, int]:
    """A queued state item's (nq, nv, values): samples of one layout encode together."""
    _, _, flat, nq, nv = item
    return nq, nv, len(flat)


def metadata_strings(values: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata values are strings: strings as they are, the rest as JSON (None: null)."""
    return {
        str(k): v if isinstance(v, str) else json.dumps(v, default=fx._json_default)
        for k, v in values.items()
    }


class _SampleWriter:
    """The writer thread's side: turns queued samples into the channels' messages."""

    def __init__(self, sink: _McapSink, meta: dict[str, Any], rate_hz: float):
        self.sink, self.meta, self.rate_hz = sink, meta, rate_hz
        self.frames: fx.SceneFrames | None = None
        self.started_ns = time.time_ns()
        self.last_sim_time_s = 0.0
        self.counts: dict[str, int] = {}
        self._views = fx.MarkerState()
        self._last_tf_t_s: float | None = None
        self._states: dict[tuple[int, int, int], fx.StatesEncoder] = {}

    def start(self, robot: Any | None) -> None:
        robot = robot if robot is not None else _load_robot(self.meta)
        self.sink.metadata(RUN_METADATA, self._run_metadata(robot))
        for topic in ("/state", "/commands"):  # in every file, even a silent one
            self.sink.channel(topic, None if topic == "/state" else _COMMAND_SCHEMA)
        if robot is None:
            return
        self.frames = fx.SceneFrames.of_robot(robot)
        for name, media_type, data in _robot_attachments(robot, self.meta.get("scenario")):
            self.sink.attach(name, media_type, data, self.started_ns)
        self._log("/scene", self.frames.scene(self.started_ns), self.started_ns)

    def _run_metadata(self, robot: Any | None) -> dict[str, Any]:
        info = {
            "started": datetime.fromtimestamp(self.started_ns / 1e9).astimezone().isoformat(),
            "record_rate_hz": self.rate_hz,
            **source_version(),
            **self.meta,
        }
        if robot is not None:
            info.setdefault("tray", robot.scene.tray)
            info.setdefault("cup", robot.scene.cup)
            info["nq"], info["nv"], info["nu"] = (
                robot.mj_model.nq,
                robot.mj_model.nv,
                robot.mj_model.nu,
            )
        return info

    def write_batch(self, items: list[tuple]) -> None:
        """Queued (wall_ns, item): the state samples first, those of one layout encoded at once
        (two compiled calls for them all: at 1 kHz a sample alone cost ~5x), then the rest in
        order. Each channel keeps its order; MCAP readers that want one timeline across
        channels sort by log time (chunks are indexed)."""
        runs: dict[tuple[int, int, int], list[tuple]] = {}
        for wall_ns, item in items:
            if item[0] == "state":
                runs.setdefault(_layout(item), []).append((wall_ns, item))
        for run in runs.values():
            self._write_states(run)
        for wall_ns, item in items:
            if item[0] != "state":
                self.write(wall_ns, item)

    def write(self, wall_ns: int, item: tuple) -> None:
        kind, *args = item
        if kind == "state":
            self._write_states([(wall_ns, item)])
        elif kind == "metadata":
            self.sink.metadata(*args)
        else:
            getattr(self, f"_write_{kind}")(wall_ns, *args)

    def _write_states(self, run: list[tuple]) -> None:
        """/state and /joints of every sample of the run, /tf of those due (TF_MAX_HZ)."""
        _, (_, _, flat0, nq, nv) = run[0]
        wall_ns = [w for w, _ in run]
        times_s = np.array([item[1] for _, item in run])
        flats = fx.quantized(np.stack([item[2] for _, item in run]))  # /tf reads these too
        layout = (nq, nv, len(flat0) - nq - nv)
        encoder = self._states.get(layout) or self._states.setdefault(
            layout, fx.StatesEncoder(*layout)
        )
        states = encoder.encode_batch(times_s, flats)
        frames = self.frames
        joints = None if frames is None else frames.joint_states_batch(flats, nq, nv, wall_ns)
        for i, t_s in enumerate(times_s.tolist()):
            self._log("/state", states[i], wall_ns[i])
            if frames is None or joints is None:
                continue  # no robot, or not its state (a test's, a mismatch): /state only
            self._log("/joints", joints[i], wall_ns[i])
            if fx.due(t_s, self._last_tf_t_s, TF_MAX_HZ) and frames.set_qpos(flats[i, :nq]):
                self._last_tf_t_s = t_s
                self._log("/tf", frames.transforms(wall_ns[i]), wall_ns[i])
        self.last_sim_time_s = float(times_s[-1])

    def _write_command(self, wall_ns: int, t_s: float, command: dict, reason: str | None) -> None:
        message = {"sim_time_s": t_s, "accepted": reason is None, "reason": reason}
        self._log("/commands", fx.encode_json({**message, "command": command}), wall_ns)

    def _write_diagnostics(self, wall_ns: int, t_s: float, diagnostics: dict) -> None:
        if not self.sink.has("/diagnostics"):
            schema = fx.json_schema(fx.diagnostics_json_schema(diagnostics))
            self.sink.channel("/diagnostics", schema)
        self._log(
            "/diagnostics", fx.encode_diagnostics({"sim_time_s": t_s, **diagnostics}), wall_ns
        )

    def _write_views(self, wall_ns: int, t_s: float, targets, plan_xy, mpc_xy) -> None:
        for topic, data in self._views.changes(t_s, targets, plan_xy, mpc_xy, wall_ns):
            self._log(topic, data, wall_ns)

    def _log(self, topic: str, data: bytes, wall_ns: int) -> None:
        self.sink.log(topic, data, wall_ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def finish(self, dropped: int) -> None:
        try:
            summary = {
                "ended": datetime.now().astimezone().isoformat(),
                "sim_time_s": self.last_sim_time_s,
                "messages": self.counts,
                "dropped": dropped,
            }
            self.sink.metadata("wheelie.session", summary)
        finally:
            self.sink.close()


_UNSET = object()


_COMMAND_SCHEMA = fx.json_schema(fx.COMMAND_JSON_SCHEMA)


def _load_robot(meta: Mapping[str, Any]) -> Any | None:
    name = meta.get("robot")
    if not name:
        return None
    from robots import RobotError, load_robot

    try:
        return load_robot(name, tray=meta.get("tray"), cup=meta.get("cup"))
    except RobotError as exc:
        log.warning("recording without 3D: robot %r not loadable (%s)", name, exc)
        return None


def _robot_attachments(robot: Any, scenario: str | None) -> list[tuple[str, str, bytes]]:
    """The MJCF as MuJoCo loaded it (scene options applied), robot.toml, the scenario, and a
    Foxglove layout for the channels (server.foxglove_layout)."""
    from server.foxglove_layout import layout_json

    out = [(f"{robot.name}.xml", "application/xml", robot.mjcf_text.encode())]
    folder = Path(robot.folder)
    files = [("robot.toml", folder / "robot.toml")]
    if scenario:
        files.append((f"scenarios/{scenario}.toml", folder / "scenarios" / f"{scenario}.toml"))
    out += [(name, "application/toml", p.read_bytes()) for name, p in files if p.is_file()]
    return [*out, ("foxglove-layout.json", "application/json", layout_json().encode())]


@functools.lru_cache(maxsize=1)
def source_version() -> dict[str, Any]:
    """The code that recorded: git commit (and whether the tree had changes), versions."""
    import mujoco

    info: dict[str, Any] = {"mujoco": mujoco.__version__}
    try:
        info["foxglove_sdk"] = _package_version("foxglove-sdk")
        commit = _git("rev-parse", "HEAD")
        info["commit"] = commit or "unknown"
        if commit:
            info["dirty"] = bool(_git("status", "--porcelain", "--untracked-files=no"))
    except OSError:
        info["commit"] = "unknown"
    return info


def _git(*args: str) -> str:
    try:
        done = subprocess.run(
            ["git", "-C", str(REPO_DIR), *args], capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return done.stdout.strip() if done.returncode == 0 else ""


def _package_version(name: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "unknown"


# --- what producers without snapshots record (`wheelie run`) ---------------------------------
def targets_summary(targets: Any) -> dict[str, Any]:
    """controllers.interface.Targets as a Snapshot's `targets` (what record_views takes)."""
    goal, drive = targets.goal, targets.drive
    return {
        "goal": None
        if goal is None
        else {"x": goal.x_m, "y": goal.y_m, "heading": goal.heading_rad},
        "drive": None if drive is None else {"v": drive.v_mps, "omega": drive.omega_radps},
        "ee": {
            name: {"position": p.position_m.tolist(), "rotation": p.rotation.tolist()}
            for name, p in targets.ee.items()
        },
        "gaze": None
        if targets.gaze_point_world_m is None
        else np.asarray(targets.gaze_point_world_m).tolist(),
    }


class ControllerViews:
    """A controller's DDP plan and MPC prediction as ground paths (world x, y [m]), rebuilt
    only when it holds a new plan / MPC result (compared by identity, as the live loop does)."""

    def __init__(self):
        self._plan: Any = _UNSET
        self._mpc: Any = _UNSET
        self._t_s: float | None = None
        self.plan_xy: np.ndarray | None = None
        self.mpc_pred_xy: np.ndarray | None = None

    def due(self, t_s: float) -> bool:
        """True at most at the MPC path's marker rate (fx.MPC_MARKER_MAX_HZ) of sim time."""
        if not fx.due(t_s, self._t_s, fx.MPC_MARKER_MAX_HZ):
            return False
        self._t_s = t_s
        return True

    def update(self, controller: Any) -> None:
        from server.loop import decimated, mpc_ground_path

        plan = getattr(controller, "plan", None)
        if plan is not self._plan:
            self._plan = plan
            xy = controller.plan_xy() if callable(getattr(controller, "plan_xy", None)) else None
            self.plan_xy = None if xy is None else decimated(np.asarray(xy))
        result = getattr(controller, "last_mpc", None)
        if result is not self._mpc:
            self._mpc = result
            self.mpc_pred_xy = mpc_ground_path(result)


class SnapshotTap:
    """What only a live loop's snapshots carry, recorded (`wheelie serve`): the targets, the DDP
    plan's and the MPC prediction's paths (record_views, ~60 Hz, written on change) and the
    controller's parameters (once per file). Follows the loop's current recorder (a scenario
    switch opens a new file) and gives each the session's record rate."""

    def __init__(self, loop: Any, recorder: Any | None, rate_hz: float | None = None):
        self._loop, self._default, self._rate_hz = loop, recorder, rate_hz
        self._seen: Any = None
        self._unsubscribe = loop.subscribe(self._on_snapshot)

    def _on_snapshot(self, snap: Any) -> None:
        recorder = getattr(self._loop, "recorder", None) or self._default
        if not isinstance(recorder, Recorder):
            return
        if recorder is not self._seen:
            self._seen = recorder
            if self._rate_hz:
                recorder.rate_hz = float(self._rate_hz)
            recorder.record_parameters({"tasks": snap.task_params, "mpc": snap.mpc_params})
        recorder.record_views(
            snap.t_s,
            snap.targets,
            getattr(snap, "plan_xy", None),
            getattr(snap, "mpc_pred_xy", None),
        )

    def stop(self) -> None:
        self._unsubscribe()


def controller_parameters(controller: Any) -> dict[str, Any]:
    """Task parameters and MPC parameters (public attributes) of a controller, JSON-able."""
    import dataclasses

    from server.loop import jsonable

    tasks = {
        name: dataclasses.asdict(params)
        for name, params in getattr(controller, "task_params", {}).items()
    }
    mpc = getattr(controller, "mpc_params", None)
    mpc_values = (
        {} if mpc is None else {k: v for k, v in vars(mpc).items() if not k.startswith("_")}
    )
    return jsonable({"tasks": tasks, "mpc": mpc_values})


# --- reading ----------------------------------------------------------------------------------
@dataclass
class ReadReport:
    """What reading a file found: complete (a summary at its end) or where it stopped."""

    path: Path
    size_bytes: int
    complete: bool = False
    read_bytes: int = 0  # up to the end of the last complete record
    messages: int = 0
    error: str | None = None  # why reading stopped early
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    last_sim_time_s: float | None = None

    @property
    def lost_bytes(self) -> int:
        return 0 if self.complete else self.size_bytes - self.read_bytes

    @property
    def span_s(self) -> float:
        """Wall time from the first message's log time to the last's [s]; 0 without any."""
        first, last = self.first_log_ns, self.last_log_ns
        return 0.0 if first is None or last is None else (last - first) / 1e9

    def describe(self) -> str:
        """One line for a person: what was recovered from a truncated file."""
        span = self.span_s
        sim = "" if self.last_sim_time_s is None else f", sim time to {self.last_sim_time_s:.2f} s"
        return (
            f"{self.path}: truncated (no summary: the recording process was killed?); "
            f"recovered {self.messages} messages, {span:.2f} s of wall time{sim}; "
            f"{self.lost_bytes} bytes at the end unreadable: what the recorder had not flushed "
            f"yet is lost (<= 0.5 s by default). `wheelie recover {self.path}` rewrites it "
            "with its summary, so that any MCAP reader opens it"
        )


@dataclass
class McapContents:
    """Every record of a file that a reader or `wheelie recover` needs, in file order."""

    report: ReadReport
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    header_profile: str = ""


def scan(
    path: Path | str, on_message: Callable[[Schema | None, Channel, Message], None] | None = None
) -> McapContents:
    """Read a file record by record, a truncated one up to its last complete record (chunk
    CRCs checked). Messages go to `on_message(schema, channel, message)` when given (not kept),
    else into the result."""
    path = Path(path)
    out = McapContents(report=ReadReport(path, path.stat().st_size))
    report = out.report
    with open(path, "rb") as f:
        if not _check_magic(f, path):
            report.error = "empty: killed before its first flush"
            return out
        reader = StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True)
        try:
            for record in reader.records:
                _take(record, out, on_message)
                report.complete = report.complete or isinstance(record, Footer)
                report.read_bytes = f.tell()
        except (McapError, EOFError, struct.error, ValueError, OSError) as exc:
            report.error = f"{type(exc).__name__}: {exc}"  # a killed writer's unfinished tail
            report.complete = False
    return out


def _check_magic(f: IO[bytes], path: Path) -> bool:
    """True: an MCAP file; False: cut before its magic was whole (empty); else NotMcapError."""
    start = f.read(len(MAGIC))
    f.seek(0)
    if start == MAGIC:
        return True
    if MAGIC.startswith(start):
        return False
    raise NotMcapError(f"{path}: not an MCAP file")


MAGIC = b"\x89MCAP0\r\n"


def _take(record: Any, out: McapContents, on_message) -> None:
    if isinstance(record, Message):
        channel = out.channels.get(record.channel_id)
        if channel is None:
            return
        _count(out.report, record)
        if on_message is None:
            out.messages.append(record)
        else:
            on_message(out.schemas.get(channel.schema_id), channel, record)
    elif isinstance(record, Schema):
        out.schemas[record.id] = record
    elif isinstance(record, Channel):
        out.channels[record.id] = record
    elif isinstance(record, Metadata):
        out.metadata.append(record)
    elif isinstance(record, Attachment):
        out.attachments.append(record)
    elif isinstance(record, Header):
        out.header_profile = record.profile


def _count(report: ReadReport, message: Message) -> None:
    report.messages += 1
    if report.first_log_ns is None:
        report.first_log_ns = message.log_time
    report.last_log_ns = message.log_time


class Decoder:
    """Decodes a channel's messages to dicts: JSON, and protobuf from the schema's own
    FileDescriptorSet (as any MCAP consumer does), so old and new files read alike."""

    def __init__(self):
        self._protobuf: dict[int, Any] = {}

    def decode(self, schema: Schema | None, channel: Channel, data: bytes) -> dict[str, Any]:
        if channel.message_encoding == "json":
            return json.loads(data)
        if channel.message_encoding == "protobuf" and schema is not None:
            message = self.message_class(schema).FromString(data)
            if schema.name == fx.STATE_SCHEMA_NAME:  # the hot one: fields, not MessageToDict
                return {
                    "sim_time_s": message.sim_time_s,
                    "qpos": list(message.qpos),
                    "qvel": list(message.qvel),
                    "tau": list(message.tau),
                }
            return _message_dict(message)
        raise RecordingError(f"{channel.topic}: cannot decode {channel.message_encoding!r}")

    def message_class(self, schema: Schema) -> Any:
        if schema.id not in self._protobuf:
            pool = descriptor_pool.DescriptorPool()
            for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(file)
            descriptor = pool.FindMessageTypeByName(schema.name)
            self._protobuf[schema.id] = message_factory.GetMessageClass(descriptor)
        return self._protobuf[schema.id]

    def recorded(self, schema: Schema | None, channel: Channel, message: Message):
        decoded = self.decode(schema, channel, message.data)
        if channel.topic == "/commands" and isinstance(decoded.get("command"), dict):
            decoded["command"] = canonical_command(decoded["command"])
        name = schema.name if schema is not None else ""
        return RecordedMessage(channel.topic, message.log_time, message.sequence, name, decoded)


def _message_dict(message: Any) -> dict[str, Any]:
    """Every field, defaults included (a 0.0 translation is still a translation)."""
    try:
        return MessageToDict(
            message, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
        )
    except TypeError:  # protobuf < 5.26
        return MessageToDict(
            message, preserving_proto_field_name=True, including_default_value_fields=True
        )


@dataclass
class RecordedMessage:
    topic: str
    log_time_ns: int
    sequence: int
    schema_name: str
    message: dict[str, Any]

    @property
    def sim_time_s(self) -> float | None:
        """The message's own sim time (older files: "t"), None where it has none."""
        t = self.message.get("sim_time_s", self.message.get("t"))
        return None if t is None else float(t)


@dataclass
class RecordingFile:
    """A whole file read: run information (metadata records, or an older file's /meta), the
    attachments, the decoded messages of the topics asked for, how reading went."""

    path: Path
    run: dict[str, Any]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    messages: list[RecordedMessage]
    report: ReadReport
    counts: dict[str, int]  # messages per topic in the file, whichever were decoded


def read_file(path: Path | str, topics: set[str] | None = None) -> RecordingFile:
    """Read a recording, any version, a truncated one too (see `report`); topics: decode only
    these (/meta always: older files' run information)."""
    decoder = Decoder()
    counts: dict[str, int] = {}
    messages: list[RecordedMessage] = []
    wanted = None if topics is None else {*topics, "/meta"}

    def on_message(schema: Schema | None, channel: Channel, message: Message) -> None:
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if wanted is None or channel.topic in wanted:
            messages.append(decoder.recorded(schema, channel, message))

    contents = scan(path, on_message)
    sim_times = [t for m in messages if (t := m.sim_time_s) is not None]
    contents.report.last_sim_time_s = max(sim_times, default=None)
    metadata = {m.name: dict(m.metadata) for m in contents.metadata}
    return RecordingFile(
        Path(path),
        run_information(metadata, messages),
        metadata,
        {a.name: a.data for a in contents.attachments},
        messages,
        contents.report,
        counts,
    )


def run_information(
    metadata: Mapping[str, Mapping[str, str]], messages: list[RecordedMessage]
) -> dict[str, Any]:
    """The `wheelie.run` metadata with JSON values decoded; older files: their /meta."""
    if RUN_METADATA in metadata:
        return {k: _json_or_text(v) for k, v in metadata[RUN_METADATA].items()}
    run: dict[str, Any] = {}
    for m in messages:
        if m.topic == "/meta":
            run.update(m.message)
    return run


def _json_or_text(value: str) -> Any:
    try:
        return json.loads(value)
    except ValueError:
        return value


def read_recording(path: Path | str) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """(topic, t_s, message) in file order, any version of file, a truncated one up to its last
    complete chunk. The run information comes first as ("/meta", 0.0, {...}) (older files had a
    /meta channel; newer ones a metadata record). t_s is the message's sim time; messages
    without one (/tf, /joints, /scene, /markers) get the sim time of the latest that had one."""
    recording = read_file(path)
    if not any(m.topic == "/meta" for m in recording.messages):
        yield "/meta", 0.0, recording.run
    t_s = 0.0
    for m in recording.messages:
        t_s = m.sim_time_s if m.sim_time_s is not None else t_s
        yield m.topic, t_s, m.message


def list_recordings(runs_dir: Path | str = RUNS_DIR) -> list[dict[str, Any]]:
    """MCAP files under runs_dir (newest first): name, path, size, modified time."""
    root = Path(runs_dir)
    if not root.is_dir():
        return []
    files = sorted(root.rglob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True)
    return [
        {
            "name": p.name,
            "path": str(p),
            "size_bytes": p.stat().st_size,
            "modified": datetime.fromtimestamp(p.stat().st_mtime).isoformat(),
        }
        for p in files
    ]
