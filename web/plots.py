"""Live plots: rolling 10 s windows of snapshot diagnostics, drawn with uPlot (`gui.add_uplot`).

`PlotHistory` keeps the samples (one per distinct snapshot time); `PLOTS` says which series each
chart shows. Values that are missing or not finite are carried forward from the last good one:
uPlot's autoscaling breaks on NaN.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

WINDOW_S = 10.0


@dataclass(frozen=True)
class PlotSpec:
    key: str
    title: str
    series: tuple[tuple[str, str, str], ...]  # (channel, label, colour)


PLOTS: tuple[PlotSpec, ...] = (
    PlotSpec(
        "theta", "θ vs θ_ref [rad]", (("theta", "θ", "#1f77b4"), ("theta_ref", "θ_ref", "#ff7f0e"))
    ),
    PlotSpec("x", "x vs plan [m]", (("x", "x", "#1f77b4"), ("x_plan", "plan", "#2ca02c"))),
    PlotSpec("xdot", "ẋ [m/s]", (("xdot", "ẋ", "#9467bd"),)),
    PlotSpec(
        "tau",
        "|τ| / τ_lim [%]",
        (
            ("tau_wheel_pct", "wheels max", "#d62728"),
            ("tau_body_pct", "body max", "#8c564b"),
            ("limit_pct", "limit", "#7f7f7f"),
        ),
    ),
    PlotSpec(
        "solve", "solve time [ms]", (("qp_ms", "QP", "#17becf"), ("mpc_ms", "MPC", "#e377c2"))
    ),
)
CHANNELS = tuple(ch for spec in PLOTS for ch, _, _ in spec.series)


def _scalar(value) -> float | None:
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def torque_channels(tau, limits_nm: np.ndarray, wheel_idx: list[int]) -> dict[str, float | None]:
    """Largest |τ|/τ_lim [%] over the wheels and over the body joints."""
    try:
        tau_arr = np.abs(np.asarray(tau, dtype=float))
    except (TypeError, ValueError):
        return {}
    if tau_arr.shape != limits_nm.shape or not np.isfinite(tau_arr).all():
        return {}
    pct = 100.0 * tau_arr / np.maximum(limits_nm, 1e-9)
    body = [i for i in range(len(pct)) if i not in wheel_idx]
    return {
        "tau_wheel_pct": float(pct[wheel_idx].max()) if wheel_idx else None,
        "tau_body_pct": float(pct[body].max()) if body else None,
    }


def sample_from_diagnostics(
    diag: dict, limits_nm: np.ndarray, wheel_idx: list[int]
) -> dict[str, float | None]:
    mpc_ms = _scalar(diag.get("mpc_solve_ms"))
    qp_us = _scalar(diag.get("qp_solve_us"))
    sample = {
        "theta": _scalar(diag.get("theta")),
        "theta_ref": _scalar(diag.get("theta_ref")),
        "x": _scalar(diag.get("x")),
        "x_plan": _scalar(diag.get("x_plan")),
        "xdot": _scalar(diag.get("xdot")),
        "limit_pct": 100.0,
        "qp_ms": None if qp_us is None else qp_us / 1000.0,
        "mpc_ms": mpc_ms,
    }
    sample.update(torque_channels(diag.get("tau"), limits_nm, wheel_idx))
    return sample


class PlotHistory:
    """Thread-safe rolling window of samples keyed by sim time."""

    def __init__(self, window_s: float = WINDOW_S, max_samples: int = 1200):
        self.window_s = window_s
        self._t: deque[float] = deque(maxlen=max_samples)
        self._values: dict[str, deque[float]] = {ch: deque(maxlen=max_samples) for ch in CHANNELS}
        self._last: dict[str, float] = dict.fromkeys(CHANNELS, 0.0)
        self._lock = threading.Lock()

    def append(self, t_s: float, sample: dict[str, float | None]) -> None:
        with self._lock:
            if self._t and t_s < self._t[-1]:
                self._clear()  # time went back: a reset
            if self._t and t_s == self._t[-1]:
                return  # paused: the same snapshot again
            self._t.append(t_s)
            for ch in CHANNELS:
                value = sample.get(ch)
                if value is not None:
                    self._last[ch] = value
                self._values[ch].append(self._last[ch])
            while self._t and self._t[0] < t_s - self.window_s:
                self._t.popleft()
                for d in self._values.values():
                    d.popleft()

    def clear(self) -> None:
        with self._lock:
            self._clear()

    def _clear(self) -> None:
        self._t.clear()
        for d in self._values.values():
            d.clear()

    def __len__(self) -> int:
        return len(self._t)

    def data(self, spec: PlotSpec) -> tuple[np.ndarray, ...]:
        """(t, series...) for uPlot; at least two points so that uPlot draws axes."""
        with self._lock:
            t = np.array(self._t, dtype=np.float64)
            ys = [np.array(self._values[ch], dtype=np.float64) for ch, _, _ in spec.series]
        if len(t) < 2:
            t = np.array([0.0, 1e-3])
            ys = [np.zeros(2) for _ in ys]
        return (t, *ys)


def uplot_kwargs(spec: PlotSpec, data_fn: Callable[[PlotSpec], tuple]) -> dict:
    """Arguments of `gui.add_uplot` for one chart."""
    series = ({"label": "t [s]"},) + tuple(
        {"label": label, "stroke": colour, "width": 1.5} for _, label, colour in spec.series
    )
    return {
        "data": data_fn(spec),
        "series": series,
        "title": spec.title,
        "scales": {"x": {"time": False, "auto": True}, "y": {"auto": True}},
        "legend": {"show": True},
        "aspect": 2.0,
    }
