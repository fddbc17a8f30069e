"""The Foxglove messages of a wheelie session, built from MuJoCo's model and state.

server.recording writes them to MCAP files and server.foxglove_live to Foxglove's WebSocket:
the same topics, schemas and builders, so a recording and a live session look alike in Foxglove
(docs/recordings.md has the table with the Foxglove panels that read each topic).

  topic             schema (encoding)                  what
  /tf               foxglove.FrameTransforms           every body in its parent body's frame (the
                                                       tree's roots in "world"), and "heading"
  /scene            foxglove.SceneUpdate               the geoms, one entity per body, frame-locked
  /joints           foxglove.JointStates               1-DoF joints by MJCF name: position [rad|m],
                                                       velocity [rad/s|m/s], effort [N·m|N]
  /state            wheelie.State (protobuf)           sim time [s], MuJoCo qpos, qvel, actuator
                                                       torques: what `wheelie replay` plays
  /diagnostics      wheelie.Diagnostics (JSON)         the controller's diagnostics, named fields
  /commands         wheelie.Command (JSON)             every command, accepted or not
  /markers/targets  foxglove.SceneUpdate               the goal, end-effector targets, gaze point
  /markers/plan     foxglove.SceneUpdate               the DDP plan's ground path
  /markers/mpc      foxglove.SceneUpdate               the MPC prediction's ground path

Times: a message's Foxglove `timestamp` and its log time are wall-clock time [ns since the
epoch] (Foxglove's timeline); sim time [s] is the `sim_time_s` field of /state, /diagnostics and
/commands, and messages of one sample share one log time. Frames: "world" (MuJoCo's), one per
body named as in the MJCF (an unnamed body is "body<id>"), and "heading" (docs/architecture.md:
origin on the axle midpoint at wheel height, x along the heading, z up: the frame of the
end-effector targets).
"""

from __future__ import annotations

import functools
import json
import math
import struct
from collections.abc import Mapping, Sequence
from typing import Any

import foxglove
import mujoco
import numpy as np
from foxglove import messages as fm
from google.protobuf import descriptor_pb2

# --- topics and schemas ---------------------------------------------------------------------
Vec = Sequence[float] | np.ndarray  # a pose's, a colour's numbers: a tuple or an array
STATE_SCHEMA_NAME = "wheelie.State"
DIAGNOSTICS_SCHEMA_NAME = "wheelie.Diagnostics"
COMMAND_SCHEMA_NAME = "wheelie.Command"


def _state_descriptor() -> bytes:
    """FileDescriptorSet of wheelie.State: what protobuf decoders (Foxglove's among them) read.
    Fields: 1 sim_time_s, 2 qpos, 3 qvel, 4 tau (packed doubles; tau in MJCF actuator order)."""
    proto = descriptor_pb2.FileDescriptorProto(name="wheelie/State.proto", package="wheelie")
    proto.syntax = "proto3"
    message = proto.message_type.add(name="State")
    double = descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE
    optional = descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
    repeated = descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED
    message.field.add(name="sim_time_s", number=1, type=double, label=optional)
    for number, name in ((2, "qpos"), (3, "qvel"), (4, "tau")):
        message.field.add(name=name, number=number, type=double, label=repeated)
    return descriptor_pb2.FileDescriptorSet(file=[proto]).SerializeToString()


COMMAND_JSON_SCHEMA: dict[str, Any] = {
    "title": COMMAND_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "sim_time_s": {"type": "number"},
        "accepted": {"type": "boolean"},
        "reason": {"type": "string"},
        "command": {
            "type": "object",
            "properties": {"type": {"type": "string"}},
            "additionalProperties": True,
        },
    },
}

# The controllers' diagnostics that plots read, with their units: their JSON schema names them
# so Foxglove's plot panel offers them; the first message adds what else a controller reports.
KNOWN_DIAGNOSTICS: dict[str, str] = {
    "theta": "number",  # CoM lean angle θ [rad]
    "theta_ref": "number",  # the MPC's θ reference [rad]
    "theta_ddot_ref": "number",  # [rad/s²]
    "qp_solve_us": "number",  # low-level QP solve time [µs]
    "qp_iter": "number",
    "qp_status": "string",
    "mpc_solve_ms": "number",  # MPC re-solve time [ms]
    "mpc_cost": "number",
    "mpc_iter": "number",
    "mpc_status": "string",
    "qp_failures": "number",
    "mpc_failures": "number",
    "plan_failures": "number",
    "replans": "number",  # goal planned again after the robot came to rest off its plan
    "drive_timeouts": "number",
    "cup_on_tray": "boolean",
}


def diagnostics_json_schema(first: Mapping[str, Any]) -> dict[str, Any]:
    """The /diagnostics schema: the known fields plus those of the first message (nested ones,
    e.g. task_errors.<task>, as objects), more fields allowed."""
    properties = {name: {"type": kind} for name, kind in KNOWN_DIAGNOSTICS.items()}
    properties.update(
        {k: _json_type(v) for k, v in first.items() if k not in properties and v is not None}
    )
    properties["sim_time_s"] = {"type": "number"}
    return {
        "title": DIAGNOSTICS_SCHEMA_NAME,
        "type": "object",
        "properties": properties,
        "additionalProperties": True,
    }


