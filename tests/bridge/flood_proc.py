"""A hostile peer as its own process: floods `cmd/<name>/<kind>` at a rate with padded payloads.

    python -m tests.bridge.flood_proc --connect tcp/127.0.0.1:PORT --robot-id ID --name bob
        [--rate-hz 5000] [--bytes 16384] [--kind drive] [--token] [--zenoh-config FILE]

Prints "flooding" once started and, on SIGTERM, "sent N" (the puts that returned).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import zenoh

from server import protocol as proto
from server.bridge import zenoh_config


def payload(name: str, n_bytes: int) -> bytes:
    """A drive command from `name` padded to `n_bytes` with an unknown field: invalid, and
    as large as the bridge accepts before its size check."""
    head = {"operator": name, "seq": 1, "t": time.time(), "v": 1.0, "omega": 0.0, "pad": ""}
    room = n_bytes - len(json.dumps(head))
    return json.dumps({**head, "pad": "x" * max(0, room)}).encode()


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", action="append", default=None)
    parser.add_argument("--robot-id", required=True)
    parser.add_argument("--name", default="bob")
    parser.add_argument("--rate-hz", type=float, default=5000.0)
    parser.add_argument("--bytes", type=int, default=16384)
    parser.add_argument("--kind", default="drive")
    parser.add_argument("--token", action="store_true", help="declare its liveliness token")
    parser.add_argument("--zenoh-config", default=None)
    args = parser.parse_args()
    config = zenoh_config(
        args.zenoh_config,
        mode="client",
        listen=[] if args.zenoh_config is None else None,
        connect=args.connect,
    )
    session = zenoh.open(config)
    keys = proto.Keys(args.robot_id)
    token = (
        session.liveliness().declare_token(keys.alive_operator(args.name)) if args.token else None
    )
    publisher = session.declare_publisher(
        keys.cmd(args.kind, args.name), congestion_control=zenoh.CongestionControl.DROP
    )
    body = payload(args.name, args.bytes)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    print("flooding", flush=True)
    sent, batch = 0, max(1, int(args.rate_hz / 200))  # 200 bursts a second: sleep granularity
    next_t = time.monotonic()
    while not done.is_set():
        for _ in range(batch):
            publisher.put(body)
        sent += batch
        next_t += batch / args.rate_hz
        time.sleep(max(0.0, next_t - time.monotonic()))
    print(f"sent {sent}", flush=True)
    del token
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
