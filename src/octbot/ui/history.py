"""Rolling histories for the console's plots: tracking error (from every control cycle) and the
scanner's position (from the robot feedback, once per console tick). Fixed-size numpy rings, filled
and read in the console's worker thread only."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from octbot.state import ControlStatus, Vec

Arr = NDArray[np.float64]


class Ring:
    """The last `size` rows of `width` floats, with a time column."""

    def __init__(self, size: int, width: int) -> None:
        self.t = np.full(size, np.nan)
        self.v = np.full((size, width), np.nan)
        self.n = 0

    def add(self, t_s: float, row: tuple[float, ...] | Vec) -> None:
        i = self.n % len(self.t)
        self.t[i] = t_s
        self.v[i] = row
        self.n += 1

    def ordered(self) -> tuple[Arr, Arr]:
        size = len(self.t)
        if self.n <= size:
            return self.t[: self.n], self.v[: self.n]
        i = self.n % size
        return np.concatenate((self.t[i:], self.t[:i])), np.concatenate((self.v[i:], self.v[:i]))

    def window(self, now_s: float, window_s: float, max_points: int) -> tuple[Arr, Arr]:
        """Rows of the last `window_s`, times relative to `now_s`, decimated to ≤ `max_points`."""
        t, v = self.ordered()
        keep = t >= now_s - window_s
        # uPlot cannot scale an axis over NaN: rows without a value are left out (a gap is drawn
        # as a straight line across it)
        keep &= np.all(np.isfinite(v), axis=1)
        t, v = t[keep], v[keep]
        if len(t) > max_points:
            step = math.ceil(len(t) / max_points)
            t, v = t[::step], v[::step]
        return t - now_s, v


class PlotHistory:
    WINDOW_S = 10.0

    def __init__(self, control_hz: float = 250.0, tick_hz: float = 30.0) -> None:
        # a little more than the window, so the plot's left edge is always filled
        self.error = Ring(int(control_hz * (self.WINDOW_S + 2)), 2)  # lateral, axial (mm)
        self.position = Ring(int(tick_hz * (self.WINDOW_S + 2)), 3)  # robot x, y, z (mm)

    def add_control(self, samples: list[ControlStatus]) -> None:
        for s in samples:
            e = s.error_mm
            if e is None:
                self.error.add(s.t_s, (math.nan, math.nan))
            else:
                self.error.add(s.t_s, (math.hypot(e[1], e[2]), e[0]))

    def add_position(self, t_s: float, position_mm: Vec) -> None:
        self.position.add(t_s, position_mm)
