"""Mode predictive (issue 14): the Kalman estimate (control/estimator.py), the Smith-style scanner
predictor (control/predictor.py) and the mode in the controller, in virtual time against hand-built
scenes with known truth; the safety limits for arbitrary measurement sequences; the paper's modes
untouched by its settings."""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings

from closed_loop import closed_loop
from octbot import config
from octbot.config import PAPER_MODES, PREDICTIVE_MODE
from octbot.control.estimator import EyeEstimator, Measurement
from octbot.control.predictor import ScannerPredictor
from octbot.control.state_machine import TrackingState
from test_safety import _check, _run, events

FPS = 230.0
VAR = np.array([0.064, 0.0063, 0.0063]) ** 2


def _estimator(**kw: float) -> EyeEstimator:
    args = {"jerk_psd_mm2_s5": np.full(3, 3e5), "history_s": 0.2, "max_horizon_s": 0.05}
    args.update(kw)
    return EyeEstimator(**args)  # type: ignore[arg-type]


def _truth(t: float) -> np.ndarray:
    return np.array([440.0 + 3.0 * t, -31.5 + 20.0 * t, 400.0 - 10.0 * t])


# ------------------------------------------------------------------------------- estimator
def test_a_constant_velocity_eye_is_tracked_with_no_steady_lag() -> None:
    """Frames 5 ms old on arrival, predicted 4.3 ms past now: once latency-compensated, the
    estimate is where the eye is then, not where it was (a raw sample lags by 9 ms × 20 mm/s)."""
    e = _estimator()
    latency, lead = 0.005, 0.0043
    for k in range(400):
        t = k / FPS
        assert e.add(Measurement(t, _truth(t), VAR))
    now = 399 / FPS + latency
    pos, vel = e.predict(now + lead)  # type: ignore[misc]
    assert np.abs(pos - _truth(now + lead)).max() < 1e-6
    assert np.abs(vel - np.array([3.0, 20.0, -10.0])).max() < 1e-6


def test_late_and_out_of_order_measurements_are_fused_by_their_timestamps() -> None:
    """The same measurements, arriving shuffled (as the eye cameras' frames arrive ≈75 ms behind
    the pupil tracker's), give the estimate of the time-ordered sequence."""
    rng = np.random.default_rng(3)
    ms = [
        Measurement(k / FPS, _truth(k / FPS) + rng.normal(size=3) * 0.01, VAR) for k in range(120)
    ]
    ordered = _estimator()
    for m in ms:
        ordered.add(m)
    late = _estimator()
    # shuffled within blocks of 20 frames (87 ms, inside the 0.2 s history)
    r = random.Random(1)
    shuffled = [m for i in range(0, len(ms), 20) for m in r.sample(ms[i:i + 20], 20)]
    assert shuffled != ms
    for m in shuffled:
        assert late.add(m)
    t = ms[-1].t_s + 0.01
    a, b = ordered.predict(t), late.predict(t)
    assert a is not None and b is not None
    assert np.allclose(a[0], b[0], atol=1e-9) and np.allclose(a[1], b[1], atol=1e-9)


def test_a_measurement_older_than_the_history_is_dropped() -> None:
    e = _estimator(history_s=0.05)
    for k in range(100):
        e.add(Measurement(k / FPS, _truth(k / FPS), VAR))
    before = e.predict(1.0)
    assert not e.add(Measurement(0.0, _truth(0.0) + 5.0, VAR))
    assert e.dropped_late == 1
    after = e.predict(1.0)
    assert before is not None and after is not None
    assert np.array_equal(before[0], after[0])
    assert not e.add(Measurement(1.0, np.array([np.nan, 0.0, 0.0]), VAR))  # nor a NaN


def test_a_dropped_tracker_keeps_predicting_then_holds() -> None:
    """Past the newest frame the estimate extrapolates its motion up to max_horizon_s, then holds
    there: a lost eye does not drift away on its last velocity."""
    e = _estimator(max_horizon_s=0.05)
    for k in range(200):
        e.add(Measurement(k / FPS, _truth(k / FPS), VAR))
    t_last = 199 / FPS
    near = e.predict(t_last + 0.02)
    at = e.predict(t_last + 0.05)
    far = e.predict(t_last + 1.0)
    assert near is not None and at is not None and far is not None
    assert np.abs(near[0] - _truth(t_last + 0.02)).max() < 1e-6
    assert np.array_equal(at[0], far[0])


def test_a_manoeuvre_raises_the_bandwidth() -> None:
    """A 2 mm jump: with the manoeuvre gate the estimate is there within a few frames; without it
    (factor 1) it is still far behind."""
    def run(factor: float) -> float:
        e = _estimator(maneuver_q_factor=factor)
        for k in range(300):
            t = k / FPS
            z = np.array([440.0, 0.0 if k < 200 else 2.0, 400.0])
            e.add(Measurement(t, z, VAR))
            if k == 203:
                return float(abs(e.predict(t)[0][1] - 2.0))  # type: ignore[index]
        raise AssertionError

    assert run(1000.0) < 0.1 < run(1.0)


# ------------------------------------------------------------------------------- predictor
def _plant(dead_s: float, tau_s: float, cycle_s: float, commands: list[tuple[float, np.ndarray]],
           t_end: float, dt: float = 1e-5) -> list[tuple[float, np.ndarray]]:
    """A fine-step reference plant: each command reached dead + one cycle after it left, linearly
    interpolated, then a first-order servo."""
    knots_t = [c[0] + dead_s + cycle_s for c in commands]
    knots = np.array([c[1] for c in commands])
    y = knots[0].copy()
    out = []
    for t in np.arange(0.0, t_end, dt):
        u = np.array([np.interp(t, knots_t, knots[:, i]) for i in range(3)])
        y = y + (u - y) * (dt / tau_s)
        out.append((t, y.copy()))
    return out