def _json_type(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int | float):
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, Mapping):
        props = {str(k): _json_type(v) for k, v in value.items() if v is not None}
        return {"type": "object", "properties": props, "additionalProperties": True}
    if isinstance(value, list | tuple):
        items = next((_json_type(v) for v in value if v is not None), {"type": "number"})
        return {"type": "array", "items": items}
    return {}


def json_schema(schema: dict[str, Any]) -> foxglove.Schema:
    return foxglove.Schema(
        name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
    )


PROTOBUF_TOPICS: dict[str, foxglove.Schema] = {
    "/tf": fm.FrameTransforms.get_schema(),
    "/scene": fm.SceneUpdate.get_schema(),
    "/joints": fm.JointStates.get_schema(),
    "/state": foxglove.Schema(
        name=STATE_SCHEMA_NAME, encoding="protobuf", data=_state_descriptor()
    ),
    "/markers/targets": fm.SceneUpdate.get_schema(),
    "/markers/plan": fm.SceneUpdate.get_schema(),
    "/markers/mpc": fm.SceneUpdate.get_schema(),
}
JSON_TOPICS = ("/diagnostics", "/commands")  # /diagnostics' schema comes with its first message
TOPICS = (*PROTOBUF_TOPICS, *JSON_TOPICS)


# --- encoders -------------------------------------------------------------------------------
# The state's doubles keep 28 of their 52 mantissa bits: a relative error < 4e-9 (4 nm in a
# metre, finer than the old recordings' 1e-7 rounding), and zstd then halves the file, where
# doubles with random low bits barely compress (docs/recordings.md has the sizes).
MANTISSA_BITS_DROPPED = 24
_MANTISSA_MASK = np.uint64((0xFFFFFFFFFFFFFFFF << MANTISSA_BITS_DROPPED) & 0xFFFFFFFFFFFFFFFF)


def quantized(values: Any) -> np.ndarray:
    """values as float64 with the low MANTISSA_BITS_DROPPED mantissa bits zero (truncated)."""
    out = np.array(values, dtype="<f8")
    out.view(np.uint64)[...] &= _MANTISSA_MASK
    return out


class StateSample:
    """One state sample: sim time [s] and MuJoCo's qpos, qvel and the actuator torques [N·m]
    (tau None: unknown), in one quantized buffer (`flat` = qpos, qvel, tau; quantized in place:
    one numpy call for the three, where a recording at 1 kHz counts every call)."""

    __slots__ = ("sim_time_s", "flat", "qpos", "qvel", "tau")

    def __init__(self, sim_time_s: float, flat: np.ndarray, nq: int, nv: int):
        flat = np.ascontiguousarray(flat, dtype="<f8")
        flat.view(np.uint64)[...] &= _MANTISSA_MASK
        self.sim_time_s, self.flat = float(sim_time_s), flat
        self.qpos, self.qvel = flat[:nq], flat[nq : nq + nv]
        self.tau = flat[nq + nv :] if len(flat) > nq + nv else None

    @classmethod
    def of(cls, sim_time_s: float, qpos: Any, qvel: Any, tau: Any | None = None) -> StateSample:
        parts = (qpos, qvel) if tau is None else (qpos, qvel, tau)
        return cls(sim_time_s, np.concatenate(parts, dtype=float), len(qpos), len(qvel))


def encode_state(sample: StateSample) -> bytes:
    """wheelie.State by hand (packed doubles are their raw bytes): ~2 µs, where building a
    protobuf object costs ~10 µs. Tests decode it with the schema above."""
    raw = sample.flat.tobytes()
    out = [b"\x09", struct.pack("<d", sample.sim_time_s)]  # field 1, 64-bit
    start = 0
    for number, values in ((2, sample.qpos), (3, sample.qvel), (4, sample.tau)):
        if values is None or len(values) == 0:
            continue
        end = start + 8 * len(values)
        out += (_TAGS[number], _varint(end - start), raw[start:end])  # length-delimited
        start = end
    return b"".join(out)


_TAGS = {number: bytes([number << 3 | 2]) for number in range(1, 16)}


@functools.lru_cache(maxsize=4096)
def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def encode_json(message: Mapping[str, Any]) -> bytes:
    """JSON without nulls at any depth (an absent field is no point in a plot, a null one
    breaks its type) and non-finite floats left out."""
    return json.dumps(_without_nulls(message), allow_nan=False, default=_json_default).encode()


# Diagnostics' floats rounded to 1e-9 (nm, nrad, ns): Python's 17 significant digits make the
# channel ~75 % bigger compressed, for digits no plot shows.
DIAGNOSTICS_DECIMALS = 9


