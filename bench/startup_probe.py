"""Child process of the startup figure: import, load Krang cup-tray, plan, one control tick.

    python -m bench.startup_probe   # prints the wall-clock time (time.time()) after the tick

The parent takes the time just before starting the interpreter, so the figure covers Python
start, imports (numba's cache load or JIT compile), model loading, the DDP plan and one tick.
"""

from __future__ import annotations

import time


def main() -> None:
    from server.runner import prepare_scenario

    rig = prepare_scenario("krang", "cup-tray")
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    ctrl.reset(backend.read(), targets)
    out = ctrl.step(backend.read(), targets)
    backend.write(out.tau)
    print(f"{time.time():.6f}", flush=True)


if __name__ == "__main__":
    main()
