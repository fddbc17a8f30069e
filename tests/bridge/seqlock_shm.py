"""Attach a shared-memory segment without handing it to this process's resource tracker."""

from __future__ import annotations

from multiprocessing import resource_tracker, shared_memory


def attach(name: str) -> shared_memory.SharedMemory:
    shm = shared_memory.SharedMemory(name=name)
    resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001 (Python < 3.13)
    return shm
