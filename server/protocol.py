"""The Wheelie teleop protocol over Zenoh, version 2 (docs/protocol.md).

Key expressions live under `wheelie/<robot_id>/`:

- `cmd/<operator>/<kind>`: JSON commands from the operator. The sender's identity is the
  `<operator>` chunk of the key, not a field of the payload: the secure profile's ACL lets each
  identity put only under its own name (`cmd/<its name>/**`), so the transport vouches for it.
  Each payload is an *envelope* (`seq`, `t`, and optionally `operator`, which must then equal
  the key's) plus the fields of one `server.commands` model, so the Zenoh path validates
  exactly like the HTTP API (finite floats, ranges, no unknown fields, no coercion).
- `status`: JSON, >= 10 Hz. `state`: binary frame, >= 100 Hz (layout below, versioned).
- `alive/bridge`, `alive/operator/<name>`: liveliness tokens.
- `config`: a queryable answering the bridge's configuration and capabilities (JSON).

Everything here is pure (no sockets): encode/decode and the key expressions.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from server import commands as sc

PROTOCOL_VERSION = 2
KEY_ROOT = "wheelie"

# --- key expressions ----------------------------------------------------------------------
CMD_KINDS = (
    "drive",
    "goal",
    "ee-target",
    "gaze",
    "tasks",
    "estop",
    "arm",
    "release",
    "heartbeat",
    "reset",
    "stop",  # last: bridge_io's kind codes are positions in this tuple
)
# Kinds whose envelope is the whole payload (no server.commands body).
BARE_KINDS = ("estop", "arm", "release", "heartbeat", "reset", "stop")


class ProtocolError(ValueError):
    """A payload that is not a valid protocol message; `reason` is the reject counter name."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


class Keys:
    """The key expressions of one robot."""

    def __init__(self, robot_id: str):
        if not _valid_chunk(robot_id):
            raise ProtocolError("bad_robot_id", f"{robot_id!r} must match {sc.NAME_PATTERN}")
        self.robot_id = robot_id
        self.prefix = f"{KEY_ROOT}/{robot_id}"
        self.cmd_all = f"{self.prefix}/cmd/**"
        self.status = f"{self.prefix}/status"
        self.state = f"{self.prefix}/state"
        self.config = f"{self.prefix}/config"
        self.alive_bridge = f"{self.prefix}/alive/bridge"
        self.alive_operator_all = f"{self.prefix}/alive/operator/*"

    def cmd(self, kind: str, operator: str) -> str:
        if kind not in CMD_KINDS:
            raise ProtocolError("unknown_kind", f"command kind {kind!r}; known: {CMD_KINDS}")
        if not _valid_chunk(operator):
            raise ProtocolError("bad_operator", f"{operator!r} must match {sc.NAME_PATTERN}")
        return f"{self.prefix}/cmd/{operator}/{kind}"

    def alive_operator(self, name: str) -> str:
        return f"{self.prefix}/alive/operator/{name}"

    def cmd_of(self, key_expr: str) -> tuple[str, str]:
        """`wheelie/<id>/cmd/alice/drive` → (`alice`, `drive`); ProtocolError otherwise. Cheap
        (string ops only): the bridge's I/O process sorts a flood with it before decoding."""
        head = f"{self.prefix}/cmd/"
        operator, _, kind = (
            key_expr[len(head) :].partition("/") if key_expr.startswith(head) else ("", "", "")
        )
        if kind not in CMD_KINDS:
            raise ProtocolError("unknown_kind", f"key {key_expr!r}")
        if not _valid_chunk(operator):
            raise ProtocolError("bad_operator", f"key {key_expr!r}")
        return operator, kind

    def operator_of(self, key_expr: str) -> str:
        head = f"{self.prefix}/alive/operator/"
        if not key_expr.startswith(head):
            raise ProtocolError("bad_key", f"not an operator token: {key_expr!r}")
        return key_expr[len(head) :]


