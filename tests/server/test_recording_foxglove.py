"""A fresh `wheelie run` recording read as a user's tools read it: mcap's seeking reader (what
Foxglove uses), every message decoded with the schema in the file (protobuf descriptors, JSON
schemas), /tf against MuJoCo's body poses, run information and attachments, log times on the
epoch, sequence numbers; the `mcap` CLI when it is installed."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
import tomllib

import jsonschema
import mujoco
import numpy as np
import pytest
from google.protobuf.json_format import MessageToDict
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from robots import load_robot
from server.runner import run_scenario

pytestmark = pytest.mark.e2e

TOPICS = {
    "/tf",
    "/scene",
    "/joints",
    "/state",
    "/diagnostics",
    "/commands",
    "/markers/targets",
    "/markers/plan",
    "/markers/mpc",
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """0.3 s of Krang carrying the cup, recorded at the control rate; its decoded messages."""
    out = tmp_path_factory.mktemp("run")
    started_ns = time.time_ns()
    metrics = run_scenario("krang", "cup-tray", duration_s=0.3, out_dir=out, record_rate_hz=1000.0)
    path = out / "run.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), _JsonDecoders()])
        summary = reader.get_summary()
        decoded = [
            (channel.topic, message, _as_dict(value))
            for _, channel, message, value in reader.iter_decoded_messages(log_time_order=False)
        ]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return {
        "path": path,
        "metrics": metrics,
        "summary": summary,
        "messages": decoded,
        "metadata": metadata,
        "attachments": attachments,
        "started_ns": started_ns,
        "ended_ns": time.time_ns(),
    }


class _JsonDecoders(DecoderFactory):
    """JSON channels: decoded and validated against the JSON schema in the file."""

    def decoder_for(self, message_encoding: str, schema):
        if message_encoding != "json" or schema is None or schema.encoding != "jsonschema":
            return None
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))

        def decode(data: bytes) -> dict:
            message = json.loads(data)
            validator.validate(message)
            return message

        return decode


def _as_dict(value) -> dict:
    """Protobuf messages (mcap-protobuf-support decodes them with the file's descriptors)
    as dicts, every field included."""
    if isinstance(value, dict):
        return value
    return MessageToDict(
        value, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )


def _topic(run, topic: str) -> list[tuple]:
    return [(m, d) for t, m, d in run["messages"] if t == topic]


def test_every_channel_has_a_schema_and_decodes(run):
    summary = run["summary"]
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == TOPICS
    schema_names = {t: summary.schemas[c.schema_id].name for t, c in topics.items()}
    assert schema_names["/tf"] == "foxglove.FrameTransforms"
    assert schema_names["/scene"] == schema_names["/markers/plan"] == "foxglove.SceneUpdate"
    assert schema_names["/joints"] == "foxglove.JointStates"
    assert schema_names["/state"] == "wheelie.State"
    counts = {t: 0 for t in TOPICS}
    for topic, *_ in run["messages"]:
        counts[topic] += 1
    assert counts["/state"] == counts["/joints"] == 300  # 0.3 s at 1 kHz
    assert 30 <= counts["/tf"] <= 31 and 30 <= counts["/diagnostics"] <= 31  # 100 Hz
    assert summary.statistics.message_count == len(run["messages"])
    assert summary.chunk_indexes and all(i.message_index_length > 0 for i in summary.chunk_indexes)


def test_log_times_are_wall_clock_and_sequences_count(run):
    by_channel: dict[str, list] = {}
    for topic, message, _ in run["messages"]:
        by_channel.setdefault(topic, []).append(message)
    for topic, messages in by_channel.items():
        times = [m.log_time for m in messages]
        assert times == sorted(times), topic
        assert run["started_ns"] <= times[0] and times[-1] <= run["ended_ns"], topic
        assert [m.sequence for m in messages] == list(range(1, len(messages) + 1)), topic
    states = _topic(run, "/state")
    sim = [d["sim_time_s"] for _, d in states]
    assert sim[0] == pytest.approx(0.001) and np.allclose(np.diff(sim), 0.001)


def test_run_information_is_metadata_and_the_robot_is_attached(run):
    meta = run["metadata"]
    assert {"wheelie.run", "wheelie.parameters", "wheelie.metrics", "wheelie.session"} <= set(meta)
    info = meta["wheelie.run"]
    assert (info["robot"], info["scenario"], info["controller"]) == (
        "krang",
        "cup-tray",
        "hierarchical",
    )
    assert json.loads(info["record_rate_hz"]) == 1000.0 and len(info["commit"]) in (7, 40)
    assert json.loads(info["tray"]) is True and json.loads(info["cup"]) is True
    metrics = {k: _value(v) for k, v in meta["wheelie.metrics"].items()}
    assert metrics["success"] == run["metrics"]["success"]
    assert metrics["sim_time_s"] == pytest.approx(0.3)
    parameters = json.loads(meta["wheelie.parameters"]["tasks"])
    assert "com_angle" in parameters
    files = run["attachments"]
    assert set(files) == {
        "krang.xml",
        "robot.toml",
        "scenarios/cup-tray.toml",
        "foxglove-layout.json",
    }
    layout = json.loads(files["foxglove-layout.json"])
    assert layout["content"]["items"][0]["content"]["config"]["followTf"] == "heading"
    model = mujoco.MjModel.from_xml_string(files["krang.xml"].decode())
    assert model.nq == json.loads(info["nq"])  # the scene as recorded: tray and cup included
    assert tomllib.loads(files["robot.toml"].decode())["mjcf"] == "krang.xml"


def _value(text: str):
    """Metadata values: strings as they are, the rest JSON."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def test_tf_matches_mujoco_body_poses(run):
    """Compose each body's chain of /tf transforms and compare it with MuJoCo's forward
    kinematics of the /state recorded with the same log time."""
    robot = load_robot("krang", tray=True, cup=True)
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    states = {m.log_time: d for m, d in _topic(run, "/state")}
    checked = 0
    for message, tf in _topic(run, "/tf")[::7]:
        data.qpos[:] = states[message.log_time]["qpos"]
        mujoco.mj_kinematics(model, data)
        world = _compose(tf["transforms"])
        for body in range(1, model.nbody):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body)
            position, quaternion = world[name]
            assert np.allclose(position, data.xpos[body], atol=1e-7), name
            assert abs(abs(np.dot(quaternion, data.xquat[body])) - 1.0) < 1e-7, name
        checked += 1
    assert checked >= 4
    heading = world["heading"]
    assert heading[0][2] == pytest.approx(robot.wheel_radius_m)


