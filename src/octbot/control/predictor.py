"""Smith-style prediction of the scanner's position, for mode `predictive` (our own).

The robot acts on a setpoint only ≈50 ms after it was sent (EGM transport, then the controller's
interpolation over one cycle and its 20 Hz position filter), so where the scanner will be over the
next ≈50 ms is already decided by the commands in flight. This module keeps a model of that chain,
driven by the commands that actually left (after the safety supervisor), and predicts the scanner
at a time t as

    measured(t_fb) + model(t) − model(t_fb),

the robot's latest feedback plus the model's motion since: the Smith predictor's correction, so
that a model that is off (a slower servo, a robot that held still) errs only by its motion over
the short span from the feedback to t, not by its whole output.

The model's figures are the controller's own (control.predictive_robot_*: what a calibration
measures on the rig), never the simulator's.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from octbot.config import ramp_lag_onset_s
from octbot.state import Vec


class ScannerPredictor:
    SUBSTEP_S = 0.001  # the servo model's integration step (its τ is 8 ms)

    def __init__(self, lag_s: float, tau_s: float, cycle_s: float) -> None:
        self.tau_s = tau_s
        self.cycle_s = cycle_s
        # the 5 % lag less the share of the interpolation and the servo: the pure transport
        self.dead_s = max(lag_s - ramp_lag_onset_s(cycle_s, tau_s), 0.0)
        # knots of the model's reference: command i reached at its time + dead time + one cycle
        self._knots: deque[tuple[float, Vec]] = deque(maxlen=256)
        self._t: float | None = None  # the model's own state: servo output y at time _t
        self._y = np.zeros(3)
        self._fb: tuple[float, Vec] | None = None
        self._fb_model: Vec | None = None

    @property
    def started(self) -> bool:
        return self._t is not None

    def stop(self) -> None:
        """Out of use (another mode): forget everything; `reset` starts it again."""
        self._knots.clear()
        self._t = None
        self._fb = None
        self._fb_model = None

    def reset(self, t_s: float, position_mm: Vec) -> None:
        self._knots.clear()
        self._knots.append((t_s, np.array(position_mm, dtype=float)))
        self._t = t_s
        self._y = np.array(position_mm, dtype=float)
        self._fb = None
        self._fb_model = None

    def sent(self, t_s: float, command_mm: Vec) -> None:
        """A robot command left at `t_s`."""
        if self._t is None:
            return
        t_k = t_s + self.dead_s + self.cycle_s
        if self._knots and t_k <= self._knots[-1][0]:
            self._knots.pop()  # two in one cycle: the robot takes the later (one per EGM cycle)
        self._knots.append((t_k, np.array(command_mm, dtype=float)))

    def _reference(self, t_s: float) -> Vec:
        k = self._knots
        if t_s <= k[0][0]:
            return k[0][1]
        if t_s >= k[-1][0]:
            return k[-1][1]
        for i in range(len(k) - 1, 0, -1):
            t0, p0 = k[i - 1]
            t1, p1 = k[i]
            if t0 <= t_s <= t1:
                return p0 + (p1 - p0) * ((t_s - t0) / (t1 - t0))
        return k[-1][1]  # pragma: no cover

    def _integrate(self, t0: float, y: Vec, t1: float) -> Vec:
        """The servo's output at t1 from y at t0: exact for a reference linear over each substep."""
        tau = self.tau_s
        t = t0
        while t < t1 - 1e-12:
            h = min(self.SUBSTEP_S, t1 - t)
            u0, u1 = self._reference(t), self._reference(t + h)
            if tau <= 0:
                y = u1
            else:
                s = (u1 - u0) / h
                y = u1 - s * tau + (y - u0 + s * tau) * math.exp(-h / tau)
            t += h
        return y

    def feedback(self, t_s: float, position_mm: Vec) -> None:
        """The robot's measured position at `t_s` (its sampling time). The model is advanced to
        it, and what lies before it is forgotten."""
        if self._t is None or (self._fb is not None and t_s <= self._fb[0]):
            return
        if t_s > self._t:
            self._y = self._integrate(self._t, self._y, t_s)
            self._t = t_s
        self._fb = (t_s, np.array(position_mm, dtype=float))
        self._fb_model = self._y.copy()
        while len(self._knots) > 2 and self._knots[1][0] < t_s - self.cycle_s:
            self._knots.popleft()

    def predict(self, t_s: float) -> Vec | None:
        """The scanner at `t_s` (robot frame), or None before any feedback."""
        if self._fb is None or self._t is None or self._fb_model is None:
            return None
        measured = self._fb[1]
        y = self._integrate(self._t, self._y, t_s) if t_s > self._t else self._y
        return measured + (y - self._fb_model)
