"""The noise each tracker actually shows, learned from the Kalman filter's innovations (mode
predictive, issue 14's robustness target: "twice the camera noise ... degrade gracefully").

The estimator (control/estimator.py) weighs each measurement by its configured variance (the
trackers' Table I figures) and calls an innovation beyond `maneuver_gate_sigma` σ of the innovation
variance a manoeuvre. On a rig whose cameras are noisier than those figures (another camera, poor
lighting, a patient's eyelashes) the gate's 4σ is really 4σ/k for k× the noise: at 2× it trips on
≈5 % of the frames of each axis instead of 6e-5, and every trip raises that axis' process noise
for `maneuver_hold_s`, so the estimate chases the noise and its constant-acceleration prediction
amplifies it (measured: a 5 mm step never settled, ±200–400 µm spikes for 3 s).

Covariance matching, per tracker (the measurement's `source`: "pupil", "oct", "eye0", "eye1") and
axis: u = ν / √(P⁻ + R) — ν the innovation, P⁻ the prior's position variance, R the configured
variance — is N(0, 1) when R is right, and the third difference of successive u's, squared over
20, is then χ²(1)-distributed (median 0.455). λ = median(that over the window) / 0.455 is how much
larger the innovations' white part really is than the filter assumes, and the gate takes
√λ·σ for its σ. The third difference, not u² itself: the eye's motion leaves errors the motion
model misses (a 16 Hz sine's lag in the sweep, a pursuit's onset) that are smooth from frame to
frame, and they cancel in it: at f Hz and r measurements a second it keeps (2·sin(πf/r))³ of
their amplitude (0.08 for 16 Hz at 230 fps), white noise all of it (the 20 normalizes it).
Measured, the nominal sweep's rejection bandwidth (16.8 Hz with the configured noise): 12.3 Hz
with u² itself (the sine's lag learned as noise and no longer gated), 16.3 with second
differences, 16.5 with third.

A median, not a mean: a step's or a saccade's innovations are a few frames of hundreds of σ; they
would inflate a mean, not a median while they are under half the window. Never below the
configured figure (λ ≥ 1): a filter that trusted its trackers more than their specification on a
window's luck would gate on noise again.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

Arr = NDArray[np.float64]

# the median of χ²(1), of ν²/S for a Gaussian innovation of variance S (scipy chi2.ppf(0.5, 1))
CHI2_1_MEDIAN = 0.45493642311957283
# a measurement variance this large carries no weight: the placeholder for an axis the tracker
# does not measure (controller.UNMEASURED_VAR, 1e6 mm²); such an axis' innovation says nothing
WEIGHTLESS_VAR_MM2 = 1e3
# the noise is read in the innovations' third differences (module doc): at the filter's 17 Hz
# bandwidth (sim.toml, predictive_jerk_psd_mm2_s5) and the pupil tracker's 230 fps, an error the
# motion model leaves keeps (2·sin(π·17/230))³ = 0.10 of its amplitude in them (−20 dB; second
# differences: 0.21); a higher order would spread each outlier over more of the window
DIFFERENCE_ORDER = 3
DIFFERENCE_WEIGHTS = np.array(
    [(-1.0) ** j * math.comb(DIFFERENCE_ORDER, j) for j in range(DIFFERENCE_ORDER + 1)]
)
# ... and white noise of unit variance has this variance in them (Σ weights² = C(6, 3) = 20)
DIFFERENCE_POWER = float(DIFFERENCE_WEIGHTS @ DIFFERENCE_WEIGHTS)


class _RunningMedian:
    """The median of the values of the last `window_s` (by their timestamps)."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._fifo: deque[tuple[float, float]] = deque()
        self._sorted: list[float] = []
        self._newest_t_s = -np.inf

    def __len__(self) -> int:
        return len(self._sorted)

    def add(self, t_s: float, value: float) -> None:
        self._fifo.append((t_s, value))
        bisect.insort(self._sorted, value)
        self._newest_t_s = max(self._newest_t_s, t_s)
        while self._fifo and self._fifo[0][0] < self._newest_t_s - self.window_s:
            _, old = self._fifo.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, old)]

    def median(self) -> float:
        s, n = self._sorted, len(self._sorted)
        return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


class InnovationScale:
    """Per source and axis, λ ≥ 1: the innovation variance seen over the configured one."""

    def __init__(self, window_s: float, min_samples: int) -> None:
        self.window_s = window_s
        self.min_samples = min_samples
        self._medians: dict[str, list[_RunningMedian]] = {}
        self._factor: dict[str, Arr] = {}
        # per source: its last DIFFERENCE_ORDER + 1 normalized innovations, per axis (newest first)
        self._last: dict[str, Arr] = {}

    def reset(self) -> None:
        self._medians.clear()
        self._factor.clear()
        self._last.clear()

    def factor(self, source: str) -> Arr:
        """λ per axis for `source` (ones until its window holds `min_samples`)."""
        f = self._factor.get(source)
        return np.ones(3) if f is None else f

    def add(self, source: str, t_s: float, innovation: Arr, var_mm2: Arr) -> None:
        """One measurement's innovation per axis, normalized by the configured noise's innovation
        spread (ν / √(P⁻ + R)); the axes it does not measure (`var_mm2` ≥ WEIGHTLESS_VAR_MM2)
        are left out. What enters the median is the third difference of the source's last
        four, squared over 20 (χ²(1) for white innovations; a smooth one cancels: module doc)."""
        medians = self._medians.setdefault(
            source, [_RunningMedian(self.window_s) for _ in range(3)]
        )
        last = self._last.setdefault(source, np.full((DIFFERENCE_ORDER + 1, 3), np.nan))
        f = self.factor(source).copy()
        for i in range(3):
            if var_mm2[i] >= WEIGHTLESS_VAR_MM2 or not np.isfinite(innovation[i]):
                continue
            last[1:, i] = last[:-1, i].copy()
            last[0, i] = innovation[i]
            if not np.isfinite(last[-1, i]):
                continue
            d = float(DIFFERENCE_WEIGHTS @ last[:, i])
            medians[i].add(t_s, d * d / DIFFERENCE_POWER)
            if len(medians[i]) >= self.min_samples:
                f[i] = max(1.0, medians[i].median() / CHI2_1_MEDIAN)
        self._factor[source] = f
