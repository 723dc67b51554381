from __future__ import annotations

import numpy as np
import pytest

from octbot.control.laws import MovingAverage, aiming, eye_setpoint, pupil_setpoint


def test_eq1_moving_average_setpoint_by_hand() -> None:
    ma = MovingAverage(3)
    for e in ([100.0, 0.0, 0.0], [103.0, 3.0, -3.0], [106.0, 6.0, 3.0], [109.0, 9.0, 9.0]):
        ma.push(np.array(e))
    # the last three: mean = (318/3, 18/3, 9/3) = (106, 6, 3); minus the (93, 0, 0) stand-off
    r = eye_setpoint(ma.mean(), np.array([93.0, 0.0, 0.0]))  # type: ignore[arg-type]
    assert r == pytest.approx([13.0, 6.0, 3.0])
    assert len(ma) == 3


def test_eq1_with_m_15_uses_exactly_fifteen_samples() -> None:
    ma = MovingAverage(15)
    for k in range(20):
        ma.push(np.array([float(k), 0.0, 0.0]))
    assert ma.mean()[0] == pytest.approx(np.mean(np.arange(5, 20)))  # type: ignore[index]
    ma.clear()
    assert ma.mean() is None


def test_eq2_proportional_step_by_hand() -> None:
    r = pupil_setpoint(np.array([300.0, -30.0, 400.0]), np.array([1.0, -2.0, 0.5]), 0.4)
    assert r == pytest.approx([300.4, -30.8, 400.2])


def test_aiming_feeds_lateral_to_galvo_and_axial_to_stage() -> None:
    galvo, stage = aiming(np.array([0.3, -1.5, 2.0]), 75.0)
    assert galvo == pytest.approx((-1.5, 2.0))
    assert stage == pytest.approx(75.3)
