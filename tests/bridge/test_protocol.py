"""server.protocol: command validation, status/state encoding, key expressions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server import commands as sc
from server import protocol as proto

ENV = {"operator": "op", "seq": 1, "t": 12.5}


def payload(**fields) -> bytes:
    return json.dumps({**ENV, **fields}).encode()


def test_drive_decodes_into_the_server_command():
    cmd = proto.decode_command("drive", payload(v=0.3, omega=-0.2))
    assert cmd.envelope == proto.Envelope(operator="op", seq=1, t=12.5)
    assert cmd.server_commands() == [sc.SetDrive(v=0.3, omega=-0.2)]


def test_bare_and_tasks_kinds():
    assert proto.decode_command("arm", payload()).body is None
    assert proto.decode_command("reset", payload()).server_commands() == [sc.Reset()]
    tasks = proto.decode_command("tasks", payload(tasks=[{"name": "balance", "weight": 2.0}]))
    assert tasks.server_commands() == [sc.SetTask(name="balance", weight=2.0)]


@pytest.mark.parametrize(
    ("kind", "raw", "reason"),
    [
        ("drive", b'{"operator":"op","seq":1,"t":1,"v":NaN,"omega":0}', "malformed"),
        ("drive", b'{"operator":"op","seq":1,"t":1,"v":Infinity,"omega":0}', "malformed"),
        ("drive", b'{"operator":"op","seq":1,"t":1,"v":1e999,"omega":0}', "invalid"),
        ("drive", payload(v=99.0, omega=0.0), "invalid"),
        ("drive", payload(v=0.1, omega=0.0, turbo=True), "invalid"),
        ("drive", json.dumps({"v": 0.1, "omega": 0.0}).encode(), "invalid"),  # no envelope
        ("drive", b"[1, 2]", "malformed"),
        ("drive", b"\xff\xfe", "malformed"),
        ("drive", b"{", "malformed"),
        ("goal", payload(x="far"), "invalid"),
        ("arm", payload(extra=1), "invalid"),
        ("drive", json.dumps({**ENV, "seq": -1, "v": 0.0}).encode(), "invalid"),
        ("drive", json.dumps({**ENV, "operator": "a/b", "v": 0.0}).encode(), "invalid"),
        ("drive", b" " * (proto.MAX_PAYLOAD_BYTES + 1), "too_large"),
        ("warp", payload(), "unknown_kind"),
    ],
)
def test_bad_payloads_are_rejected_with_a_reason(kind, raw, reason):
    with pytest.raises(proto.ProtocolError) as info:
        proto.decode_command(kind, raw)
    assert info.value.reason == reason


def _nested(depth: int):
    value: object = 0
    for _ in range(depth):
        value = [value]
    return value


def test_keys_round_trip():
    keys = proto.Keys("krang-01")
    assert keys.cmd("drive", "alice") == "wheelie/krang-01/cmd/alice/drive"
    assert keys.cmd_of("wheelie/krang-01/cmd/bob/ee-target") == ("bob", "ee-target")
    assert keys.operator_of(keys.alive_operator("alice")) == "alice"
    for bad in (
        "wheelie/krang-02/cmd/alice/drive",
        "wheelie/krang-01/cmd/drive",
        "wheelie/krang-01/cmd/alice/warp",
        "wheelie/krang-01/cmd/a$b/drive",
        "wheelie/krang-01/cmd/alice/drive/more",
    ):
        with pytest.raises(proto.ProtocolError):
            keys.cmd_of(bad)
    with pytest.raises(proto.ProtocolError):
        keys.cmd("drive", "a/b")
    with pytest.raises(proto.ProtocolError):
        proto.Keys("a/b")


def test_the_key_is_the_identity():
    """The envelope's name is optional and must match the key's: a forged one is refused."""
    forged = proto.encode_command("drive", "alice", 1, 1.0, v=0.1, omega=0.0)
    with pytest.raises(proto.ProtocolError) as info:
        proto.decode_command("drive", forged, operator="mallory")
    assert info.value.reason == "identity_mismatch"
    bare = json.dumps({"seq": 1, "t": 1.0, "v": 0.1, "omega": 0.0}).encode()
    assert proto.decode_command("drive", bare, operator="bob").envelope.operator == "bob"
    with pytest.raises(proto.ProtocolError):
        proto.decode_command("drive", bare)  # no name anywhere


@pytest.mark.parametrize(
    "raw",
    [
        b"[" * 5000 + b"]" * 5000,
        json.dumps({"operator": "op", "seq": 1, "t": 1.0, "x": _nested(40)}).encode(),
    ],
    ids=["5000-deep", "40-deep"],
)
def test_deep_json_is_malformed_not_a_crash(raw):
    with pytest.raises(proto.ProtocolError) as info:
        proto.decode_command("goal", raw)
    assert info.value.reason == "malformed"


@pytest.mark.parametrize("field", ["seq", "t"])
@pytest.mark.parametrize("value", [True, "1"])
def test_envelope_numbers_are_not_coerced(field, value):
    env = {"operator": "op", "seq": 1, "t": 1.0, field: value}
    with pytest.raises(proto.ProtocolError) as info:
        proto.decode_command("heartbeat", json.dumps(env).encode())
    assert info.value.reason == "invalid"


def test_bare_commands_are_small():
    big = json.dumps({"operator": "op", "seq": 1, "t": 1.0, "pad": "x" * 600}).encode()
    with pytest.raises(proto.ProtocolError) as info:
        proto.decode_command("estop", big)
    assert info.value.reason == "too_large"


def test_state_frame_round_trips_bit_exactly():
    rng = np.random.default_rng(0)
    frame = proto.StateFrame(
        seq=7,
        t_sim_s=1.25,
        t_bridge_s=99.5,
        mode="stopping",
        flags=proto.FLAG_LEASED,
        q=rng.normal(size=26),
        v=rng.normal(size=25),
        tau_nm=rng.normal(size=19),
        com_world_m=rng.normal(size=3),
        diag=rng.normal(size=len(proto.DIAG_NAMES)),
    )
    raw = proto.encode_state(frame)
    assert len(raw) == proto.STATE_HEADER.size + 8 * (26 + 25 + 19 + 3 + len(proto.DIAG_NAMES))
    back = proto.decode_state(raw)
    assert (back.seq, back.mode, back.flags) == (7, "stopping", proto.FLAG_LEASED)
    for name in ("q", "v", "tau_nm", "com_world_m", "diag"):
        np.testing.assert_array_equal(getattr(back, name), getattr(frame, name))


def test_state_frame_rejects_wrong_version_and_truncation():
    frame = proto.StateFrame(
        1, 0.0, 0.0, "idle", 0, np.zeros(3), np.zeros(3), np.zeros(1), np.zeros(3)
    )
    raw = bytearray(proto.encode_state(frame))
    with pytest.raises(proto.ProtocolError):
        proto.decode_state(bytes(raw[:-8]))
    raw[4] = 99  # version field
    with pytest.raises(proto.ProtocolError):
        proto.decode_state(bytes(raw))


def test_status_rejects_non_finite_and_checks_version():
    assert proto.decode_status(proto.encode_status({"mode": "idle"}))["mode"] == "idle"
    with pytest.raises(ValueError):
        proto.encode_status({"x": float("nan")})
    with pytest.raises(proto.ProtocolError):
        proto.decode_status(b'{"version": 0}')


def test_server_commands_map_to_wire_kinds():
    assert proto.wire_from_server_command(sc.SetDrive(v=0.2)) == ("drive", {"v": 0.2, "omega": 0})
    assert proto.wire_from_server_command(sc.Reset())[0] == "reset"
    with pytest.raises(proto.ProtocolError):
        proto.wire_from_server_command(sc.Pause())