def encode_diagnostics(message: Mapping[str, Any]) -> bytes:
    """encode_json for the controllers' diagnostics (already JSON-able: server.loop.jsonable),
    at 100 Hz: flat, with one level of named groups (task_errors.<task>), so nulls are left
    out and floats rounded on those two levels only; half the cost of the deep walk. A NaN
    that slipped through takes the deep walk. sim_time_s stays exact."""
    flat = {
        k: {kk: _rounded(vv) for kk, vv in v.items() if vv is not None}
        if type(v) is dict
        else _rounded(v)
        for k, v in message.items()
        if v is not None
    }
    if "sim_time_s" in message:
        flat["sim_time_s"] = message["sim_time_s"]
    try:
        return json.dumps(flat, allow_nan=False, default=_json_default).encode()
    except ValueError:
        return encode_json(message)


def _rounded(value: Any) -> Any:
    return round(value, DIAGNOSTICS_DECIMALS) if type(value) is float else value


def _without_nulls(value: Any) -> Any:
    """value with None (and non-finite floats) left out of dicts. Concrete types first: an
    isinstance against an ABC costs ~1 µs."""
    kind = type(value)
    if kind is float:
        return None if value != value or value in (math.inf, -math.inf) else value
    if kind is dict or (kind is not list and isinstance(value, Mapping)):
        return {str(k): clean for k, v in value.items() if (clean := _without_nulls(v)) is not None}
    if kind is list or kind is tuple:
        return [_without_nulls(v) for v in value]
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _without_nulls(value.tolist())
    if isinstance(value, np.generic):
        return _without_nulls(value.item())
    return str(value)


def timestamp(wall_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=wall_ns // 1_000_000_000, nsec=wall_ns % 1_000_000_000)


# --- the robot's frames, joints and geoms ---------------------------------------------------
class SceneFrames:
    """/tf, /joints and /scene of one MjModel (its own MjData: never the sim's).

    `set_qpos(qpos)` runs forward kinematics; `transforms`, `poses` and `body_pose_world` read
    that pose. base_body names the robot's base (the heading frame's origin); None: no
    heading frame."""

    def __init__(
        self,
        model: mujoco.MjModel,
        base_body: str | None = None,
        wheel_radius_m: float = 0.0,
        planar: bool = False,
    ):
        self.model = model
        self._data = mujoco.MjData(model)
        self.body_names = [body_name(model, b) for b in range(model.nbody)]
        self._parents = np.asarray(model.body_parentid, dtype=int)
        base = (
            -1
            if base_body is None
            else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base_body)
        )
        self._base = int(base)
        self._wheel_radius_m = float(wheel_radius_m)
        self._planar = planar
        self.joint_names, self._joint_qpos, self._joint_dof = _one_dof_joints(model)
        self._effort_from_tau = _effort_map(model, self._joint_dof)
        self._joint_values = np.zeros((len(self.joint_names), 3))
        self._joints_encoder = JointStatesEncoder(self.joint_names)
        self.frame_pairs = self._frame_pairs()
        self._poses = np.zeros((len(self.frame_pairs), 7))  # x y z qw qx qy qz per frame
        self._transforms_encoder = TransformsEncoder(self.frame_pairs)
        self._forward(model.qpos0)

    @classmethod
    def of_robot(cls, robot: Any) -> SceneFrames:
        """From a robots.Robot: its MjModel, base body, wheel radius and planarity."""
        return cls(
            robot.mj_model,
            robot.frames.get("base_body"),
            robot.wheel_radius_m,
            bool(robot.planar),
        )

    def set_qpos(self, qpos: Any) -> bool:
        """Forward kinematics of qpos; False (the pose kept) when it is not this model's."""
        qpos = np.asarray(qpos, dtype=float)
        if qpos.shape != (self.model.nq,) or not np.isfinite(qpos).all():
            return False
        self._forward(qpos)
        return True

    def _forward(self, qpos: np.ndarray) -> None:
        self._data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self._data)

    def body_pose_world(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], quaternion wxyz) of a body in the world, at the last set_qpos."""
        return self._data.xpos[body].copy(), self._data.xquat[body].copy()

    # --- /tf -----------------------------------------------------------------------------
    def transforms(self, wall_ns: int) -> bytes:
        """Every body in its parent's frame, then "heading" in "world"; FrameTransforms."""
        return self._transforms_encoder.encode(wall_ns, self.poses())

    def poses(self) -> np.ndarray:
        """(x, y, z [m], qw, qx, qy, qz) of each frame of `frame_pairs` in its parent."""
        from server import foxglove_kernels as kernels

        d = self._data
        kernels.relative_poses(
            d.xpos, d.xquat, d.xmat, self._parents, self._base, self._wheel_radius_m,
            self._planar, self._poses,
        )  # fmt: skip
        return self._poses

    def _frame_pairs(self) -> list[tuple[str, str]]:
        """(parent, child) of each transform in /tf, in order: bodies, then the heading."""
        names = self.body_names
        pairs = [(names[p], names[b]) for b, p in enumerate(self._parents.tolist()) if b > 0]
        return pairs + ([("world", "heading")] if self._base >= 0 else [])

    # --- /joints -------------------------------------------------------------------------
    def joint_states(self, sample: StateSample, wall_ns: int) -> bytes | None:
        """JointStates of the 1-DoF joints; effort from the actuator torques (gear applied),
        left out when the sample has none. None when the sample is not this model's."""
        from server import foxglove_kernels as kernels

        model = self.model
        if len(sample.qpos) != model.nq or len(sample.qvel) != model.nv:
            return None
        with_effort = sample.tau is not None and len(sample.tau) == model.nu
        kernels.joint_values(
            sample.flat, self._joint_qpos, model.nq + self._joint_dof, self._effort_from_tau,
            model.nq + model.nv, with_effort, self._joint_values,
        )  # fmt: skip
        return self._joints_encoder.encode(wall_ns, self._joint_values, with_effort)

    def joint_states_batch(
        self, flats: np.ndarray, nq: int, nv: int, wall_ns: list[int]
    ) -> list[bytes] | None:
        """joint_states of many samples (rows of flats: qpos, qvel, tau) in two compiled calls;
        None when they are not this model's."""
        from server import foxglove_kernels as kernels

        model = self.model
        if nq != model.nq or nv != model.nv:
            return None
        with_effort = flats.shape[1] == nq + nv + model.nu and model.nu > 0
        values = np.zeros((len(flats), len(self.joint_names), 3))
        kernels.joint_values_batch(
            flats, self._joint_qpos, nq + self._joint_dof, self._effort_from_tau, nq + nv,
            with_effort, values,
        )  # fmt: skip
        return self._joints_encoder.encode_batch(wall_ns, values, with_effort)

    # --- /scene --------------------------------------------------------------------------
    def scene(self, wall_ns: int) -> bytes:
        """One entity per body with visible geoms, locked to the body's frame."""
        stamp = timestamp(wall_ns)
        entities = []
        for b in range(self.model.nbody):
            primitives = _body_primitives(self.model, b)
            if any(primitives.values()):
                entities.append(
                    fm.SceneEntity(
                        timestamp=stamp,
                        frame_id=self.body_names[b],
                        id=f"body/{self.body_names[b]}",
                        frame_locked=True,
                        cubes=primitives["cubes"],
                        cylinders=primitives["cylinders"],
                        spheres=primitives["spheres"],
                        triangles=primitives["triangles"],
                    )
                )
        return fm.SceneUpdate(entities=entities).encode()


