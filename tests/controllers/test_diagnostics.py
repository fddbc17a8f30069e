"""The hierarchical controller's diagnostics are built when read (`LazyDiagnostics`): a read
one tick late must see the tick that made them, not the buffers the next tick overwrote."""

from __future__ import annotations

import copy
import pickle
import threading
from dataclasses import replace

from controllers.interface import LazyDiagnostics
from server.loop import jsonable
from server.runner import prepare_scenario

TIMINGS = ("qp_solve_us", "mpc_solve_ms")  # wall-clock figures: they differ between two runs


def _run(read_late: bool, ticks: int = 40) -> list[dict]:
    rig = prepare_scenario("krang", "cup-tray")
    backend, ctrl, targets = rig.backend, rig.controller, rig.targets
    ctrl.reset(backend.read(), targets)
    seen, pending = [], None
    for tick in range(ticks):
        ctrl.task_params["posture"] = replace(
            ctrl.task_params["posture"], enabled=tick % 7 != 3
        )  # inactive tasks drop out
        out = ctrl.step(backend.read(), targets)
        assert isinstance(out.diagnostics, LazyDiagnostics)
        if read_late:
            if pending is not None:
                seen.append(jsonable(pending))
            pending = out.diagnostics
        else:
            seen.append(jsonable(out.diagnostics))
        backend.write(out.tau)
        backend.step()
    return [{k: v for k, v in d.items() if k not in TIMINGS} for d in seen[: ticks - 1]]


def test_a_late_read_sees_its_own_tick():
    now, late = _run(read_late=False), _run(read_late=True)
    assert len(now) == len(late) == 39
    assert any("posture" not in d["task_residuals"] for d in now)
    assert any(d["mpc_iter"] is not None for d in now)
    assert now == late


def test_copies_and_pickles_are_plain_dicts():
    diag = LazyDiagnostics(lambda x: {"x": x, "nested": {"y": 2.0}}, 1.0)
    for other in (copy.deepcopy(diag), copy.copy(diag), pickle.loads(pickle.dumps(diag))):
        assert type(other) is dict and other == {"x": 1.0, "nested": {"y": 2.0}}
    assert dict(diag) == {**diag} and "x" in diag and diag.get("z") is None


def test_readers_in_threads_all_see_the_same_dict():
    calls = []
    diags = [LazyDiagnostics(lambda i: calls.append(i) or {"i": i}, i) for i in range(200)]
    seen: list[list[dict]] = [[] for _ in range(4)]

    def read(k):
        seen[k] = [dict(d) for d in diags]

    threads = [threading.Thread(target=read, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(s == [{"i": i} for i in range(200)] for s in seen)
    assert set(calls) == set(range(200))
