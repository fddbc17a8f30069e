"""A teleop operator as its own process (tests SIGKILL it mid-drive).

    python -m tests.bridge.operator_proc --connect tcp/127.0.0.1:PORT --robot-id ID --name op
        [--hz 50] [--v 0.3] [--zenoh-config FILE] [--no-arm]

Declares its liveliness token, arms, then sends cmd/drive at --hz forever; prints "armed"
once the bridge's status shows it as the armed leaseholder.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import zenoh

from server import protocol as proto
from server.bridge import zenoh_config


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", action="append", default=None)
    parser.add_argument("--robot-id", required=True)
    parser.add_argument("--name", default="op")
    parser.add_argument("--hz", type=float, default=50.0)
    parser.add_argument("--v", type=float, default=0.3)
    parser.add_argument("--zenoh-config", default=None)
    parser.add_argument("--no-arm", action="store_true")
    args = parser.parse_args()
    config = zenoh_config(
        args.zenoh_config,
        mode="client",
        listen=[] if args.zenoh_config is None else None,
        connect=args.connect,
    )
    session = zenoh.open(config)
    keys = proto.Keys(args.robot_id)
    armed = threading.Event()

    def on_status(sample: zenoh.Sample) -> None:
        status = proto.decode_status(sample.payload.to_bytes())
        if status["mode"] == "armed" and status["operator"] == args.name:
            armed.set()

    _sub = session.declare_subscriber(keys.status, on_status)
    _token = session.liveliness().declare_token(keys.alive_operator(args.name))
    seq = 0

    def send(kind: str, **body) -> None:
        nonlocal seq
        seq += 1
        session.put(
            keys.cmd(kind, args.name),
            proto.encode_command(kind, args.name, seq, time.time(), **body),
        )

    time.sleep(0.2)  # let the bridge see the token before arming
    announced = False
    period = 1.0 / args.hz
    next_t = time.monotonic()
    while True:
        if not args.no_arm and not armed.is_set():
            send("arm")
        else:
            send("drive", v=args.v, omega=0.0)
        if armed.is_set() and not announced:
            print("armed", flush=True)
            announced = True
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))


if __name__ == "__main__":
    sys.exit(main())