def body_name(model: mujoco.MjModel, body: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or f"body{body}"


def _one_dof_joints(model: mujoco.MjModel) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Hinge and slide joints: names, qpos and dof addresses (free and ball joints are poses:
    they are in /tf)."""
    one_dof = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    joints = [j for j in range(model.njnt) if int(model.jnt_type[j]) in one_dof]
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}" for j in joints]
    qpos = np.array([model.jnt_qposadr[j] for j in joints], dtype=int)
    dof = np.array([model.jnt_dofadr[j] for j in joints], dtype=int)
    return names, qpos, dof


def _effort_map(model: mujoco.MjModel, joint_dofs: np.ndarray) -> np.ndarray:
    """(joints × actuators): a joint's effort = Σ gear · torque of the actuators driving it."""
    out = np.zeros((len(joint_dofs), model.nu))
    dof_row = {int(d): i for i, d in enumerate(joint_dofs)}
    for a in range(model.nu):
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            continue
        row = dof_row.get(int(model.jnt_dofadr[model.actuator_trnid[a, 0]]))
        if row is not None:
            out[row, a] = model.actuator_gear[a, 0]
    return out


DOUBLE = None  # a double's place in a SlotTemplate element


class SlotTemplate:
    """The bytes of a repeated submessage field (protobuf), the doubles' places left open:
    each element is a list of parts, bytes or DOUBLE (its tag is in the bytes before it), and
    all elements end with the same suffix of suffix_len bytes (a timestamp). Encoding is one
    compiled call (foxglove_kernels.fill) and a copy, where the SDK's message objects cost ~5 µs
    an element (the cost of /tf and /joints at 1 kHz). Field order on the wire is free in
    protobuf, and an explicit 0.0 reads as the default: tests decode the output with the
    schema."""

    def __init__(self, field_number: int, elements: list[list[bytes | None]], suffix_len: int):
        parts, slots, suffix_at, offset = [], [], [], 0
        for element in elements:
            size = sum(8 if part is DOUBLE else len(part) for part in element) + suffix_len
            head = bytes([field_number << 3 | 2]) + _varint(size)
            parts.append(head)
            offset += len(head)
            row = []
            for part in element:
                if part is DOUBLE:
                    row.append(offset)
                    part = bytes(8)
                parts.append(part)
                offset += len(part)
            suffix_at.append(offset)
            parts.append(bytes(suffix_len))
            offset += suffix_len
            slots.append(row)
        self.template = np.frombuffer(b"".join(parts), dtype=np.uint8).copy()
        width = len(slots[0]) if slots else 0  # a model without joints: no elements
        self.slots = np.array(slots, dtype=np.int64).reshape(len(elements), width)
        self.suffix_at = np.array(suffix_at, dtype=np.int64)

    def encode(self, values: np.ndarray, suffix: bytes = b"") -> bytes:
        """values (elements, doubles) in slot order, quantized as they are written."""
        from server import foxglove_kernels as kernels

        values = np.ascontiguousarray(values[:, : self.slots.shape[1]], dtype=np.float64)
        kernels.fill(
            self.template, self.slots, values, np.frombuffer(suffix, dtype=np.uint8),
            self.suffix_at,
        )  # fmt: skip
        return self.template.tobytes()

    def encode_rows(self, values: np.ndarray) -> np.ndarray:
        """Many messages at once (no suffix): values (messages, elements, doubles) → a
        (messages, bytes) array, one message a row."""
        from server import foxglove_kernels as kernels

        k = self.slots.shape[1]
        out = np.empty((len(values), len(self.template)), dtype=np.uint8)
        if not self.slots.size:  # no elements (a model without joints)
            return out
        flat = np.ascontiguousarray(values[:, :, :k], dtype=np.float64).reshape(len(values), -1)
        exact = np.zeros(flat.shape[1], dtype=np.bool_)
        kernels.fill_rows(self.template, self.slots.reshape(-1), flat, exact, out)
        return out


def _double_fields(*numbers: int) -> list[bytes | None]:
    """Parts of doubles with these field numbers (wire type 1: 64-bit)."""
    out: list[bytes | None] = []
    for number in numbers:
        out += [bytes([number << 3 | 1]), DOUBLE]
    return out


class TransformsEncoder:
    """foxglove.FrameTransforms of a fixed list of (parent, child) frames.

    foxglove.FrameTransform: 1 timestamp (google.protobuf.Timestamp: 1 seconds, 2 nanos), 2
    parent_frame_id, 3 child_frame_id, 4 translation (Vector3: 1 x, 2 y, 3 z), 5 rotation
    (Quaternion: 1 x, 2 y, 3 z, 4 w)."""

    _VECTOR = bytes([4 << 3 | 2, 27])  # translation: 3 doubles, 9 bytes each
    _QUATERNION = bytes([5 << 3 | 2, 36])
    # poses are (x, y, z, qw, qx, qy, qz); the wire order is x y z, then qx qy qz qw
    _WIRE_ORDER = (0, 1, 2, 4, 5, 6, 3)

    def __init__(self, pairs: list[tuple[str, str]]):
        self.pairs = pairs
        self._elements = [
            [
                _string_field(2, parent) + _string_field(3, child),
                self._VECTOR,
                *_double_fields(1, 2, 3),
                self._QUATERNION,
                *_double_fields(1, 2, 3, 4),
            ]
            for parent, child in pairs
        ]
        self._templates: dict[int, SlotTemplate] = {}  # by timestamp length

    def encode(self, wall_ns: int, poses: np.ndarray) -> bytes:
        """poses (n, 7): x, y, z [m], qw, qx, qy, qz of the n frames in their parents."""
        stamp = _message_field(1, _timestamp_bytes(wall_ns))
        template = self._templates.get(len(stamp))
        if template is None:
            template = self._templates[len(stamp)] = SlotTemplate(1, self._elements, len(stamp))
        return template.encode(poses[:, self._WIRE_ORDER], stamp)


class JointStatesEncoder:
    """foxglove.JointStates of fixed joints: 1 timestamp, 2 joints (JointState: 1 name, 2
    position, 3 velocity, 4 acceleration, 5 effort; the last four optional)."""

    def __init__(self, names: list[str]):
        named = [_string_field(1, name) for name in names]
        self._with_effort = SlotTemplate(2, [[n, *_double_fields(2, 3, 5)] for n in named], 0)
        self._without_effort = SlotTemplate(2, [[n, *_double_fields(2, 3)] for n in named], 0)

    def encode(self, wall_ns: int, values: np.ndarray, with_effort: bool) -> bytes:
        """values (joints, 3): position, velocity, effort (ignored without effort)."""
        template = self._with_effort if with_effort else self._without_effort
        return _message_field(1, _timestamp_bytes(wall_ns)) + template.encode(values)

    def encode_batch(self, wall_ns: list[int], values: np.ndarray, with_effort: bool) -> list:
        """Many samples: values (samples, joints, 3); one JointStates each."""
        template = self._with_effort if with_effort else self._without_effort
        rows = template.encode_rows(values)
        return [
            _message_field(1, _timestamp_bytes(ns)) + row.tobytes()
            for ns, row in zip(wall_ns, rows, strict=True)
        ]


class StatesEncoder:
    """wheelie.State of many samples of one layout (nq, nv, nu) at once: a fixed byte row,
    sim time (exact) and the doubles written in by one compiled call."""

    def __init__(self, nq: int, nv: int, nu: int):
        parts: list[bytes | None] = [b"\x09", DOUBLE]  # 1 sim_time_s
        for number, n in ((2, nq), (3, nv), (4, nu)):
            if n:
                parts += [_TAGS[number], _varint(8 * n), *([DOUBLE] * n)]
        row, slots, offset = [], [], 0
        for part in parts:
            if part is DOUBLE:
                slots.append(offset)
                part = bytes(8)
            row.append(part)
            offset += len(part)
        self._template = np.frombuffer(b"".join(row), dtype=np.uint8).copy()
        self._slots = np.array(slots, dtype=np.int64)
        self._exact = np.zeros(len(slots), dtype=np.bool_)
        self._exact[0] = True  # sim time: not quantized (replay seeks on it)

    def encode_batch(self, times_s: np.ndarray, flats: np.ndarray) -> list[bytes]:
        """times_s (samples,), flats (samples, nq + nv + nu): one message each."""
        from server import foxglove_kernels as kernels

        values = np.ascontiguousarray(np.column_stack((times_s, flats)), dtype=np.float64)
        out = np.empty((len(values), len(self._template)), dtype=np.uint8)
        kernels.fill_rows(self._template, self._slots, values, self._exact, out)
        return [row.tobytes() for row in out]


def _timestamp_bytes(wall_ns: int) -> bytes:
    seconds, nanos = divmod(wall_ns, 1_000_000_000)
    return b"\x08" + _varint(seconds) + b"\x10" + _varint(nanos)


def _string_field(number: int, text: str) -> bytes:
    return _message_field(number, text.encode())


def _message_field(number: int, payload: bytes) -> bytes:
    return bytes([number << 3 | 2]) + _varint(len(payload)) + payload


def _quaternion(q_wxyz: Vec) -> fm.Quaternion:
    w, x, y, z = (float(c) for c in q_wxyz)
    return fm.Quaternion(x=x, y=y, z=z, w=w)


def _pose(position: Vec, q_wxyz: Vec = (1.0, 0.0, 0.0, 0.0)) -> fm.Pose:
    x, y, z = (float(c) for c in position)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_quaternion(q_wxyz))


