"""The resampler leaves no ghost: a mirror anywhere in the window shows nothing above −60 dB
(re its peak) outside its own PSF region (±psf.PSF_EXCLUSION_PX); and the PSF figures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from octbot.oct import config as oct_config
from octbot.oct import processing as P
from octbot.sim import psf

CFG = oct_config.default()
LINEAR_K = psf.linear_sweep(CFG)


@pytest.mark.parametrize("depth_mm", np.round(np.linspace(0.3, 7.1, 10), 2))
def test_no_ghost_above_minus_60_db_linear_k(depth_mm: float):
    # measured (issue 12): worst −67 dB (at 4.08 mm) with sinc8/4096; keys4/3072 gave −11 dB
    # at 5.59 mm
    level, where = psf.spur_db(psf.mirror_ascan(LINEAR_K, depth_mm))
    assert level < -60.0, (depth_mm, where)


@pytest.mark.parametrize("depth_mm", np.round(np.linspace(0.3, 6.2, 10), 2))
def test_no_ghost_above_minus_60_db_configured_k(depth_mm: float):
    # With the configured k (sample spacing +8 % at the sweep's end) fringes deeper than ≈6.2 mm
    # come within 0.05 cycles/sample of the raw Nyquist there, where no interpolator separates
    # them from their images (see processing.py, above TAPS): the test stops at 6.2 mm.
    # Measured: worst −74 dB to 6.2 mm (keys4/3072: −25 dB).
    level, where = psf.spur_db(psf.mirror_ascan(CFG, depth_mm))
    assert level < -60.0, (depth_mm, where)


def test_the_old_resampler_fails_the_ghost_test():
    """The test can fail: the previous 4-tap cubic on 3072 points leaves the z + 1.72 mm image."""
    cfg = dataclasses.replace(LINEAR_K, fft_length=3072)
    proc = P.Processor(psf.noise_free(cfg), resampler="keys4")
    level, where = psf.spur_db(psf.mirror_ascan(cfg, 4.83, proc))
    assert level > -30.0
    assert where * proc.pixel_mm == pytest.approx(4.83 + 1.72, abs=0.05)


def test_theoretical_psf_is_the_fwhm_of_the_amplitude():
    prof, um = P.theoretical_psf(CFG)
    assert um == pytest.approx(11.6, abs=0.1)  # Hann × Gaussian source, |X| (issue 12: 11.6 µm)
    assert P.fwhm(prof**2) * P.pixel_mm(CFG) * 1e3 / 16 == pytest.approx(8.3, abs=0.2)


@pytest.fixture(scope="module")
def table() -> dict:
    return psf.pipeline_psf_table(CFG)


def test_pipeline_rolloff_is_the_models(table: dict):
    """Through the pipeline the roll-off is the simulated physics' (the source's coherence ×
    the receiver's low-pass), and nothing else: the resampler and the FFT add no loss. The
    config's `sim_rolloff_6db_mm` is the source alone; the receiver takes the −6 dB point in."""
    for depth, db in table["peak_db_re_0p5mm"].items():
        assert db == pytest.approx(table["model_peak_db_re_0p5mm"][depth], abs=0.2), depth
    assert table["rolloff_6db_mm"] == pytest.approx(table["model_rolloff_6db_mm"], abs=0.1)
    assert table["model_rolloff_6db_mm"] < CFG.sim_rolloff_6db_mm  # the receiver's share


def test_pipeline_fwhm_is_the_theoretical_amplitude_fwhm(table: dict):
    _, theory_um = P.theoretical_psf(CFG)  # 11.59 µm
    for depth, um in table["fwhm_amplitude_um"].items():  # measured 11.59 µm at all four
        assert um == pytest.approx(theory_um, rel=0.02), depth


def test_the_old_resampler_fails_the_rolloff_test():
    old = psf.pipeline_psf_table(dataclasses.replace(CFG, fft_length=3072), resampler="keys4")
    new = psf.pipeline_psf_table(CFG)
    assert old["rolloff_6db_mm"] < new["rolloff_6db_mm"] - 0.4