def _valid_chunk(name: str) -> bool:
    return (
        bool(name)
        and len(name) <= 64
        and all(c.isascii() and (c.isalnum() or c in "_.-") for c in name)
    )


def valid_name(name: str) -> bool:
    """A robot id or operator name usable as one key-expression chunk (sc.NAME_PATTERN)."""
    return _valid_chunk(name)


# --- commands -------------------------------------------------------------------------------
MAX_SEQ = 2**53  # exact in a JSON double
MAX_PAYLOAD_BYTES = 16_384


MAX_JSON_DEPTH = 32  # nesting of a command payload: ours is 3 deep (tasks → list → object)
BARE_MAX_BYTES = 512  # an envelope alone (estop, arm, ...) is ~70 bytes


class Envelope(BaseModel):
    """Carried by every command: its sequence number and the sender's clock [s]; `operator`,
    when given, must equal the key's (the key is the identity)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)

    operator: sc.Name | None = None
    seq: int = Field(ge=0, le=MAX_SEQ)
    t: float = Field(ge=0.0, le=1e12)


class TasksBody(BaseModel):
    """`cmd/tasks`: a list of per-task updates (server.commands.SetTask)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    tasks: list[sc.SetTask] = Field(min_length=1, max_length=32)


# kind -> the server.commands model (or TasksBody) that validates the body
BODY_MODELS: dict[str, type[BaseModel]] = {
    "drive": sc.SetDrive,
    "goal": sc.SetGoal,
    "ee-target": sc.SetEeTarget,
    "gaze": sc.SetGaze,
    "tasks": TasksBody,
}
ENVELOPE_FIELDS = ("operator", "seq", "t")


@dataclass(frozen=True)
class WireCommand:
    """A decoded, validated command: kind, envelope and body (None for bare kinds)."""

    kind: str
    envelope: Envelope
    body: BaseModel | None = None

    def server_commands(self) -> list[sc.Command]:
        """The `server.commands` objects this command submits to a loop (may be empty)."""
        if isinstance(self.body, TasksBody):
            return list(self.body.tasks)
        if self.body is not None:
            return [self.body]  # type: ignore[list-item]
        return [sc.Reset()] if self.kind == "reset" else []


def encode_command(kind: str, operator: str, seq: int, t: float, **body: Any) -> bytes:
    """JSON bytes of one command (no validation: the bridge validates; tests send bad ones)."""
    return json.dumps({"operator": operator, "seq": seq, "t": t, **body}).encode()


def decode_command(kind: str, payload: bytes, operator: str | None = None) -> WireCommand:
    """Validate one command payload; raises ProtocolError with the reject reason. `operator`:
    the sender named by the key (cmd_of); the envelope's, if any, must match it."""
    if kind not in CMD_KINDS:
        raise ProtocolError("unknown_kind", f"command kind {kind!r}")
    check_size(kind, len(payload))
    raw = _parse_json(payload)
    envelope_raw = {k: raw.pop(k) for k in ENVELOPE_FIELDS if k in raw}
    try:
        envelope = Envelope.model_validate(envelope_raw)
    except ValidationError as exc:
        raise ProtocolError("invalid", sc.describe_error(exc)) from exc
    if operator is not None:
        if envelope.operator not in (None, operator):
            raise ProtocolError(
                "identity_mismatch", f"envelope operator {envelope.operator!r}, key {operator!r}"
            )
        envelope = envelope.model_copy(update={"operator": operator})
    if envelope.operator is None:
        raise ProtocolError("invalid", "no operator: neither the key nor the envelope names one")
    if kind in BARE_KINDS:
        if raw:
            raise ProtocolError("invalid", f"unknown fields {sorted(raw)} for cmd/{kind}")
        return WireCommand(kind, envelope)
    try:
        body = BODY_MODELS[kind].model_validate(raw)
    except ValidationError as exc:
        raise ProtocolError("invalid", sc.describe_error(exc)) from exc
    return WireCommand(kind, envelope, body)