def _compose(transforms: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World poses (position, wxyz) of every child frame of a FrameTransforms message."""
    parent_of = {t["child_frame_id"]: t for t in transforms}
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {"world": (np.zeros(3), np.eye(4)[0])}

    def pose(frame: str):
        if frame not in out:
            t = parent_of[frame]
            p_parent, q_parent = pose(t["parent_frame_id"])
            tr, rot = t["translation"], t["rotation"]
            q_local = np.array([rot["w"], rot["x"], rot["y"], rot["z"]])
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, q_parent)
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, q_parent, q_local)
            out[frame] = (p_parent + R.reshape(3, 3) @ [tr["x"], tr["y"], tr["z"]], q)
        return out[frame]

    for frame in parent_of:
        pose(frame)
    return out


def test_joints_by_name_scene_and_markers(run):
    robot = load_robot("krang", tray=True, cup=True)
    (state_msg, state), (joints_msg, joints) = (
        _topic(run, "/state")[100],
        _topic(run, "/joints")[100],
    )
    assert state_msg.log_time == joints_msg.log_time
    by_name = {j["name"]: j for j in joints["joints"]}
    assert set(robot.actuator_names) <= set(by_name)
    waist = by_name["JWaist"]
    assert waist["position"] == pytest.approx(state["qpos"][robot.mj_joint_qpos_adr("JWaist")])
    assert waist["velocity"] == pytest.approx(state["qvel"][robot.mj_joint_dof_adr("JWaist")])
    actuator = robot.actuator_names.index("JWaist")
    assert waist["effort"] == pytest.approx(state["tau"][actuator])
    ((_, scene),) = _topic(run, "/scene")
    frames = {e["frame_id"] for e in scene["entities"]}
    assert {"Base", "LWheel", "tray", "cup"} <= frames
    assert all(e["frame_locked"] for e in scene["entities"])
    wheel = next(e for e in scene["entities"] if e["frame_id"] == "LWheel")
    assert wheel["cylinders"] and wheel["cylinders"][0]["top_scale"] == 1.0
    (_, targets), *_ = _topic(run, "/markers/targets")
    goal = next(e for e in targets["entities"] if e["id"] == "goal")
    assert goal["cylinders"][0]["pose"]["position"]["x"] == pytest.approx(5.0)
    (_, plan), *_ = _topic(run, "/markers/plan")
    assert len(plan["entities"][0]["lines"][0]["points"]) > 10
    assert _topic(run, "/markers/mpc")
    ((_, command),) = _topic(run, "/commands")
    assert command["command"]["type"] == "set_goal" and command["accepted"]
    _, diagnostics = _topic(run, "/diagnostics")[-1]
    assert {"theta", "theta_ref", "qp_solve_us", "task_errors"} <= set(diagnostics)


def test_the_mcap_cli_reads_it(run):
    """The `mcap` CLI (Go), where installed: `mcap doctor` finds no problem, `info` counts."""
    cli = shutil.which("mcap")
    if cli is None:
        pytest.skip(
            "the mcap CLI is not installed (go install github.com/foxglove/mcap/go/cli/mcap)"
        )
    doctor = subprocess.run([cli, "doctor", str(run["path"])], capture_output=True, text=True)
    assert doctor.returncode == 0, doctor.stdout + doctor.stderr
    info = subprocess.run([cli, "info", str(run["path"])], capture_output=True, text=True)
    assert (
        info.returncode == 0 and "/tf" in info.stdout and "foxglove.FrameTransforms" in info.stdout
    )


SHAPES_MJCF = """
<mujoco>
  <asset><mesh name="tetra" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/></asset>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body name="thing" pos="0 0 1">
      <freejoint/>
      <geom type="capsule" size="0.05 0.2" rgba="1 0 0 1"/>
      <geom type="ellipsoid" size="0.1 0.2 0.3" pos="0 0 0.5"/>
      <geom type="mesh" mesh="tetra" pos="0.3 0 0"/>
      <geom type="box" size="0.1 0.1 0.1" rgba="0 0 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_scene_draws_capsules_ellipsoids_and_meshes():
    """The robots here have boxes, cylinders and spheres only: a model with the other shapes."""
    from mcap.records import Channel, Schema

    from server.foxglove_messages import PROTOBUF_TOPICS, SceneFrames
    from server.recording import Decoder

    frames = SceneFrames(mujoco.MjModel.from_xml_string(SHAPES_MJCF))
    schema = PROTOBUF_TOPICS["/scene"]
    scene = Decoder().decode(
        Schema(id=1, name=schema.name, encoding=schema.encoding, data=schema.data),
        Channel(id=1, schema_id=1, topic="/scene", message_encoding="protobuf", metadata={}),
        frames.scene(time.time_ns()),
    )
    (thing,) = [e for e in scene["entities"] if e["frame_id"] == "thing"]  # no plane entity
    assert len(thing["cylinders"]) == 1 and len(thing["spheres"]) == 3  # capsule + ellipsoid
    assert thing["spheres"][2]["size"] == {"x": 0.2, "y": 0.4, "z": 0.6}
    assert not thing["cubes"]  # the invisible box (alpha 0) is left out
    (mesh,) = thing["triangles"]
    assert len(mesh["points"]) == 4 and len(mesh["indices"]) % 3 == 0


def test_the_kernels_warm_up_on_a_tiny_model():
    """What `wheelie warmup` can call: every kernel signature, compiled or loaded."""
    from server.foxglove_messages import warm_kernels

    warm_kernels()