def _color(rgba: Vec) -> fm.Color:
    r, g, b, a = (float(c) for c in rgba)
    return fm.Color(r=r, g=g, b=b, a=a)


def _vector(x: float, y: float, z: float) -> fm.Vector3:
    return fm.Vector3(x=float(x), y=float(y), z=float(z))


MAX_VISIBLE_GROUP = 2  # MuJoCo's viewer shows geom groups 0-2 by default; 3-5 are collision / aux


def _body_primitives(model: mujoco.MjModel, body: int) -> dict[str, list]:
    """The body's visible geoms as Foxglove primitives (poses in the body's frame). Planes and
    height fields are left out: Foxglove's 3D panel draws its own ground grid."""
    out: dict[str, list] = {"cubes": [], "cylinders": [], "spheres": [], "triangles": []}
    for g in np.flatnonzero(model.geom_bodyid == body):
        rgba = _geom_rgba(model, int(g))
        if rgba[3] <= 0.0 or model.geom_group[g] > MAX_VISIBLE_GROUP:
            continue
        for kind, primitive in _geom_primitives(model, int(g), rgba):
            out[kind].append(primitive)
    return out


def _geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = model.geom_matid[g]
    return model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]


def _geom_primitives(model: mujoco.MjModel, g: int, rgba: np.ndarray) -> list[tuple[str, Any]]:
    kind, size = int(model.geom_type[g]), model.geom_size[g]
    pos, quat, color = model.geom_pos[g], model.geom_quat[g], _color(rgba)
    if kind == _BOX:
        return [
            ("cubes", fm.CubePrimitive(pose=_pose(pos, quat), size=_vector(*2 * size), color=color))
        ]
    if kind == _SPHERE:
        d = 2 * size[0]
        return [
            (
                "spheres",
                fm.SpherePrimitive(pose=_pose(pos, quat), size=_vector(d, d, d), color=color),
            )
        ]
    if kind == _ELLIPSOID:
        return [
            (
                "spheres",
                fm.SpherePrimitive(pose=_pose(pos, quat), size=_vector(*2 * size), color=color),
            )
        ]
    if kind == _CYLINDER:
        return [("cylinders", _cylinder(pos, quat, size[0], size[1], color))]
    if kind == _CAPSULE:
        return _capsule(pos, quat, size[0], size[1], color)
    if kind == _MESH and model.geom_dataid[g] >= 0:
        return [("triangles", _mesh(model, int(model.geom_dataid[g]), pos, quat, color))]
    return []


