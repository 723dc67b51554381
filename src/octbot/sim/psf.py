"""Axial point-spread and sensitivity roll-off, measured through the real `Processor` on simulated
mirrors (`octbot.sim.spectra.SpectralModel.mirror`), and the resampler's spur (ghost) level.

All figures are from noise-free simulations (`SpectralModel(noise=False)`, no sweep jitter; the
12-bit rounding remains), the complex A-scans averaged coherently over the mirror's A-scans,
background = the simulator's exact background: what is left is the processing's own doing.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import OctConfig
from octbot.oct.processing import Processor, fwhm
from octbot.sim.spectra import SpectralModel

SKIP_PX = 8  # residual DC at the top of the window (as metrics.SKIP_PX, with margin)
# The mirror's own PSF region: ±12 px = ±65 µm ≈ ±5.6 FWHM(|X|); the Hann × Gaussian PSF's
# sidelobes are below −75 dB beyond it (theoretical_psf).
PSF_EXCLUSION_PX = 12
PSF_DEPTHS_MM = (0.5, 2.0, 4.0, 6.0)
ROLLOFF_DEPTHS_MM = tuple(np.round(np.arange(0.5, 7.01, 0.5), 2))


def linear_sweep(cfg: OctConfig) -> OctConfig:
    """A sweep exactly linear in k with no dispersion mismatch, processed as such: the
    resampler's own images, with nothing else to blur them."""
    return dataclasses.replace(
        cfg, sim_klin_coeffs=(0.0, 1.0), sim_klin_drive_rad=0.0, sim_klin_ripple_samples=0.0,
        sim_klin_span_ratio=1.0, sim_dispersion_c2_rad=0.0, sim_dispersion_c3_rad=0.0,
        klin_coeffs=(0.0, 1.0), dispersion_c2_rad=0.0, dispersion_c3_rad=0.0,
    )


def noise_free(cfg: OctConfig) -> OctConfig:
    """The config without sweep-to-sweep jitter (the noise itself goes with `noise=False`)."""
    return dataclasses.replace(cfg, sim_klin_jitter_samples=0.0)


def mirror_ascan(cfg: OctConfig, depth_mm: float, proc: Processor | None = None,
                 ascans: int = 16, seed: int = 3) -> NDArray[np.complex128]:
    """The coherent mean complex A-scan (depth_pixels) of a noise-free simulated mirror."""
    c = noise_free(cfg)
    model = SpectralModel(c, seed=seed, noise=False)
    proc = proc or Processor(c)
    raw = model.mirror(depth_mm, ascans=ascans)
    return proc.complex_depth(raw, background=model.base.astype(float)).astype(
        np.complex128).mean(axis=0)


def spur_db(x: NDArray, exclusion_px: int = PSF_EXCLUSION_PX) -> tuple[float, int]:
    """The highest level (dB re the peak of |x|) outside the peak's ±exclusion_px and the first
    SKIP_PX pixels, and where (pixel)."""
    db = 20 * np.log10(np.abs(x) + 1e-30)
    i = int(np.argmax(db[SKIP_PX:])) + SKIP_PX
    mask = np.ones(len(db), bool)
    mask[:SKIP_PX] = False
    mask[max(0, i - exclusion_px): i + exclusion_px + 1] = False
    j = int(np.argmax(np.where(mask, db, -np.inf)))
    return float(db[j] - db[i]), j


def oversampled_profile(proc: Processor, cfg: OctConfig, depth_mm: float,
                        over: int = 16) -> NDArray[np.float64]:
    """|X| of a noise-free mirror on a grid `over`× finer than the pixels (zero-padded FFT of the
    processor's own prepared spectra), so that peak and width carry no scalloping (a Hann
    window's peak between two bins reads 1.4 dB low)."""
    c = noise_free(cfg)
    model = SpectralModel(c, seed=3, noise=False)
    raw = model.mirror(depth_mm, ascans=8)
    spec = proc.spectra(raw, background=model.base.astype(float)).astype(np.complex128)
    profile = np.abs(np.fft.fft(spec.mean(axis=0), proc.points * over)[: proc.pixels * over])
    profile[: SKIP_PX * over] = 0
    return profile


def pipeline_psf_table(cfg: OctConfig, resampler: str = "sinc8") -> dict:
    """Through the real Processor (with `resampler`): the mirror's peak |X| (oversampled) vs
    depth (dB re 0.5 mm); the mean slope (dB/mm, least squares over 0.5–7 mm); the −6 dB depth
    (re zero delay, where the measured curve, referred to z = 0 by the model's own 0.5 mm loss,
    crosses −6.02 dB; linear in dB between the 0.5 mm steps); the same from the simulator's model
    (the source's coherence roll-off × the balanced receiver's low-pass at the fringe frequency:
    `SpectralModel.depth_factor`) beside the config's source-alone figure; the FWHM of |X| (µm,
    air) at 0.5 / 2 / 4 / 6 mm."""
    proc = Processor(noise_free(cfg), resampler=resampler)
    depths = np.array(ROLLOFF_DEPTHS_MM, dtype=float)
    peaks = np.array([20 * math.log10(oversampled_profile(proc, cfg, d).max()) for d in depths])
    rel = peaks - peaks[0]
    slope = float(np.polyfit(depths, rel, 1)[0])
    model = SpectralModel(noise_free(cfg), noise=False)
    model_db = 20 * np.log10(model.depth_factor(depths))
    fine = np.linspace(0.0, 2 * depths[-1], 2001)
    model_fine_db = 20 * np.log10(model.depth_factor(fine))
    z6 = _crossing_mm(depths, rel + model_db[0], -6.02)
    return {
        "fft_length": cfg.fft_length,
        "resampler": proc.resampler,
        "peak_db_re_0p5mm": {
            f"{d:g}": round(float(r), 2) for d, r in zip(depths, rel, strict=True)
        },
        "model_peak_db_re_0p5mm": {
            f"{d:g}": round(float(r - model_db[0]), 2) for d, r in zip(depths, model_db,
                                                                        strict=True)
        },
        "rolloff_db_per_mm": round(slope, 3),
        "rolloff_6db_mm": round(z6, 2),
        "model_rolloff_6db_mm": round(_crossing_mm(fine, model_fine_db, -6.02), 2),
        "config_source_rolloff_6db_mm": cfg.sim_rolloff_6db_mm,
        "fwhm_amplitude_um": {
            f"{d:g}": round(fwhm(oversampled_profile(proc, cfg, d)) * proc.pixel_mm * 1e3 / 16, 2)
            for d in PSF_DEPTHS_MM
        },
    }


def _crossing_mm(depths: NDArray, db: NDArray, level_db: float) -> float:
    """The first depth where `db` (falling) reaches `level_db`, linear between the samples;
    inf when it never does."""
    below = np.nonzero(db <= level_db)[0]
    if below.size == 0:
        return math.inf
    j = int(below[0])
    if j == 0:
        return float(depths[0])
    return float(np.interp(level_db, [db[j], db[j - 1]], [depths[j], depths[j - 1]]))


