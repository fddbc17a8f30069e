"""The thread the server's loops run MPC re-solves on (HierarchicalController.attach_mpc_executor).

One worker for the process: a solve is started at tick k and awaited at tick k+1, so a second
controller (the compare ghost) only queues behind the first. Controllers stay pure: they get an
executor, the server owns the thread.
"""

from __future__ import annotations

import sys
import threading
from concurrent.futures import ThreadPoolExecutor

_lock = threading.Lock()
_executor: ThreadPoolExecutor | None = None

MODES = ("thread", "inline")
# A thread that wants the GIL waits this long before the holder is asked to drop it. The
# default 5 ms would let a busy 1 kHz loop hold the worker off for several ticks at every GIL
# hand-over of a solve (numba dispatch, result copies); 100 µs keeps a solve within ~1 tick.
SWITCH_INTERVAL_S = 1e-4


def shared_executor() -> ThreadPoolExecutor:
    global _executor
    with _lock:
        if _executor is None:
            sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
            _executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wheelie-mpc")
        return _executor


def configure(controller, mode: str = "thread"):
    """Run the controller's MPC on the shared worker ("thread") or inline; returns it.
    Controllers without an MPC (the decoupled baseline) are returned unchanged."""
    if mode not in MODES:
        raise ValueError(f"unknown MPC mode {mode!r}; known: {', '.join(MODES)}")
    attach = getattr(controller, "attach_mpc_executor", None)
    if attach is not None:
        attach(shared_executor() if mode == "thread" else None)
    return controller
