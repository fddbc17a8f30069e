"""The live Foxglove server answered by a WebSocket client speaking Foxglove's protocol
(subprotocol foxglove.sdk.v1, what foxglove-sdk 0.30 speaks): every channel advertised with its
schema, messages decoded with it, the sim loop not stalled while a client takes everything;
the API's token rules (a non-loopback bind needs the token, which clients send as `?token=`);
`wheelie serve --foxglove-port` end to end."""

from __future__ import annotations

import base64
import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict
from serverkit import free_port, hold_factory, wait_for
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from server.foxglove_live import FoxgloveServer, LiveServerError
from server.loop import SimLoop
from server.recording import read_file

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # server → client binary opcode: subscription id u32, log time u64, payload


class FoxgloveClient:
    """The client side of Foxglove's WebSocket protocol, as much as a test needs."""

    def __init__(self, url: str):
        self.ws = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10)
        assert self.ws.subprotocol == SUBPROTOCOL
        self.channels: dict[int, dict] = {}
        self._by_subscription: dict[int, dict] = {}
        self._classes: dict[int, type] = {}

    def advertised(self, topics: set[str], timeout_s: float = 10.0) -> dict[str, dict]:
        """Read control messages until every topic is advertised; {topic: channel}."""
        deadline = time.monotonic() + timeout_s
        while not topics <= {c["topic"] for c in self.channels.values()}:
            assert time.monotonic() < deadline, f"advertised: {self._topics()}"
            self._take(self.ws.recv(timeout=timeout_s))
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe_all(self) -> None:
        subscriptions = [{"id": i, "channelId": cid} for i, cid in enumerate(self.channels)]
        self._by_subscription = {s["id"]: self.channels[s["channelId"]] for s in subscriptions}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def messages(self, seconds: float) -> list[tuple[str, int, dict]]:
        """(topic, log time, decoded message) received for `seconds`."""
        out, deadline = [], time.monotonic() + seconds
        while time.monotonic() < deadline:
            frame = self.ws.recv(timeout=5)
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                subscription, log_ns = struct.unpack_from("<IQ", frame, 1)
                channel = self._by_subscription[subscription]
                out.append((channel["topic"], log_ns, self._decode(channel, frame[13:])))
            else:
                self._take(frame)
        return out

    def _take(self, frame) -> None:
        if isinstance(frame, str):
            message = json.loads(frame)
            if message["op"] == "advertise":
                self.channels.update({c["id"]: c for c in message["channels"]})

    def _decode(self, channel: dict, payload: bytes) -> dict:
        if channel["encoding"] == "json":
            return json.loads(payload)
        assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
        if channel["id"] not in self._classes:
            pool = descriptor_pool.DescriptorPool()
            files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
            for file in files.file:
                pool.Add(file)
            descriptor = pool.FindMessageTypeByName(channel["schemaName"])
            self._classes[channel["id"]] = message_factory.GetMessageClass(descriptor)
        message = self._classes[channel["id"]].FromString(payload)
        return MessageToDict(message, preserving_proto_field_name=True)

    def _topics(self) -> set[str]:
        return {c["topic"] for c in self.channels.values()}

    def close(self) -> None:
        self.ws.close()


LIVE_TOPICS = {"/tf", "/scene", "/joints", "/state", "/diagnostics", "/markers/targets"}


def _watch(client, loop, seconds: float = 1.5):
    """Every channel subscribed: the messages of `seconds`, and the sim's rate meanwhile."""
    client.subscribe_all()
    t0_sim, t0_wall = loop.snapshot().t_s, time.monotonic()
    received = client.messages(seconds)
    return received, (loop.snapshot().t_s - t0_sim) / (time.monotonic() - t0_wall)


def test_live_server_serves_the_channels_and_the_loop_keeps_its_rate(robot):
    loop = SimLoop(robot, hold_factory, scenario="goal")
    loop.start()
    server = FoxgloveServer(loop, "127.0.0.1", 0)
    client = FoxgloveClient(server.url)
    try:
        channels = client.advertised(LIVE_TOPICS)
        assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
        assert channels["/joints"]["schemaName"] == "foxglove.JointStates"
        received, sim_rate = _watch(client, loop)
    finally:
        client.close()
        server.stop()
        loop.stop()
    topics = {t for t, _, _ in received}
    assert LIVE_TOPICS - {"/scene", "/markers/targets"} <= topics
    # not a speed figure (those are benchmarks): a client that took everything must not stall
    # the loop; a loaded 2-core host alone moves the rate by tens of percent
    assert sim_rate > 0.5, f"the sim ran at {sim_rate:.2f}x real time with a client connected"
    tf = next(m for t, _, m in received if t == "/tf")
    frames = {x["child_frame_id"] for x in tf["transforms"]}
    assert {"heading"} | {robot.frames["base_body"]} <= frames
    joints = next(m for t, _, m in received if t == "/joints")
    assert {j["name"] for j in joints["joints"]} >= set(robot.actuator_names)
    log_times = [ns for _, ns, _ in received]
    assert abs(log_times[-1] / 1e9 - time.time()) < 60  # wall clock, not sim time