# MuJoCo's enums as ints: numpy's int32 == an mjtGeom member is False
_BOX, _SPHERE, _ELLIPSOID, _CYLINDER, _CAPSULE, _MESH = (
    int(g)
    for g in (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_MESH,
    )
)


def _cylinder(pos, quat, radius: float, half_length: float, color) -> fm.CylinderPrimitive:
    """Foxglove's cylinder is a cone with both ends' scales 1; its axis is z, as MuJoCo's."""
    d = 2 * radius
    return fm.CylinderPrimitive(
        pose=_pose(pos, quat),
        size=_vector(d, d, 2 * half_length),
        bottom_scale=1.0,
        top_scale=1.0,
        color=color,
    )


def _capsule(pos, quat, radius: float, half_length: float, color) -> list[tuple[str, Any]]:
    """A cylinder and a sphere at each end of its z axis."""
    axis = quat_rotate(quat, np.array([0.0, 0.0, half_length]))
    d = 2 * radius
    caps = [
        (
            "spheres",
            fm.SpherePrimitive(
                pose=_pose(pos + s * axis, quat), size=_vector(d, d, d), color=color
            ),
        )
        for s in (1.0, -1.0)
    ]
    return [("cylinders", _cylinder(pos, quat, radius, half_length, color)), *caps]


