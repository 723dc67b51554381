"""The simulated detector chain (octbot.sim.spectra): counts from physics, shot-noise limited,
sensitivity from the model and through the pipeline, fresh noise per acquisition, and folding of
reflectors beyond the depth window."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from octbot.oct import config as oct_config
from octbot.oct.processing import HAVE_NUMBA, Processor
from octbot.sim import psf
from octbot.sim import spectra as S

CFG = oct_config.default()


def test_budget_follows_the_physics():
    b = S.detector_budget(CFG)
    # the fringe of a perfect mirror: 2ρ√(P_ref·P_s) through the gain, at the spectrum's peak
    s = CFG.sim_spectrum_mean
    amps = 2 * 0.7 * math.sqrt(1.5e-3 / s * 1.8e-3 * 0.5 / s)
    assert b.unit_fringe_counts == pytest.approx(amps * 1000.0 / (0.8 / 4096), rel=1e-9)
    # shot noise of the reference photocurrent over the receiver's noise bandwidth
    i_ref = 0.7 * 1.5e-3 / s
    shot = math.sqrt(2 * S.ELEMENTARY_CHARGE_C * i_ref * b.noise_bandwidth_hz) * 1000 / (0.8 / 4096)
    assert b.shot_counts == pytest.approx(shot, rel=1e-9)
    # doubling the reference power: √2 more shot noise, 2× the RIN, the receiver's unchanged
    b2 = S.detector_budget(dataclasses.replace(CFG, sim_reference_power_mw=3.0))
    assert b2.shot_counts / b.shot_counts == pytest.approx(math.sqrt(2), rel=1e-9)
    assert b2.rin_counts / b.rin_counts == pytest.approx(2, rel=1e-9)
    assert b2.receiver_counts == b.receiver_counts


def test_default_detector_is_shot_noise_limited():
    b = S.detector_budget(CFG)
    others = b.receiver_counts**2 + b.rin_counts**2 + b.quantization_counts**2
    assert b.shot_counts**2 > 4 * others  # shot noise is > 80 % of the noise power
    assert b.sensitivity_shot_limited_db - b.sensitivity_db < 1.0


def test_sensitivity_measured_through_the_pipeline_matches_the_model():
    m = S.measure_sensitivity(CFG, depth_mm=1.0)
    assert 95.0 <= m["sensitivity_measured_db"] <= 100.0  # the target
    # the model's figure is a matched filter's; the Hann window and the roll-off at the mirror
    # cost what they cost; the rest (measured −0.4 dB) is the resampler's interpolation onto the
    # 3072-point grid and the finite number of A-scans (512: ±0.2 dB on the noise variance)
    expected = m["sensitivity_model_db"] + m["window_loss_db"] + m["depth_loss_db"]
    assert m["sensitivity_measured_db"] == pytest.approx(expected, abs=0.7)
    # without the receiver and RIN noise the measurement gains what the model says it should
    quiet = dataclasses.replace(CFG, sim_receiver_noise_pa_per_rthz=0.0, sim_rin_db_per_hz=-200.0)
    mq = S.measure_sensitivity(quiet, depth_mm=1.0)
    gain_model = mq["sensitivity_model_db"] - m["sensitivity_model_db"]
    gain_measured = mq["sensitivity_measured_db"] - m["sensitivity_measured_db"]
    assert gain_measured == pytest.approx(gain_model, abs=0.3)


def test_noise_per_sample_matches_the_budget():
    model = S.SpectralModel(CFG, seed=4)
    dark = model.synthesize(np.zeros((256, 1)), np.zeros((256, 1))).astype(float)
    measured = (dark - model.base).std(axis=0)
    want = np.sqrt(model.sigma.astype(float) ** 2 + 1 / 12)  # + rounding
    # 256 A-scans per sample: ±4.4 % rms per sample, so compare bands of 172 samples
    ratio = measured.reshape(16, -1).mean(axis=1) / want.reshape(16, -1).mean(axis=1)
    np.testing.assert_allclose(ratio, 1.0, atol=0.02)


def test_noise_is_fresh_for_every_acquisition_and_reproducible_per_seed():
    model = S.SpectralModel(CFG, seed=5)
    zero = (np.zeros((64, 1)), np.zeros((64, 1)))
    a = model.synthesize(*zero).astype(float) - model.base
    b = model.synthesize(*zero).astype(float) - model.base
    assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.01
    # A-scans within one acquisition do not repeat each other either
    assert abs(np.corrcoef(a[0], a[1])[0, 1]) < 0.1
    again = S.SpectralModel(CFG, seed=5)
    np.testing.assert_array_equal(again.synthesize(*zero).astype(float) - again.base, a)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
def test_numba_noise_equals_the_numpy_generator():
    model = S.SpectralModel(CFG, seed=6)
    key = model.next_noise_key()
    n = S._noise_numpy(key, 8, CFG.samples_per_ascan)
    acc = np.zeros((8, CFG.samples_per_ascan), dtype=np.float32)
    out = np.empty((8, CFG.samples_per_ascan), dtype=np.uint16)
    sigma = np.full(CFG.samples_per_ascan, 100.0, dtype=np.float32)
    base = np.full(CFG.samples_per_ascan, 2048.0, dtype=np.float32)
    S._quantize_numba(acc, model.env, base, sigma, np.uint64(key), model.top, out)
    np.testing.assert_array_equal(out, np.floor(2048 + 100 * n + 0.5).astype(np.uint16))
    assert abs(n.mean()) < 0.02 and n.std() == pytest.approx(1.0, abs=0.02)


def test_reflector_beyond_the_window_folds_back():
    """A mirror at 8.4 mm (1 mm beyond the 7.4 mm window) shows at 2·7.4 − 8.4 = 6.4 mm, as the
    digitizer's Nyquist limit dictates, attenuated by the receiver's low-pass and the roll-off.
    With a sweep linear in k and no dispersion the fold is exact; on the default (nonlinear k,
    dispersion) sweep the folded fringe's phase is conjugated and chirped in k, so its image
    smears, as on a rig without a k-clock (not asserted here: that is the calibration's side)."""
    cfg = psf.linear_sweep(CFG)
    model = S.SpectralModel(cfg, seed=7)
    proc = Processor(cfg)
    bg = model.base.astype(float)

    def profile(depth_mm: float) -> np.ndarray:
        raw = model.mirror(depth_mm, ascans=16)
        return np.abs(proc.complex_depth(raw, background=bg)).mean(axis=0)

    beyond, inside = profile(8.4), profile(6.4)
    peak = int(np.argmax(beyond[20:])) + 20
    assert peak * proc.pixel_mm == pytest.approx(2 * cfg.depth_window_mm - 8.4, abs=proc.pixel_mm)
    ratio = beyond[peak] / inside[int(np.argmax(inside[20:])) + 20]
    want = float(model.depth_factor(np.array(8.4)) / model.depth_factor(np.array(6.4)))
    assert ratio == pytest.approx(want, rel=0.1)
    assert 0.3 < want < 0.9  # neither erased nor untouched