def refused_status(url: str) -> int:
    """The HTTP status the handshake to `url` was refused with (fails if it was accepted)."""
    with pytest.raises(InvalidStatus) as refused:
        connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10).close()
    return refused.value.response.status_code


def test_a_non_loopback_bind_without_token_is_refused(loop):
    port = free_port()
    for host, token in (("0.0.0.0", None), ("::", None), ("0.0.0.0", "")):
        with pytest.raises(LiveServerError, match="no --token"):
            FoxgloveServer(loop, host, port, token)
    with pytest.raises(OSError):  # and nothing was left listening
        connect(f"ws://127.0.0.1:{port}", open_timeout=2)


def test_loopback_needs_no_token_as_the_apis_reads(loop):
    server = FoxgloveServer(loop, "127.0.0.1", 0, token="t0ken")
    try:
        client = FoxgloveClient(server.url)  # no ?token=: a loopback bind's reads are open
        assert "/state" in client.advertised({"/state"})
        client.close()
    finally:
        server.stop()


def test_a_wildcard_bind_admits_only_the_token_and_the_loop_keeps_its_rate(robot):
    loop = SimLoop(robot, hold_factory, scenario="goal")
    loop.start()
    server = FoxgloveServer(loop, "0.0.0.0", 0, token="s3cret")
    url = f"ws://127.0.0.1:{server.port}"
    try:
        assert server.url == f"ws://0.0.0.0:{server.port}" and server.needs_token
        assert refused_status(url) == 401
        assert refused_status(f"{url}/?token=wrong") == 401
        assert refused_status(f"{url}/?token=s3cret2") == 401
        client = FoxgloveClient(f"{url}/?token=s3cret")  # what Foxglove's URL field takes
        try:
            assert client.advertised(LIVE_TOPICS)["/tf"]["schemaName"] == "foxglove.FrameTransforms"
            received, sim_rate = _watch(client, loop)
        finally:
            client.close()
    finally:
        server.stop()
        loop.stop()
    assert LIVE_TOPICS - {"/scene", "/markers/targets"} <= {t for t, _, _ in received}
    assert sim_rate > 0.5, f"the sim ran at {sim_rate:.2f}x real time through the gate"


def test_serve_with_foxglove_port_end_to_end(tmp_path):
    api_port, fox_port = free_port(), free_port()
    token = "t0ken"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--robot",
            "wip7",
            "--scenario",
            "goal",
            "--no-ui",
            "--host",
            "0.0.0.0",
            "--token",
            token,
            "--api-port",
            str(api_port),
            "--foxglove-port",
            str(fox_port),
            "--runs-dir",
            str(tmp_path),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    headers = {"authorization": f"Bearer {token}"}
    try:

        def health():
            try:
                url = f"http://127.0.0.1:{api_port}/api/health"
                return httpx.get(url, headers=headers, timeout=1).json()
            except (httpx.HTTPError, ValueError):
                return None

        wait_for(health, timeout_s=60, interval_s=0.2)
        assert refused_status(f"ws://127.0.0.1:{fox_port}") == 401  # the API's token rules
        client = FoxgloveClient(f"ws://127.0.0.1:{fox_port}/?token={token}")
        try:
            assert "/tf" in client.advertised({"/tf", "/joints"})
        finally:
            client.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"Foxglove: ws://0.0.0.0:{fox_port}/?token=<the --token>" in out
    assert token not in out + err  # never printed: logs keep it
    (recording,) = tmp_path.glob("*-wip7-goal.mcap")
    file = read_file(recording, {"/markers/targets"})
    assert file.report.complete and "wheelie.parameters" in file.metadata  # the snapshot tap
    goal = file.messages[0].message["entities"][0]
    assert goal["id"] == "goal"


def test_the_foxglove_layout_in_docs_is_the_generated_one():
    from server.foxglove_layout import LAYOUT_PATH, layout_json

    assert LAYOUT_PATH.read_text() == layout_json(), "python -m server.foxglove_layout"
