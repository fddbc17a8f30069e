"""Pure observers of a MuJoCo scene, shared by the live loop (server.loop) and `wheelie run`.

No threads, no state beyond what a caller keeps: functions of (model, data) and one small latch.

Cup on tray (the cup-tray scenario, paper Sec. IV): the cup counts as off the tray once it has
tipped more than `CUP_TIP_RAD` from the tray normal, left the tray's footprint (the largest box
half-extent of the tray body) or dropped `CUP_DROP_M` below the tray surface. Once off, it stays
off until a reset (`CupWatch.reset`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

TRAY_SITE = "tray_center"
CUP_SITE = "cup_bottom"
CUP_TIP_RAD = 0.5
CUP_DROP_M = 0.02
DEFAULT_TRAY_HALF_M = (0.2, 0.15)


def site_id(model: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name) if name else -1


def cup_in_tray_m(data: mujoco.MjData, tray_site: int, cup_site: int) -> np.ndarray:
    """The cup's bottom site in the tray-centre site's frame [m]."""
    r_tray = data.site_xmat[tray_site].reshape(3, 3)
    return r_tray.T @ (data.site_xpos[cup_site] - data.site_xpos[tray_site])


def tray_half_extent_m(model: mujoco.MjModel, tray_site: int) -> np.ndarray:
    """(x, y) half-extent of the tray: the largest box geom of the tray site's body."""
    body = model.site_bodyid[tray_site]
    halves = [
        model.geom_size[g][:2]
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    ]
    return np.max(halves, axis=0) if halves else np.array(DEFAULT_TRAY_HALF_M)


def cup_off_tray(
    data: mujoco.MjData, tray_site: int, cup_site: int, tray_half_m: np.ndarray
) -> bool:
    """Tipped, outside the tray footprint, or dropped below it (module docstring)."""
    rel = cup_in_tray_m(data, tray_site, cup_site)
    cup_z = data.site_xmat[cup_site].reshape(3, 3)[:, 2]
    tray_z = data.site_xmat[tray_site].reshape(3, 3)[:, 2]
    tipped = float(cup_z @ tray_z) < math.cos(CUP_TIP_RAD)
    off_edge = bool(np.any(np.abs(rel[:2]) > tray_half_m)) or float(rel[2]) < -CUP_DROP_M
    return tipped or off_edge


class CupWatch:
    """Latched cup-on-tray state of one model; `on_tray` is None when the scene has no cup."""

    def __init__(self, model: mujoco.MjModel):
        self.tray_site = site_id(model, TRAY_SITE)
        self.cup_site = site_id(model, CUP_SITE)
        self.active = self.tray_site >= 0 and self.cup_site >= 0
        self.tray_half_m = tray_half_extent_m(model, self.tray_site) if self.active else None
        self._off = False

    @property
    def on_tray(self) -> bool | None:
        return (not self._off) if self.active else None

    def reset(self) -> None:
        self._off = False

    def observe(self, data: mujoco.MjData) -> bool | None:
        half = self.tray_half_m  # (None unless active)
        if half is not None and not self._off:
            self._off = cup_off_tray(data, self.tray_site, self.cup_site, half)
        return self.on_tray


__all__ = ["CupWatch", "cup_in_tray_m", "cup_off_tray", "tray_half_extent_m"]