def _mesh(model: mujoco.MjModel, mesh: int, pos, quat, color) -> fm.TriangleListPrimitive:
    """A mesh's triangles (its vertices in the geom's frame, as MuJoCo centred them)."""
    v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    vertices = model.mesh_vert[v0 : v0 + nv]
    points = [fm.Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in vertices]
    indices = model.mesh_face[f0 : f0 + nf].reshape(-1).astype(int).tolist()
    return fm.TriangleListPrimitive(
        pose=_pose(pos, quat), points=points, color=color, indices=indices
    )


# --- markers: targets, plan, MPC prediction -------------------------------------------------
GOAL_RGBA = (0.95, 0.55, 0.1, 0.9)
EE_RGBA = (0.2, 0.8, 0.3, 0.8)
GAZE_RGBA = (0.3, 0.6, 1.0, 0.9)
PLAN_RGBA = (0.95, 0.8, 0.1, 0.9)
MPC_RGBA = (0.9, 0.2, 0.9, 0.9)
PATH_Z_M = 0.005  # ground paths just above the floor
PATH_WIDTH_M = 0.02


def targets_update(targets: Mapping[str, Any] | None, wall_ns: int) -> bytes:
    """/markers/targets from a snapshot's `targets` (goal {x, y, heading}, ee {name: {position,
    rotation}} in the heading frame, gaze [x, y, z] in the world): all entities replaced."""
    stamp, targets = timestamp(wall_ns), targets or {}
    entities = []
    if targets.get("goal"):
        entities.append(_goal_entity(targets["goal"], stamp))
    for name, pose in sorted((targets.get("ee") or {}).items()):
        entities.append(_ee_entity(name, pose, stamp))
    if targets.get("gaze") is not None:
        entities.append(_gaze_entity(targets["gaze"], stamp))
    return _replace_all(entities)


def _goal_entity(goal: Mapping[str, Any], stamp) -> fm.SceneEntity:
    """An arrow along the goal heading (none when the goal keeps the heading), a disc, a label."""
    x, y, heading = float(goal["x"]), float(goal.get("y") or 0.0), goal.get("heading")
    color = _color(GOAL_RGBA)
    disc = _cylinder(np.array([x, y, 0.005]), (1.0, 0.0, 0.0, 0.0), 0.12, 0.005, color)
    arrows = []
    if heading is not None:
        q = (math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2))
        arrows.append(
            fm.ArrowPrimitive(
                pose=_pose((x, y, 0.02), q),
                shaft_length=0.3,
                shaft_diameter=0.03,
                head_length=0.1,
                head_diameter=0.08,
                color=color,
            )
        )
    label = fm.TextPrimitive(
        pose=_pose((x, y, 0.3)),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=color,
        text="goal",
    )
    return fm.SceneEntity(
        timestamp=stamp, frame_id="world", id="goal", cylinders=[disc], arrows=arrows, texts=[label]
    )


def _ee_entity(name: str, pose: Mapping[str, Any], stamp) -> fm.SceneEntity:
    """A cube at the target with its x/y/z axes as red/green/blue arrows, in "heading"."""
    position = np.asarray(pose["position"], dtype=float)
    q = quat_from_matrix(np.asarray(pose["rotation"], dtype=float))
    axes = []
    for axis, rgba in ((0, (1, 0, 0, 1)), (1, (0, 1, 0, 1)), (2, (0, 0, 1, 1))):
        q_axis = quat_mul(q, _AXIS_FROM_X[axis])
        axes.append(
            fm.ArrowPrimitive(
                pose=_pose(position, q_axis),
                shaft_length=0.08,
                shaft_diameter=0.008,
                head_length=0.02,
                head_diameter=0.016,
                color=_color(rgba),
            )
        )
    cube = fm.CubePrimitive(
        pose=_pose(position, q), size=_vector(0.04, 0.04, 0.04), color=_color(EE_RGBA)
    )
    return fm.SceneEntity(
        timestamp=stamp, frame_id="heading", id=f"ee/{name}", cubes=[cube], arrows=axes
    )


# Foxglove arrows point along their pose's x: the rotations taking x to x, y and z.
_AXIS_FROM_X = (
    np.array([1.0, 0.0, 0.0, 0.0]),
    np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]),
    np.array([math.cos(math.pi / 4), 0.0, -math.sin(math.pi / 4), 0.0]),
)