def check_size(kind: str, n_bytes: int) -> None:
    """Size limits, before anything is parsed: bare kinds are an envelope alone."""
    limit = BARE_MAX_BYTES if kind in BARE_KINDS else MAX_PAYLOAD_BYTES
    if n_bytes > limit:
        raise ProtocolError("too_large", f"{n_bytes} bytes > {limit} for cmd/{kind}")


def _parse_json(payload: bytes) -> dict[str, Any]:
    try:
        # parse_constant turns NaN/Infinity literals into errors instead of floats
        raw = json.loads(payload, parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise ProtocolError("malformed", str(exc)[:200]) from exc
    if not isinstance(raw, dict):
        raise ProtocolError("malformed", f"payload is {type(raw).__name__}, not an object")
    if _depth(raw, MAX_JSON_DEPTH + 1) > MAX_JSON_DEPTH:
        raise ProtocolError("malformed", f"JSON nested deeper than {MAX_JSON_DEPTH}")
    return raw


def _depth(value: Any, cap: int) -> int:
    """Nesting depth of parsed JSON, counted no further than `cap` (no deep recursion)."""
    if cap <= 0 or not isinstance(value, dict | list):
        return 0
    children = value.values() if isinstance(value, dict) else value
    return 1 + max((_depth(c, cap - 1) for c in children), default=0)


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-finite literal {name} not allowed")


def wire_from_server_command(cmd: sc.Command) -> tuple[str, dict[str, Any]]:
    """`server.commands` object → (kind, body dict) for a RemoteLoop; ProtocolError if the
    command has no remote twin (pause, speed, push: the bridge owns its clock and its body)."""
    mapping = {
        sc.SetDrive: "drive",
        sc.SetGoal: "goal",
        sc.SetEeTarget: "ee-target",
        sc.SetGaze: "gaze",
    }
    if type(cmd) in mapping:
        return mapping[type(cmd)], cmd.model_dump(mode="json")
    if isinstance(cmd, sc.SetTask):
        return "tasks", {"tasks": [cmd.model_dump(mode="json", exclude_none=True)]}
    if isinstance(cmd, sc.Reset):
        return "reset", {}
    if isinstance(cmd, sc.ClearDrive):
        return "drive", {"v": 0.0, "omega": 0.0}
    raise ProtocolError("unsupported", f"{type(cmd).__name__} has no remote command")


# --- status (JSON) --------------------------------------------------------------------------
MODES = ("idle", "armed", "stopping", "stopped", "estop", "fallen")
MODE_CODES = {name: i for i, name in enumerate(MODES)}


def encode_status(status: dict[str, Any]) -> bytes:
    return json.dumps({"version": PROTOCOL_VERSION, **status}, allow_nan=False).encode()


def decode_status(payload: bytes) -> dict[str, Any]:
    status = json.loads(payload)
    if status.get("version") != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"status version {status.get('version')!r}")
    return status


def finite_or_none(x: float) -> float | None:
    """JSON has no NaN: a missing figure is null."""
    return float(x) if math.isfinite(x) else None


# --- state (binary) -------------------------------------------------------------------------
STATE_MAGIC = b"WHLS"
# magic, version, mode, flags, nq, nv, nu, ndiag, seq, t_sim_s, t_bridge_s
STATE_HEADER = struct.Struct("<4sHBBHHHHQdd")
FLAG_FALLEN = 1
FLAG_LEASED = 2
FLAG_DEADLINE_MISSED = 4
DIAG_NAMES = (
    "theta_rad",
    "theta_ref_rad",
    "pitch_rad",
    "psi_rad",
    "v_mps",
    "omega_radps",
    "qp_status",
    "qp_solve_us",
    "mpc_solve_ms",
    "tick_us",
    "deadline_misses",
    "rejected_total",
)


