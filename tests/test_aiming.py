"""Aiming latency compensation against hand-built scenes with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from octbot.control.aiming import AimingCompensator

PERIOD = 0.004
LATENCY = 0.009  # frame taken 9 ms before the cycle that uses it


def _scene(eye_of_t, robot_of_t, t_end: float = 0.5):  # type: ignore[no-untyped-def]
    """Feed robot feedback at 250 Hz and pupil samples at 230 fps, each pupil sample arriving after
    its latency (by then feedback around its capture time exists); return the compensator and the
    last (t_capture, p) with p = eye − robot at capture."""
    comp = AimingCompensator()
    events = [(t, 0) for t in np.arange(0, t_end, PERIOD)]
    events += [(t + LATENCY, 1) for t in np.arange(0, t_end - 2 * LATENCY, 1 / 230)]
    last = None
    for t, kind in sorted(events):
        if kind == 0:
            comp.add_robot(t, robot_of_t(t))
        else:
            t_c = t - LATENCY
            p = eye_of_t(t_c) - robot_of_t(t_c)
            comp.add_pupil(t_c, p)
            last = (t_c, p)
    return comp, last


def _aim_error(eye_of_t, robot_of_t, v_robot) -> np.ndarray:  # type: ignore[no-untyped-def]
    comp, (t_c, p) = _scene(eye_of_t, robot_of_t)
    now = t_c + LATENCY
    t_fb = np.floor(now / PERIOD) * PERIOD
    aim = comp.compensate(p, t_c, now, t_fb, robot_of_t(t_fb), v_robot, PERIOD)
    t_mid = now + PERIOD / 2
    truth = eye_of_t(t_mid) - robot_of_t(t_mid)
    return aim - truth


def test_a_moving_scanner_is_compensated() -> None:
    v = np.array([0.0, 40.0, -20.0])
    err = _aim_error(lambda t: np.array([400.0, 0.0, 0.0]), lambda t: v * t, v)
    assert np.abs(err).max() < 1e-6
    # the uncompensated error would have been the scanner's motion over ~11 ms: ~0.45 mm


def test_a_moving_eye_is_predicted() -> None:
    v = np.array([5.0, 30.0, 0.0])
    err = _aim_error(lambda t: np.array([400.0, 0.0, 0.0]) + v * t, lambda t: np.zeros(3),
                     np.zeros(3))
    assert np.abs(err).max() < 1e-6


def test_a_step_is_not_mistaken_for_motion() -> None:
    comp, _ = _scene(lambda t: np.array([400.0, 5.0 if t > 0.45 else 0.0, 0.0]),
                     lambda t: np.zeros(3))
    assert np.abs(comp.eye_velocity_mm_s).max() == pytest.approx(0.0, abs=1e-9)


def test_unknown_capture_time_falls_back_to_plain_feed_forward() -> None:
    comp = AimingCompensator()
    p = np.array([0.1, 0.2, 0.3])
    assert np.array_equal(comp.compensate(p, 1.0, 1.01, 1.0, np.zeros(3), np.zeros(3), PERIOD), p)
