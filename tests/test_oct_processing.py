"""Processing: depth placement, axial resolution after dispersion compensation, the display LUT,
the numba/numpy equivalence, and clear errors for wrong inputs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from octbot.oct import config as oct_config
from octbot.oct import processing as P
from octbot.sim.spectra import SpectralModel

CFG = oct_config.default()


@pytest.fixture(scope="module")
def model() -> SpectralModel:
    return SpectralModel(CFG, seed=11)


def _psf_fwhm_um(proc: P.Processor, raw: np.ndarray, bg: np.ndarray) -> float:
    """FWHM of the reflector's peak |X| (amplitude, as theoretical_psf) from a 16× zero-padded
    FFT of the prepared spectrum."""
    spec = proc.spectra(raw, background=bg).mean(axis=0)
    over = 16
    profile = np.abs(np.fft.fft(spec, CFG.fft_length * over)[: CFG.depth_pixels * over])
    profile[: 8 * over] = 0  # residual DC
    return P.fwhm(profile) * proc.pixel_mm * 1e3 / over


@pytest.mark.parametrize("depth_mm", [0.35, 1.0, 2.71, 4.4, 6.2])
def test_reflector_lands_within_one_pixel_of_its_depth(model: SpectralModel, depth_mm: float):
    proc = P.Processor(CFG)
    raw = model.mirror(depth_mm, ascans=16)
    image = proc.bscan(raw, background=model.base.astype(float))
    peak_px = np.argmax(image.astype(float).mean(axis=0)[8:]) + 8
    assert abs(peak_px * proc.pixel_mm - depth_mm) <= proc.pixel_mm
    # the complex A-scan agrees with sub-pixel interpolation too
    x = np.abs(proc.complex_depth(raw, background=model.base.astype(float))).mean(axis=0)
    i = int(np.argmax(x[8:])) + 8
    a, b, c = np.log(x[i - 1 : i + 2])
    sub = i + 0.5 * (a - c) / (a - 2 * b + c)
    assert abs(sub * proc.pixel_mm - depth_mm) < 0.35 * proc.pixel_mm


def test_pixel_size_matches_spec():
    # SPEC §1: 1376 px over 7.4 mm ≈ 5.4 µm/px
    assert P.pixel_mm(CFG) * CFG.depth_pixels == pytest.approx(7.4, rel=1e-3)


def test_dispersion_compensation_restores_axial_resolution(model: SpectralModel):
    _, theory_um = P.theoretical_psf(CFG)
    assert 7.0 < theory_um < 13.0  # SPEC §1: ≈10 µm axial resolution
    raw = model.mirror(2.0, ascans=16)
    bg = model.base.astype(float)
    compensated = _psf_fwhm_um(P.Processor(CFG), raw, bg)
    assert compensated <= 1.1 * theory_um  # measured 1.000× (|X|, sinc8/4096); was 1.5×
    # without compensation the simulated mismatch blurs the peak well beyond that
    raw_fwhm = _psf_fwhm_um(P.Processor(CFG, dispersion_rad=(0.0, 0.0)), raw, bg)
    assert raw_fwhm > 3 * theory_um
    # nor does a wrong k-linearization pass
    wrong = P.Processor(CFG, klin_coeffs=(0.0, 1.0))
    assert _psf_fwhm_um(wrong, raw, bg) > 1.5 * theory_um


def test_amplitude_is_half_the_fringe_counts(model: SpectralModel):
    """A fringe of amplitude A counts reads ≈A/2 (scaled by the spectrum's mean envelope)."""
    proc = P.Processor(CFG)
    depth = 1.5
    raw = model.mirror(depth, ascans=32)
    x = np.abs(proc.complex_depth(raw, background=model.base.astype(float))).mean(axis=0)
    amp = CFG.sim_counts_unit_reflectance * math.sqrt(CFG.sim_mirror_reflectance)
    amp *= float(model.depth_factor(np.array(depth)))
    w = P.window_values(CFG.window, CFG.fft_length)
    kappa = P.linear_kappa(CFG.fft_length)
    env = np.exp(-4 * math.log(2) * (kappa * CFG.sweep_k_span_per_mm / 2
                                     / CFG.source_fwhm_k_per_mm) ** 2)
    expected = amp / 2 * (w * env).sum() / w.sum()
    assert x.max() == pytest.approx(expected, rel=0.05)


def test_background_subtraction_removes_fixed_pattern():
    cfg = dataclasses.replace(CFG, sim_fixed_pattern_counts=40.0)
    model = SpectralModel(cfg, seed=2)
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.5, 6.0, size=(256, 1))  # scattered reflectors: they average out
    raw = model.synthesize(depth, np.full((256, 1), 30.0))
    proc = P.Processor(cfg)
    line = round(cfg.sim_fixed_pattern_depth_mm / proc.pixel_mm)
    with_bg = proc.bscan(raw).astype(float)
    without = proc.bscan(raw, background=np.full(cfg.samples_per_ascan, cfg.sim_offset_counts))
    noise = np.median(with_bg[:, 20:])
    assert np.median(without[:, line - 1 : line + 2]) > noise + 60
    assert np.median(with_bg[:, line - 1 : line + 2]) < noise + 15


