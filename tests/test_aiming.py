"""Aiming latency compensation (mode pupil+aiming+compensated) against hand-built scenes with known
truth, and the paper's modes untouched by it."""

from __future__ import annotations

import numpy as np
import pytest

from closed_loop import closed_loop
from octbot import config
from octbot.config import COMPENSATED_MODE, PAPER_MODES
from octbot.control.aiming import AimingCompensator
from octbot.control.state_machine import TrackingState

PERIOD = 0.004
LATENCY = 0.009  # frame taken 9 ms before the cycle that uses it
LEAD = 0.004  # the offset written now is in effect around now + 4 ms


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
    aim = comp.compensate(p, t_c, now, t_fb, robot_of_t(t_fb), v_robot, LEAD)
    t_mid = now + LEAD
    truth = eye_of_t(t_mid) - robot_of_t(t_mid)
    return aim - truth


def test_a_moving_scanner_is_compensated() -> None:
    v = np.array([0.0, 40.0, -20.0])
    err = _aim_error(lambda t: np.array([400.0, 0.0, 0.0]), lambda t: v * t, v)
    assert np.abs(err).max() < 1e-6
    # the uncompensated error would have been the scanner's motion over ~11 ms: ~0.45 mm


def test_an_accelerating_scanner_is_compensated() -> None:
    """The robot accelerates (as after a step, at the trajectory's 3000 mm/s²): its motion over
    the lead and the feedback's age is extrapolated to second order from the encoder feedback
    (a first-order extrapolation would be off by a·h²/2, tens of µm)."""
    a = np.array([0.0, 3000.0, -1500.0])

    def robot(t: float) -> np.ndarray:
        return 0.5 * a * t * t

    eye = np.array([400.0, 0.0, 0.0])
    comp = AimingCompensator()
    t_fb = 0.2  # the latest feedback, 4 ms old when the pupil sample is used
    for t in np.arange(0.0, t_fb + 1e-9, PERIOD):
        comp.add_robot(float(t), robot(float(t)))
    t_c = t_fb - 0.001  # the frame: 1 ms before that feedback sample
    now = t_fb + PERIOD
    p = eye - robot(t_c)
    comp.add_pupil(t_c, p)
    v_fb = a * (t_fb - 0.5 * PERIOD)  # a backward difference, as the EGM twin reports it
    aim = comp.compensate(p, t_c, now, t_fb, robot(t_fb), v_fb, LEAD)
    truth = eye - robot(now + LEAD)
    # what is left: robot_at(t_c) interpolates linearly between feedback samples (a·dt²/8)
    assert np.abs(aim - truth).max() < np.abs(a).max() * PERIOD**2 / 8 + 1e-9
    naive = p - (robot(t_fb) + v_fb * (now + LEAD - t_fb) - robot(t_c))
    assert np.abs(naive - truth).max() > 20e-3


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
    assert np.array_equal(comp.compensate(p, 1.0, 1.01, 1.0, np.zeros(3), np.zeros(3), LEAD), p)


# ------------------------------------------------------------------- the modes, in a closed loop
def _closed_loop(cfg: config.Config, mode: str, cycles: int = 500) -> list[tuple[float, ...]]:
    """The controller against closed_loop's toy plant, the eye pursuing at 20 mm/s, then stepping
    2 mm: every cycle's commands (robot, galvo, stage)."""
    log = closed_loop(cfg, mode, cycles, step_at_s=1.2)
    assert log[-1][1] is TrackingState.TRACK_PUPIL or mode == "eye"
    return [cmd for _, _, cmd in log]


OTHER_COMPENSATION = {
    "compensation_lead_ms": 30.0,
    "compensation_window_s": 0.5,
    "compensation_diff_frames": 9,
}


@pytest.mark.parametrize("mode", PAPER_MODES)
def test_the_papers_modes_ignore_the_compensated_modes_settings(
    cfg: config.Config, mode: str
) -> None:
    """SPEC §2: the paper's three modes stay exactly as it defines them, whatever the settings of
    our own mode: identical commands, bit for bit."""
    other = config.replace(cfg, control=OTHER_COMPENSATION)
    assert _closed_loop(cfg, mode) == _closed_loop(other, mode)


def test_the_compensated_modes_settings_do_act_on_it(cfg: config.Config) -> None:
    """The same change does change the compensated mode (so the test above can fail), and the
    compensated mode differs from the paper's pupil+aiming."""
    base = _closed_loop(cfg, COMPENSATED_MODE)
    other = config.replace(cfg, control=OTHER_COMPENSATION)
    assert base != _closed_loop(other, COMPENSATED_MODE)
    assert base != _closed_loop(cfg, "pupil+aiming")
    # the robot's path is the same law in both (eq. 2): only the fast actuators differ
    plain = _closed_loop(cfg, "pupil+aiming")
    assert [row[:3] for row in base] == [row[:3] for row in plain]


def test_the_compensated_mode_settles_a_step_faster_than_the_papers(cfg: config.Config) -> None:
    """issue 9: on the same plant (every latency of the chain in it), the compensated mode's step
    settles well before the paper's plain feed-forward, which errs by the robot's speed times the
    aiming path's dead time for as long as the robot moves."""
    from octbot.clock import run_virtual
    from octbot.experiments import protocols

    plain, _ = run_virtual(protocols.step(cfg, "pupil+aiming"))
    comp, _ = run_virtual(protocols.step(cfg, COMPENSATED_MODE))
    assert plain["settling_ms"] is not None and comp["settling_ms"] is not None
    assert comp["settling_ms"] < 0.6 * plain["settling_ms"]
