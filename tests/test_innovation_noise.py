"""The noise the trackers actually show, learned from the estimator's innovations
(control/innovation_noise.py): on synthetic pupil-tracker measurements with twice the configured
noise (issue 14's robustness plant, `noise2x`), the manoeuvre gate no longer trips on noise and
the estimate is quieter; with the configured noise, nothing changes that matters; a step still
raises the bandwidth at once, and its large innovations do not inflate the learned noise."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from octbot import config
from octbot.control.estimator import EyeEstimator, Measurement
from octbot.control.innovation_noise import InnovationScale

FPS = 230.0  # the pupil tracker's inline camera (paper §III-B)
SD_MM = np.array([0.064, 0.0063, 0.0063])  # its Table I precision, as configured
LEAD_S = 0.011  # the galvos' horizon past the newest frame (sim.toml, predictive_jerk_psd)


def _estimator(learn: bool) -> EyeEstimator:
    c = config.load().control
    return EyeEstimator(
        np.array(c.predictive_jerk_psd_mm2_s5), c.predictive_history_s,
        c.predictive_max_horizon_s, c.predictive_maneuver_gate_sigma,
        c.predictive_maneuver_q_factor, c.predictive_maneuver_hold_ms * 1e-3,
        noise_window_s=c.predictive_noise_window_s if learn else 0.0,
        noise_min_samples=c.predictive_noise_min_samples,
        maneuver_persist_frames=c.predictive_maneuver_persist_frames if learn else 0,
    )


def _truth(t: float) -> np.ndarray:
    # a slow drift and a 1 Hz, 50 µm sway: an eye holding still, not a rigid one
    return np.array([0.3 * t, 0.05 * np.sin(2 * np.pi * t), 0.02 * t])


def _run(e: EyeEstimator, noise_factor: float, seconds: float = 4.0,
         step_at_s: float | None = None) -> tuple[float, float]:
    """(gate trips per lateral axis and frame, RMS lateral error of the prediction LEAD_S past
    each frame) over the run's second half, on measurements with `noise_factor` × the configured
    noise (seed fixed)."""
    rng = np.random.default_rng(14)
    var = SD_MM**2
    n = int(seconds * FPS)
    errs: list[float] = []
    gated_before = 0
    for k in range(n):
        t = k / FPS
        truth = _truth(t)
        if step_at_s is not None and t >= step_at_s:
            truth = truth + np.array([0.0, 2.0, 0.0])
        z = truth + rng.normal(size=3) * SD_MM * noise_factor
        assert e.add(Measurement(t, z, var, source="pupil"))
        if k == n // 2:
            gated_before = e.gated
        if k > n // 2:
            pred = e.predict(t + LEAD_S)
            assert pred is not None
            truth_ahead = _truth(t + LEAD_S) + (truth - _truth(t))
            errs.append(float(np.hypot(*(pred[0] - truth_ahead)[1:])))
    # x, y, z trip alike; per axis and frame
    trips = (e.gated - gated_before) / 3.0 / (n - n // 2)
    return trips, float(np.sqrt(np.mean(np.square(errs))))


def test_twice_the_noise_no_longer_trips_the_gate() -> None:
    """2× the configured noise makes the 4σ gate a 2σ one: ≈5 % of the frames trip it and the
    raised process noise lets the estimate chase the noise. Learning the noise the innovations
    show puts the gate back at 4σ of what is seen, and the prediction is quieter."""
    trips_fixed, rms_fixed = _run(_estimator(learn=False), 2.0)
    trips_learned, rms_learned = _run(_estimator(learn=True), 2.0)
    assert trips_fixed > 0.02  # 2σ: 4.6 % of Gaussian frames
    assert trips_learned < 0.002  # 4σ: 6e-5, with the median's own scatter
    assert rms_learned < 0.8 * rms_fixed


def test_with_the_configured_noise_it_changes_little() -> None:
    trips_fixed, rms_fixed = _run(_estimator(learn=False), 1.0)
    trips_learned, rms_learned = _run(_estimator(learn=True), 1.0)
    assert trips_learned <= trips_fixed + 1e-9
    assert abs(rms_learned - rms_fixed) < 0.1 * rms_fixed


def test_a_step_still_raises_the_bandwidth_and_does_not_inflate_the_noise() -> None:
    """After 2 s of 2× noise, a 2 mm jump is followed within a few frames; the learned noise stays
    what it was before the jump (the median ignores the jump's few large innovations)."""
    e = _estimator(learn=True)
    var = SD_MM**2
    rng = np.random.default_rng(3)
    assert e.noise is not None
    lam_before = None
    for k in range(int(3.0 * FPS)):
        t = k / FPS
        jumped = k >= int(2.0 * FPS)
        truth = _truth(t) + (np.array([0.0, 2.0, 0.0]) if jumped else 0.0)
        e.add(Measurement(t, truth + rng.normal(size=3) * SD_MM * 2.0, var, source="pupil"))
        if k == int(2.0 * FPS) - 1:
            lam_before = e.noise.factor("pupil").copy()
        if k == int(2.0 * FPS) + 4:  # 17 ms after the jump
            pred = e.predict(t)
            assert pred is not None
            assert abs(pred[0][1] - truth[1]) < 0.1
    assert lam_before is not None
    assert np.all(np.abs(np.sqrt(lam_before[1:]) - 2.0) < 0.5)  # learned: ≈2× the noise
    lam_after = e.noise.factor("pupil")
    assert np.all(np.abs(np.sqrt(lam_after[1:]) - 2.0) < 0.5)


def test_each_source_learns_its_own_noise() -> None:
    scale = InnovationScale(window_s=1.0, min_samples=10)
    rng = np.random.default_rng(5)
    var = np.array([1.0, 1.0, 1e6])  # z unmeasured: no weight, nothing learned from it
    for k in range(200):
        t = k / 200.0
        u = rng.normal(size=3)  # white innovations, in units of the configured spread
        scale.add("noisy", t, 3.0 * u, var)
        scale.add("nominal", t, u, var)
    noisy, nominal = scale.factor("noisy"), scale.factor("nominal")
    assert np.all(np.abs(np.sqrt(noisy[:2]) / 3.0 - 1.0) < 0.2) and noisy[2] == 1.0
    assert np.all(np.sqrt(nominal[:2]) < 1.2) and nominal[2] == 1.0
    assert np.array_equal(scale.factor("unknown"), np.ones(3))


finite = st.floats(min_value=-1e3, max_value=1e3)


@given(values=st.lists(finite, min_size=1, max_size=300),
       window_s=st.floats(min_value=0.01, max_value=2.0))
def test_the_learned_noise_is_never_below_the_configured(values: list[float],
                                                         window_s: float) -> None:
    scale = InnovationScale(window_s=window_s, min_samples=1)
    for k, v in enumerate(values):
        scale.add("s", k * 0.01, np.full(3, v), np.ones(3))
    f = scale.factor("s")
    assert np.all(np.isfinite(f)) and np.all(f >= 1.0)


@given(offset=finite, slope=st.floats(min_value=-10.0, max_value=10.0))
def test_a_smooth_innovation_is_the_eyes_motion_not_noise(offset: float, slope: float) -> None:
    """An innovation that drifts smoothly (the lag the motion model leaves on a ramp, however
    large) is not learned as noise: only its frame-to-frame roughness is."""
    scale = InnovationScale(window_s=1.0, min_samples=10)
    rng = np.random.default_rng(0)
    for k in range(300):
        u = offset + slope * k / 300.0 + 0.5 * rng.normal(size=3)
        scale.add("s", k / 230.0, u, np.ones(3))
    assert np.all(scale.factor("s") == 1.0)
