"""The paper's control laws (Sec. III-C), as plain functions on robot-frame vectors in mm."""

from __future__ import annotations

from collections import deque

import numpy as np

from octbot.state import Vec


class MovingAverage:
    """The m-sample moving average of eq. (1) over the eye tracker's estimates (robot frame)."""

    def __init__(self, m: int) -> None:
        self.m = m
        self._samples: deque[Vec] = deque(maxlen=m)
        self._mean: Vec | None = None

    def push(self, e_mm: Vec) -> None:
        self._samples.append(e_mm)
        # recomputed from the samples (m at most) on each new one, not kept as a running sum, so
        # no rounding drift builds up; the control cycle reads the cached mean
        self._mean = np.mean(np.asarray(self._samples), axis=0)

    def clear(self) -> None:
        self._samples.clear()
        self._mean = None

    def __len__(self) -> int:
        return len(self._samples)

    def mean(self) -> Vec | None:
        return self._mean


def eye_setpoint(mean_eye_mm: Vec, standoff_mm: Vec) -> Vec:
    """Eq. (1): r_n = C_R · mean(e) + C_t, the camera pose (C_R, C_t) already applied by the eye
    tracker (its estimates are in the robot frame), plus the stand-off that puts the eye at the
    scanner's focal point: `standoff_mm` = (working distance, 0, 0)."""
    return mean_eye_mm - standoff_mm


def pupil_setpoint(r_actual_mm: Vec, p_mm: Vec, kp: float) -> Vec:
    """Eq. (2): r_n = r_{n−1} + k_p · p_n, with r the robot's actual position and p the pupil
    tracking error in the scanner frame."""
    return r_actual_mm + kp * p_mm


def aiming(p_mm: Vec, stage_neutral_mm: float) -> tuple[tuple[float, float], float]:
    """The error fed forward to the fast actuators (mode pupil+aiming): lateral (y, z) to the galvo
    offset, axial to the reference arm (a deeper eye needs a longer reference arm, 1:1 in path)."""
    return (float(p_mm[1]), float(p_mm[2])), stage_neutral_mm + float(p_mm[0])