def test_the_scanner_predictor_knows_where_the_commands_in_flight_take_it() -> None:
    cycle, lag, tau = 0.004, 0.05, 0.008
    pred = ScannerPredictor(lag, tau, cycle)
    cmds = [(k * cycle, np.array([300.0, 0.1 * max(k - 10, 0) ** 1.5 * cycle * 100, 400.0]))
            for k in range(60)]
    truth = _plant(pred.dead_s, tau, cycle, cmds, 0.3)
    tt = np.array([t for t, _ in truth])
    yy = np.array([y for _, y in truth])

    def at(t: float) -> np.ndarray:
        return np.array([np.interp(t, tt, yy[:, i]) for i in range(3)])

    pred.reset(0.0, cmds[0][1])
    worst = 0.0
    for k, (t, c) in enumerate(cmds):
        pred.sent(t, c)
        t_fb = t - 0.004  # feedback 4 ms old
        if t_fb > 0:
            pred.feedback(t_fb, at(t_fb))
            p = pred.predict(t + 0.0043)
            assert p is not None
            worst = max(worst, float(np.abs(p - at(t + 0.0043)).max()))
        del k
    # the scanner moves up to ≈ 40 mm/s here: a feedback-only estimate errs by ≈ 0.3 mm
    assert worst < 0.005


def test_the_smith_correction_takes_the_measured_offset() -> None:
    """A robot that is off its model by a constant (a calibration error) is predicted off by the
    same constant: the prediction is the feedback plus the model's motion since."""
    pred = ScannerPredictor(0.05, 0.008, 0.004)
    pred.reset(0.0, np.zeros(3))
    pred.sent(0.0, np.zeros(3))
    pred.feedback(0.1, np.array([0.0, 0.5, 0.0]))
    assert np.allclose(pred.predict(0.11), [0.0, 0.5, 0.0])  # type: ignore[arg-type]


# -------------------------------------------------------------- the mode, in a closed loop
def _loop(cfg: config.Config, mode: str, cycles: int, pupil_until: float = 1e9,
          eye_until: float = 1e9) -> list[tuple[float, TrackingState, tuple[float, ...]]]:
    """The controller against closed_loop's toy plant, an eye pursuing at 20 mm/s; the pupil
    tracker and the eye cameras stop at the given times."""
    return closed_loop(cfg, mode, cycles, pupil_until_s=pupil_until, eye_until_s=eye_until)


def test_the_mode_tracks_a_pursuit(cfg: config.Config) -> None:
    log = _loop(cfg, PREDICTIVE_MODE, 400)
    assert log[-1][1] is TrackingState.TRACK_PUPIL


def test_a_dropped_pupil_keeps_predicting_then_the_state_machine_withdraws(
    cfg: config.Config,
) -> None:
    """The pupil tracker stops: the galvos keep following the prediction while the pupil counts as
    found, then TrackEye (pupil lost, the state machine's rule); the eye cameras stop too:
    Recovery once the eye counts as lost."""
    c = cfg.control
    t_pupil, t_eye = 1.0, 1.2
    log = _loop(cfg, PREDICTIVE_MODE, 600, pupil_until=t_pupil, eye_until=t_eye)

    def at(t: float) -> tuple[TrackingState, tuple[float, ...]]:
        _, state, cmd = log[round(t / c.period_s)]
        return state, cmd

    inside = t_pupil + 0.5 * c.pupil_lost_after_s
    assert at(inside)[0] is TrackingState.TRACK_PUPIL
    # still predicting: the aim (robot + galvo) moves on with the eye (20 mm/s, 0.5 mm in 25 ms)
    # though no frame arrives
    def aim_y(cmd: tuple[float, ...]) -> float:
        return cmd[1] + cmd[3]

    moved = aim_y(at(inside)[1]) - aim_y(at(t_pupil - 0.004)[1])
    assert moved > 0.2
    assert at(t_pupil + c.pupil_lost_after_s + 0.02)[0] is TrackingState.TRACK_EYE
    assert at(t_eye + c.eye_lost_after_s - 0.05)[0] is TrackingState.TRACK_EYE
    assert at(t_eye + c.eye_lost_after_s + 0.05)[0] is TrackingState.RECOVERY


OTHER_PREDICTIVE = {
    "predictive_jerk_psd_mm2_s5": [1.0, 1.0, 1.0],
    "predictive_galvo_lead_ms": 40.0,
    "predictive_robot_lag_ms": 10.0,
    "predictive_robot_velocity_tau_s": 2.0,
}


@pytest.mark.parametrize("mode", PAPER_MODES)
def test_the_papers_modes_ignore_the_predictive_settings(cfg: config.Config, mode: str) -> None:
    other = config.replace(cfg, control=OTHER_PREDICTIVE)
    assert _loop(cfg, mode, 400) == _loop(other, mode, 400)


def test_the_predictive_settings_do_act_on_it(cfg: config.Config) -> None:
    other = config.replace(cfg, control=OTHER_PREDICTIVE)
    assert _loop(cfg, PREDICTIVE_MODE, 400) != _loop(other, PREDICTIVE_MODE, 400)


# ------------------------------------------------------------------------------------ safety
@settings(max_examples=min(settings().max_examples, 2000))  # ci: 60 (derandomized); fuzz: 2000
@given(seq=events)
def test_predictive_commands_respect_limits_whatever_the_trackers_say(seq) -> None:  # type: ignore[no-untyped-def]
    _check(_run(seq, PREDICTIVE_MODE))