@dataclass
class StateFrame:
    """One `state` sample. Arrays are float64: q, v in Pinocchio conventions, tau in MJCF
    actuator order [N·m], CoM in world [m], diag in DIAG_NAMES order (NaN: not available)."""

    seq: int
    t_sim_s: float
    t_bridge_s: float
    mode: str
    flags: int
    q: np.ndarray
    v: np.ndarray
    tau_nm: np.ndarray
    com_world_m: np.ndarray
    diag: np.ndarray = field(default_factory=lambda: np.full(len(DIAG_NAMES), np.nan))

    def diag_dict(self) -> dict[str, float]:
        return dict(zip(DIAG_NAMES, self.diag.tolist(), strict=True))


def encode_state(frame: StateFrame) -> bytes:
    header = STATE_HEADER.pack(
        STATE_MAGIC,
        PROTOCOL_VERSION,
        MODE_CODES[frame.mode],
        frame.flags,
        len(frame.q),
        len(frame.v),
        len(frame.tau_nm),
        len(frame.diag),
        frame.seq,
        frame.t_sim_s,
        frame.t_bridge_s,
    )
    body = np.concatenate([frame.q, frame.v, frame.tau_nm, frame.com_world_m, frame.diag])
    return header + body.astype("<f8").tobytes()


class StateEncoder:
    """`encode_state` into one preallocated buffer for fixed sizes (the bridge's 100 Hz path):
    the header is packed in place and the arrays are copied into a float64 view of the body."""

    def __init__(self, nq: int, nv: int, nu: int, ndiag: int = len(DIAG_NAMES)):
        self.sizes = (nq, nv, nu, ndiag)
        n = nq + nv + nu + 3 + ndiag
        self._buf = bytearray(STATE_HEADER.size + 8 * n)
        self._body = np.frombuffer(self._buf, dtype="<f8", offset=STATE_HEADER.size)
        cuts = np.cumsum([0, nq, nv, nu, 3, ndiag])
        self._slices = [slice(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]

    def encode(self, frame: StateFrame) -> bytes:
        arrays = (frame.q, frame.v, frame.tau_nm, frame.com_world_m, frame.diag)
        sizes = tuple(len(a) for a in arrays)
        if sizes[:3] + sizes[4:] != self.sizes or sizes[3] != 3:
            raise ProtocolError("bad_size", f"frame sizes {sizes}, encoder {self.sizes}")
        nq, nv, nu, nd = self.sizes
        STATE_HEADER.pack_into(
            self._buf,
            0,
            STATE_MAGIC,
            PROTOCOL_VERSION,
            MODE_CODES[frame.mode],
            frame.flags,
            nq,
            nv,
            nu,
            nd,
            frame.seq,
            frame.t_sim_s,
            frame.t_bridge_s,
        )
        for part, values in zip(self._slices, arrays, strict=True):
            self._body[part] = values
        return bytes(self._buf)


def decode_state(payload: bytes) -> StateFrame:
    if len(payload) < STATE_HEADER.size:
        raise ProtocolError("malformed", f"state frame of {len(payload)} bytes")
    magic, version, mode, flags, nq, nv, nu, nd, seq, t_sim, t_bridge = STATE_HEADER.unpack_from(
        payload
    )
    if magic != STATE_MAGIC or version != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"magic {magic!r} version {version}")
    n = nq + nv + nu + 3 + nd
    expected = STATE_HEADER.size + 8 * n
    if len(payload) != expected or mode >= len(MODES):
        raise ProtocolError("malformed", f"{len(payload)} bytes, expected {expected}; mode {mode}")
    body = np.frombuffer(payload, dtype="<f8", offset=STATE_HEADER.size).astype(float)
    cuts = np.cumsum([nq, nv, nu, 3])
    q, v, tau, com, diag = np.split(body, cuts)
    return StateFrame(seq, t_sim, t_bridge, MODES[mode], flags, q, v, tau, com, diag)
