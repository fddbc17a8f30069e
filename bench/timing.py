"""Timing wrappers for the benchmarks: calls of chosen functions or methods, timed in place."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def timed_calls(targets: list[tuple[object, str]]) -> Iterator[dict[str, list[float]]]:
    """Within the block, each `owner.name` (a module's function or a class's method, as the
    callers look it up) records the seconds of every call: yields {name: [s, ...]}. The
    originals are back on exit, also after an error."""
    calls: dict[str, list[float]] = {name: [] for _, name in targets}
    if len(calls) != len(targets):  # one list per name: two owners' `compute` would merge
        raise ValueError(f"targets share a name: {[name for _, name in targets]}")
    originals = [(owner, name, getattr(owner, name)) for owner, name in targets]
    for owner, name, fn in originals:
        setattr(owner, name, _timed(fn, calls[name]))
    try:
        yield calls
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)


def _timed(fn, store: list[float]):
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            store.append(time.perf_counter() - t0)

    return wrapper
