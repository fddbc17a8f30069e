"""A seqlock writer as its own process (tests/bridge/test_bridge_io.py reads it concurrently).

    python -m tests.bridge.seqlock_writer SHM_NAME PAYLOAD_BYTES SECONDS

Frame k is float64 k in every slot, so a torn copy (two frames mixed) is visible as unequal
values. Prints "writing" once attached, "wrote N" at the end.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from server.bridge_io import Seqlock
from tests.bridge.seqlock_shm import attach


def main() -> int:
    name, payload_bytes, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    shm = attach(name)
    lock = Seqlock(shm.buf, payload_bytes)
    staged = np.zeros(payload_bytes // 8)
    print("writing", flush=True)
    k, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        k += 1
        staged[:] = k
        lock.write(staged.view(np.uint8))
    print(f"wrote {k}", flush=True)
    del lock
    shm.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
