"""The secure Zenoh profile on loopback with generated certificates: a router with mTLS,
user/password and an ACL; the bridge, an operator and an observer as its clients."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import bridge_harness as h
import pytest
import zenoh

from server import protocol as proto

pytestmark = pytest.mark.e2e

ROBOT_ID = "wip-secure"
CONFIG_DIR = h.CONFIG_DIR
secure_config = h.secure_config


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    work = tmp_path_factory.mktemp("secure")
    subprocess.run(
        ["bash", str(h.REPO / "tools" / "gen_test_certs.sh"), str(work / "certs")],
        check=True,
        capture_output=True,
    )
    port = h.free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(h.REPO)}

    def spawn(*args: str) -> subprocess.Popen:  # cwd holds certs/: the profiles' paths resolve
        return subprocess.Popen(
            [sys.executable, "-m", *args],
            cwd=work,
            env=env,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )

    router = spawn(
        "server.cli",
        "bridge",
        "--router",
        "--zenoh-config",
        str(CONFIG_DIR / "secure-router.json5"),
        "--listen",
        endpoint,
    )
    h.wait_line(router, "--router: zenoh")
    bridge = spawn(
        "server.cli",
        "bridge",
        "--robot",
        "wip7",
        "--robot-id",
        ROBOT_ID,
        "--controller",
        h.DEV_CONTROLLER,
        "--fall-pitch-rad",
        "100",
        "--zenoh-config",
        str(CONFIG_DIR / "secure-bridge.json5"),
        "--connect",
        endpoint,
    )
    h.wait_line(bridge, "wheelie bridge:")
    observer = h.Watcher(ROBOT_ID, config=secure_config("observer", work / "certs", endpoint))
    observer.wait(lambda s: s["mode"] == "idle")
    yield {"work": work, "endpoint": endpoint, "spawn": spawn, "observer": observer}
    observer.close()
    h.stop(bridge)
    h.stop(router)


def test_unauthenticated_sessions_cannot_connect(secure):
    certs, endpoint = secure["work"] / "certs", secure["endpoint"]
    # plain TCP to a TLS-only router
    plain = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint.replace("tls/", "tcp/")]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    # TLS that trusts the CA but shows no client certificate
    no_cert = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}},
                "transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.pem")}}},
            }
        )
    )
    # a valid certificate with the wrong password
    bad_password = secure_config("operator", certs, endpoint)
    bad_password.insert_json5("transport/auth/usrpwd/password", json.dumps("guess"))
    for config in (plain, no_cert, bad_password):
        config.insert_json5("connect/timeout_ms", "1500")
        with pytest.raises(zenoh.ZError):
            zenoh.open(config).close()


def test_only_the_operator_identity_can_command(secure):
    observer, keys = secure["observer"], proto.Keys(ROBOT_ID)
    before = observer.wait(lambda s: True)
    # the observer reads telemetry (status arrived) but its commands are not delivered
    token = observer.session.liveliness().declare_token(keys.alive_operator("observer"))
    time.sleep(0.3)
    for seq in range(1, 6):
        observer.put("arm", proto.encode_command("arm", "observer", seq, time.time()))
        time.sleep(0.02)
    observer.put("drive", b"not even json")
    time.sleep(0.5)
    after = observer.status
    assert after["mode"] == "idle" and after["operator"] is None
    assert after["accepted"] == before["accepted"]
    assert after["rejected_total"] == before["rejected_total"]  # never reached the bridge
    token.undeclare()
    # the operator identity (its own profile, its own process) arms and drives
    op = secure["spawn"](
        "tests.bridge.operator_proc",
        "--robot-id",
        ROBOT_ID,
        "--name",
        "operator",
        "--zenoh-config",
        str(CONFIG_DIR / "secure-operator.json5"),
        "--connect",
        secure["endpoint"],
        "--v",
        "0.0",
    )
    try:
        h.wait_line(op, "armed")
        status = observer.wait(lambda s: s["mode"] == "armed")
        assert status["operator"] == "operator"
    finally:
        op.kill()
        op.wait()
