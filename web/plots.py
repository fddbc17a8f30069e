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
    min_span: float = 1e-3  # the y axis spans at least this (a flat line gets readable ticks)
    fmt: str = ".3g"  # the legend's current values


PLOTS: tuple[PlotSpec, ...] = (
    PlotSpec(
        "theta",
        "body pitch θ vs reference θ_ref [rad]",
        (("theta", "θ", "#1f77b4"), ("theta_ref", "θ_ref", "#ff7f0e")),
        min_span=0.02,
    ),
    PlotSpec(
        "x",
        "world x: robot vs DDP plan [m]",
        (("x", "robot", "#1f77b4"), ("x_plan", "plan", "#2ca02c")),
        min_span=0.1,
    ),
    PlotSpec("xdot", "forward speed ẋ [m/s]", (("xdot", "ẋ", "#9467bd"),), min_span=0.1),
    PlotSpec(
        "tau",
        "|τ| / τ_lim [%]",
        (
            ("tau_wheel_pct", "wheels max", "#d62728"),
            ("tau_body_pct", "body max", "#8c564b"),
            ("limit_pct", "limit", "#7f7f7f"),
        ),
        min_span=10.0,
        fmt=".0f",
    ),
    PlotSpec(
        "solve",
        "solve time [ms]",
        (("qp_ms", "QP", "#17becf"), ("mpc_ms", "MPC", "#e377c2")),
        min_span=0.5,
        fmt=".2f",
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


def nice_step(span: float) -> float:
    """The 1-2-5 step that cuts `span` into 4 to 10 ticks."""
    raw = max(span, 1e-12) / 10.0
    decade = 10.0 ** math.floor(math.log10(raw))
    return next(m * decade for m in (1.0, 2.0, 5.0, 10.0) if m * decade >= raw)


def y_range(ys: tuple[np.ndarray, ...], min_span: float) -> tuple[float, float]:
    """A y axis for these series: the data with 10 % margins, at least `min_span` wide, its
    ends on tick steps, so it changes only when the data leaves it. uPlot's own autoscale
    runs once, on the first (empty) window: the ẋ axis stayed a few mm/s wide and every tick
    read 0.004."""
    finite = [y[np.isfinite(y)] for y in ys]
    values = np.concatenate(finite) if finite else np.zeros(0)
    lo, hi = (float(values.min()), float(values.max())) if values.size else (0.0, 0.0)
    mid, half = (lo + hi) / 2.0, max(hi - lo, min_span) * 0.55
    step = nice_step(2.0 * half)
    return math.floor((mid - half) / step) * step, math.ceil((mid + half) / step) * step


def series_config(spec: PlotSpec) -> tuple[dict, ...]:
    """uPlot series: time, then each channel (the legend shows values under the cursor)."""
    return ({"label": "t [s]"},) + tuple(
        {"label": label, "stroke": colour, "width": 1.5} for _, label, colour in spec.series
    )


def readout_markdown(data: dict[str, tuple[np.ndarray, ...]]) -> str:
    """The plots' current values, one line per chart: a readout that needs no hovering. Kept
    out of the charts' own labels: a changed label is a new chart in the browser (its x range
    then stuck at an old window)."""
    lines = []
    for spec in PLOTS:
        values = data.get(spec.key)
        if values is None:
            continue
        parts = [
            f"{label} **{format(float(y[-1]), spec.fmt)}**" if len(y) else f"{label} –"
            for (_, label, _), y in zip(spec.series, values[1:], strict=True)
        ]
        lines.append(f"{spec.title}: " + " · ".join(parts))
    return "  \n".join(lines)


def uplot_kwargs(spec: PlotSpec, data_fn: Callable[[PlotSpec], tuple]) -> dict:
    """Arguments of `gui.add_uplot` for one chart."""
    data = data_fn(spec)
    return {
        "data": data,
        "series": series_config(spec),
        "title": spec.title,
        "scales": scales_config(data, spec),
        "legend": {"show": True, "live": False},  # labels; the values are in the readout
        "aspect": 2.0,
    }


def scales_config(data: tuple[np.ndarray, ...], spec: PlotSpec) -> dict:
    lo, hi = y_range(tuple(data[1:]), spec.min_span)
    # x: [None, None] is viser's "the data's own extent" (the 10 s window). With auto, viser
    # keeps the x range relative to the first window, the two-point placeholder: the axis
    # then ran to ~8 s with 3 s of data.
    return {"x": {"time": False, "range": [None, None]}, "y": {"auto": False, "range": [lo, hi]}}
