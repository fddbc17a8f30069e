"""The exception tree of `controllers`: every failure is a `ControllerError` carrying its evidence.

Callers that must never raise (the 1 kHz `Controller.step`) catch `ControllerError` and turn it
into a fallback plus a diagnostic; `evidence` is a plain dict so it can go into that diagnostic.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit


class ControllerError(Exception):
    """Base of all controller failures. `evidence` holds the values that show what went wrong."""

    def __init__(self, message: str, **evidence: Any) -> None:
        self.evidence: dict[str, Any] = evidence
        detail = ", ".join(f"{k}={v!r}" for k, v in evidence.items())
        super().__init__(f"{message} ({detail})" if detail else message)


class InvalidParameterError(ControllerError, ValueError):
    """A parameter is out of its physical range (negative mass, zero wheel radius, ...)."""


class NonFiniteError(ControllerError, FloatingPointError):
    """A NaN or infinity reached an input, a parameter or a rollout of the model."""


class DivergenceError(ControllerError):
    """A rollout left the model's valid region (e.g. the pendulum fell past its bound)."""


class ModelError(ControllerError):
    """A robot description does not fit the controllers' assumptions (missing actuator, ...)."""


class StageRunnerError(ControllerError):
    """A `ddp.StageRunner` could not run a solve it was given (its worker stopped or hung)."""


def all_finite(x: np.ndarray) -> bool:
    """np.isfinite(x).all(). A contiguous float64 array (every per-tick caller's: the measured
    state, the torques) goes through one compiled loop (~0.2 µs; numpy's sum or isfinite cost
    ~0.8 µs from Python); anything else through numpy."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous:
        return all_finite_flat(x if x.ndim == 1 else x.reshape(-1))
    return bool(np.isfinite(x).all())


@njit(cache=True)
def all_finite_flat(x: np.ndarray) -> bool:
    for i in range(x.shape[0]):  # noqa: SIM110 (a loop: numba compiles no generators)
        if not math.isfinite(x[i]):
            return False
    return True
