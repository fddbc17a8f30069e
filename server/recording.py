"""MCAP recordings of sessions and runs: state, commands, diagnostics (Foxglove opens them).

    rec = Recorder.open_session("krang", "cup-tray")     # runs/<timestamp>-krang-cup-tray.mcap
    rec.record_state(t_s, qpos, qvel)                    # any thread, never blocks
    rec.record_command(t_s, {"type": "set_drive", ...}, reason=None)   # reason: why rejected
    rec.record_diagnostics(t_s, {...})
    rec.close()
    for topic, t_s, message in read_recording(path): ...

Channels (JSON-encoded, each with a JSON schema so Foxglove can plot fields):
  /state        {t, qpos[], qvel[]}                 — the loop records at 100 Hz sim time
  /commands     {t, accepted, reason, command{type, ...}}  — every drained command
  /diagnostics  {t, ...controller diagnostics}      — 100 Hz
  /meta         {robot, scenario, ...}              — once, at the start
Message log_time is sim time in ns (a replay timeline); publish_time is wall time in ns.

Crash tolerance: writes happen on a writer thread; it finishes a chunk and flushes the file every
`flush_period_s` (default 0.5 s), so a killed process loses at most that much. MCAP chunks carry
CRCs and are self-contained; `read_recording` reads a file without its summary (a killed writer)
up to the last complete record.
"""

from __future__ import annotations

import json
import queue
import struct
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

RUNS_DIR = Path("runs")
STATE_DECIMALS = 7

_NUMBERS = {"type": "array", "items": {"type": "number"}}
SCHEMAS: dict[str, dict[str, Any]] = {
    "/state": {
        "title": "wheelie.State",
        "type": "object",
        "properties": {"t": {"type": "number"}, "qpos": _NUMBERS, "qvel": _NUMBERS},
    },
    "/commands": {
        "title": "wheelie.Command",
        "type": "object",
        "properties": {
            "t": {"type": "number"},
            "accepted": {"type": "boolean"},
            "reason": {"type": ["string", "null"]},
            "command": {"type": "object"},
        },
    },
    "/diagnostics": {
        "title": "wheelie.Diagnostics",
        "type": "object",
        "properties": {"t": {"type": "number"}},
        "additionalProperties": True,
    },
    "/meta": {"title": "wheelie.Meta", "type": "object", "additionalProperties": True},
}


class RecordingError(Exception):
    """Base of the recording errors (server package)."""


def session_path(robot: str, scenario: str | None, runs_dir: Path | str = RUNS_DIR) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path(runs_dir) / f"{stamp}-{robot}-{scenario or 'free'}.mcap"


class Recorder:
    """Writes an MCAP file from a background thread; `record_*` only enqueue."""

    def __init__(
        self, path: Path | str, meta: dict[str, Any] | None = None, flush_period_s: float = 0.5
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._flush_period_s = flush_period_s
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 — closed by the writer thread
        self._writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="wheelie")
        self._channels = {topic: self._register(topic, schema) for topic, schema in SCHEMAS.items()}
        self._closed = False
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        self._put("/meta", 0.0, {"started": datetime.now().isoformat(), **(meta or {})})

    @classmethod
    def open_session(
        cls, robot: str, scenario: str | None, runs_dir: Path | str = RUNS_DIR, **meta: Any
    ) -> Recorder:
        return cls(
            session_path(robot, scenario, runs_dir), {"robot": robot, "scenario": scenario, **meta}
        )

    def _register(self, topic: str, schema: dict[str, Any]) -> int:
        schema_id = self._writer.register_schema(
            name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
        )
        return self._writer.register_channel(topic, message_encoding="json", schema_id=schema_id)

    # --- producers (any thread) -------------------------------------------------------
    def record_state(self, t_s: float, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """qpos/qvel rounded to STATE_DECIMALS: full float64 digits would double the file for
        no visible difference (1e-7 m / rad)."""
        self._put("/state", t_s, {"t": t_s, "qpos": _rounded(qpos), "qvel": _rounded(qvel)})

    def record_command(self, t_s: float, command: dict[str, Any], reason: str | None) -> None:
        self._put(
            "/commands",
            t_s,
            {"t": t_s, "accepted": reason is None, "reason": reason, "command": command},
        )

    def record_diagnostics(self, t_s: float, diagnostics: dict[str, Any]) -> None:
        self._put("/diagnostics", t_s, {"t": t_s, **diagnostics})

    def _put(self, topic: str, t_s: float, message: dict[str, Any]) -> None:
        if self._closed or not self._thread.is_alive():  # closed, or the writer died (disk?)
            self.dropped += 1
            return
        self._queue.put((topic, t_s, time.time_ns(), message))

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
    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_period_s
        try:
            while True:
                try:
                    item = self._queue.get(timeout=max(0.0, next_flush - time.monotonic()))
                except queue.Empty:
                    item = ()
                if item is None:
                    break
                if item:
                    self._write(*item)
                if time.monotonic() >= next_flush:
                    self._writer.flush()  # finish the chunk: what's on disk is readable
                    next_flush = time.monotonic() + self._flush_period_s
        finally:
            self._writer.finish()
            self._file.close()

    def _write(self, topic: str, t_s: float, wall_ns: int, message: dict[str, Any]) -> None:
        data = json.dumps(message, allow_nan=False, default=_json_default).encode()
        self._writer.add_message(
            self._channels[topic], log_time=int(round(t_s * 1e9)), data=data, publish_time=wall_ns
        )


def _rounded(values: Any) -> list[float]:
    return np.round(np.asarray(values, dtype=float), STATE_DECIMALS).tolist()


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def read_recording(path: Path | str) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """(topic, t_s, message) in file order. Works on files a killed writer left behind: reading
    stops at the last complete record."""
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    continue
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    yield (
                        channels[record.channel_id].topic,
                        record.log_time / 1e9,
                        json.loads(record.data),
                    )
        except (EndOfFile, struct.error):  # a killed writer's tail: stop at the last whole record
            return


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