def _gaze_entity(point: Sequence[float], stamp) -> fm.SceneEntity:
    sphere = fm.SpherePrimitive(
        pose=_pose(point), size=_vector(0.06, 0.06, 0.06), color=_color(GAZE_RGBA)
    )
    return fm.SceneEntity(timestamp=stamp, frame_id="world", id="gaze", spheres=[sphere])


def path_update(entity_id: str, xy_m: Any | None, rgba: Sequence[float], wall_ns: int) -> bytes:
    """A ground path (world x, y [m]) as a line strip; no path: the entity is deleted."""
    if xy_m is None or len(xy_m) < 2:
        return _replace_all([])
    xy = quantized(np.asarray(xy_m, dtype=float)[:, :2]).tolist()  # compresses ~2x better
    points = [fm.Point3(x=x, y=y, z=PATH_Z_M) for x, y in xy]
    line = fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineStrip,
        pose=_pose((0.0, 0.0, 0.0)),
        thickness=PATH_WIDTH_M,
        points=points,
        color=_color(rgba),
    )
    entity = fm.SceneEntity(
        timestamp=timestamp(wall_ns), frame_id="world", id=entity_id, lines=[line]
    )
    return _replace_all([entity])


MPC_MARKER_MAX_HZ = 10.0
_UNSET = object()


class MarkerState:
    """Which markers changed since they were last sent: the targets and the plan on any
    change, the MPC prediction (new every 10 ms) at most at MPC_MARKER_MAX_HZ of sim time."""

    def __init__(self):
        self._targets: Any = _UNSET
        self._plan: Any = _UNSET
        self._mpc: Any = _UNSET
        self._mpc_t_s: float | None = None

    def changes(self, t_s: float, targets, plan_xy, mpc_xy, wall_ns: int, every: bool = False):
        """(topic, encoded SceneUpdate) of what changed; every: all three (a new viewer)."""
        if every or self._targets is _UNSET or targets != self._targets:
            self._targets = targets
            yield "/markers/targets", targets_update(targets, wall_ns)
        if every or not _same_path(plan_xy, self._plan):
            self._plan = plan_xy
            yield "/markers/plan", path_update("plan", plan_xy, PLAN_RGBA, wall_ns)
        if (
            every
            or due(t_s, self._mpc_t_s, MPC_MARKER_MAX_HZ)
            and not _same_path(mpc_xy, self._mpc)
        ):
            self._mpc, self._mpc_t_s = mpc_xy, t_s
            yield "/markers/mpc", path_update("mpc", mpc_xy, MPC_RGBA, wall_ns)


def _same_path(a: Any, b: Any) -> bool:
    if a is b:
        return True
    if a is None or b is None or b is _UNSET:
        return False
    return np.array_equal(np.asarray(a), np.asarray(b))


def due(t_s: float, last_t_s: float | None, rate_hz: float) -> bool:
    """At least 1/rate_hz of sim time since last_t_s (None: never; time going back, a reset,
    starts again)."""
    return last_t_s is None or not 0.0 <= t_s - last_t_s < 1.0 / rate_hz - 1e-9


def _replace_all(entities: list) -> bytes:
    """Deletions apply before entities: the topic then shows exactly these."""
    deletion = fm.SceneEntityDeletion(type=fm.SceneEntityDeletionType.All)
    return fm.SceneUpdate(deletions=[deletion], entities=entities).encode()


# --- quaternions (wxyz, as MuJoCo) ----------------------------------------------------------
def quat_mul(a: Vec, b: Vec) -> np.ndarray:
    """a ⊗ b of wxyz quaternions (MuJoCo's convention)."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return out


def quat_rotate(q: Sequence[float], v: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=float))
    return m.reshape(3, 3) @ v


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).reshape(9))
    return q


_WARM_MJCF = """
<mujoco>
  <worldbody>
    <body name="base"><freejoint/><geom size="0.1"/>
      <body name="link"><joint name="hinge"/><geom size="0.1"/></body>
    </body>
  </worldbody>
  <actuator><motor joint="hinge"/></actuator>
</mujoco>
"""


def warm_kernels() -> None:
    """Compile (or load from numba's cache) every kernel signature the recorder and the live
    server use, on a tiny model: what `wheelie warmup` can call so that the first recording on
    a new machine does not compile (~6 s on 2 cores) while its loop runs."""
    model = mujoco.MjModel.from_xml_string(_WARM_MJCF)
    frames = SceneFrames(model, "base")
    nq, nv, nu = model.nq, model.nv, model.nu
    flats = np.zeros((2, nq + nv + nu))
    frames.set_qpos(model.qpos0)
    frames.transforms(0)
    frames.joint_states(StateSample(0.0, flats[0].copy(), nq, nv), 0)
    frames.joint_states_batch(flats, nq, nv, [0, 1])
    frames.joint_states_batch(flats[:, : nq + nv].copy(), nq, nv, [0, 1])  # without torques
    StatesEncoder(nq, nv, nu).encode_batch(np.zeros(2), flats)