def test_db_lut_maps_power_to_the_documented_range():
    lut = P.db_lut(CFG.display_min_db, CFG.display_max_db)
    for db in (-40.0, -25.0, 0.0, 10.0, 45.0, 60.0):
        power = np.array([10 ** (db / 10)], dtype=np.float32)
        got = int(lut[power.view(np.uint32)[0] >> P.LUT_SHIFT])
        span = CFG.display_max_db - CFG.display_min_db  # the configured range (was 70 dB)
        want = np.clip(round((db - CFG.display_min_db) * 255 / span), 0, 255)
        assert abs(got - want) <= 1
    assert lut[0] == 0
    assert P.u8_to_db(255, CFG) == pytest.approx(CFG.display_max_db)


@pytest.mark.skipif(not P.HAVE_NUMBA, reason="numba not installed")
@pytest.mark.parametrize("resampler", P.RESAMPLERS)  # the 8-tap kernel and the any-tap one
def test_numba_and_numpy_paths_agree(model: SpectralModel, resampler: str):
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.2, 7.0, size=(40, 3))
    raw = model.synthesize(depth, rng.uniform(1, 200, size=(40, 3)))
    bg = model.base.astype(float)
    fast = P.Processor(CFG, use_numba=True, resampler=resampler).bscan(raw, background=bg)
    slow = P.Processor(CFG, use_numba=False, resampler=resampler).bscan(raw, background=bg)
    assert np.mean(fast != slow) < 1e-3
    assert np.max(np.abs(fast.astype(int) - slow.astype(int))) <= 1


@pytest.mark.skipif(not P.HAVE_NUMBA, reason="numba not installed")
@pytest.mark.parametrize("resampler", P.RESAMPLERS)
def test_bscan_gather_is_the_spectra_that_the_psf_tests_measure(model: SpectralModel,
                                                                 resampler: str):
    """The B-scan path's gather (transposed layout, real taps, then window·dispersion) gives the
    spectra that `spectra()` (the path of tests/test_oct_psf.py's ghost and roll-off figures)
    gives, to float32 rounding: those figures hold for the images the engine makes."""
    rng = np.random.default_rng(5)
    raw = model.synthesize(rng.uniform(0.2, 7.0, size=(32, 3)), rng.uniform(1, 200, size=(32, 3)))
    bg = model.base.astype(float)
    proc = P.Processor(CFG, resampler=resampler)
    ref = proc.spectra(raw, background=bg)  # also sets the background term
    got = proc.fft.empty((CFG.fft_length, 32))
    proc.prepare_t(raw, 0, 32, got)
    scale = np.abs(ref).max()
    # measured 1.4e-6 of the peak (summation order, float32); one tap's weight dropped: 0.05
    np.testing.assert_allclose(got.T, ref, rtol=0, atol=1e-5 * scale)


def test_block_size_does_not_change_the_result(model: SpectralModel):
    raw = model.mirror(3.0, ascans=70)
    bg = model.base.astype(float)
    a = P.Processor(dataclasses.replace(CFG, block_ascans=7)).bscan(raw, background=bg)
    b = P.Processor(dataclasses.replace(CFG, block_ascans=64)).bscan(raw, background=bg)
    np.testing.assert_array_equal(a, b)


def test_wrong_inputs_give_clear_errors():
    proc = P.Processor(CFG)
    good = np.full((4, CFG.samples_per_ascan), 2048, dtype=np.uint16)
    with pytest.raises(TypeError, match="uint16"):
        proc.bscan(good.astype(np.float32))
    with pytest.raises(ValueError, match=r"shape \(A-scans, 2752\)"):
        proc.bscan(good[:, :2000])
    with pytest.raises(ValueError, match="shape"):
        proc.bscan(good[0])
    with pytest.raises(TypeError, match="numpy array"):
        proc.bscan(good.tolist())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="out must be"):
        proc.bscan(good, np.empty((4, 100), dtype=np.uint8))
    with pytest.raises(ValueError, match="out must be"):
        proc.bscan(good, np.empty((4, CFG.depth_pixels), dtype=np.float32))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="background must have shape"):
        proc.bscan(good, background=np.zeros(10))
    with pytest.raises(ValueError, match="not monotonic"):
        P.Processor(CFG, klin_coeffs=(0.0, 0.2, 0.0, 0.9 * -1))
    with pytest.raises(ValueError, match="unknown window"):
        P.window_values("kaiser", 16)
    with pytest.raises(ValueError, match="depth_pixels"):
        dataclasses.replace(oct_config.default(), fft_length=2048)


def test_rolling_background_forgets_old_bscans():
    bg = P.RollingBackground(8, bscans=2)
    for level in (100, 200, 300):
        out = bg.update(np.full((10, 8), level, dtype=np.uint16))
    np.testing.assert_allclose(out, 250.0)  # the last two only
    bg.reset()
    assert bg.mean() is None
