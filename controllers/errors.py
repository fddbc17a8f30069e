"""The exception tree of `controllers`: every failure is a `ControllerError` carrying its evidence.

Callers that must never raise (the 1 kHz `Controller.step`) catch `ControllerError` and turn it
into a fallback plus a diagnostic; `evidence` is a plain dict so it can go into that diagnostic.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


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


def all_finite(x: np.ndarray) -> bool:
    """np.isfinite(x).all() with a one-call fast path: a finite sum has finite terms, and the
    full test runs only when the sum is not finite (which also catches finite terms whose sum
    overflows)."""
    return math.isfinite(float(x.sum())) or bool(np.isfinite(x).all())
