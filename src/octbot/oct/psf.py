"""Axial point-spread and sensitivity roll-off measured through the real `Processor` on simulated
mirrors (`octbot.sim.spectra.SpectralModel.mirror`), and the resampler's spur (ghost) level.

All figures are from noise-free simulations (`sim_detector_noise_counts` = `sim_shot_noise_counts`
= 0; 12-bit rounding remains), the complex A-scans averaged coherently over the mirror's A-scans,
background = the simulator's exact background: what is left is the processing's own doing.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import OctConfig
from octbot.oct.processing import Processor, fwhm

SKIP_PX = 8  # residual DC at the top of the window (as metrics.SKIP_PX, with margin)
# The mirror's own PSF region: ±12 px = ±65 µm ≈ ±5.6 FWHM(|X|); the Hann × Gaussian PSF's
# sidelobes are below −75 dB beyond it (theoretical_psf).
PSF_EXCLUSION_PX = 12
PSF_DEPTHS_MM = (0.5, 2.0, 4.0, 6.0)
ROLLOFF_DEPTHS_MM = tuple(np.round(np.arange(0.5, 7.01, 0.5), 2))


def noise_free(cfg: OctConfig) -> OctConfig:
    return dataclasses.replace(cfg, sim_detector_noise_counts=0.0, sim_shot_noise_counts=0.0)


def mirror_ascan(cfg: OctConfig, depth_mm: float, proc: Processor | None = None,
                 ascans: int = 16, seed: int = 3) -> NDArray[np.complex128]:
    """The coherent mean complex A-scan (depth_pixels) of a noise-free simulated mirror."""
    from octbot.sim.spectra import SpectralModel  # sim imports processing: import here

    c = noise_free(cfg)
    model = SpectralModel(c, seed=seed)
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
    from octbot.sim.spectra import SpectralModel

    c = noise_free(cfg)
    model = SpectralModel(c, seed=3)
    raw = model.mirror(depth_mm, ascans=8)
    spec = proc.spectra(raw, background=model.base.astype(float)).astype(np.complex128)
    profile = np.abs(np.fft.fft(spec.mean(axis=0), proc.points * over)[: proc.pixels * over])
    profile[: SKIP_PX * over] = 0
    return profile


def pipeline_psf_table(cfg: OctConfig, resampler: str = "sinc8") -> dict:
    """Through the real Processor (with `resampler`): the mirror's peak |X| (oversampled) vs
    depth (dB re 0.5 mm); the mean slope (dB/mm, least squares over 0.5–7 mm); the −6 dB depth z6
    from a fit of the config's roll-off model (amplitude 2^−(z/z6)², i.e. dB(z) − dB(0.5) =
    −6.02·(z² − 0.25)/z6²); the FWHM of |X| (µm, air) at 0.5 / 2 / 4 / 6 mm."""
    proc = Processor(noise_free(cfg), resampler=resampler)
    depths = np.array(ROLLOFF_DEPTHS_MM, dtype=float)
    peaks = np.array([20 * math.log10(oversampled_profile(proc, cfg, d).max()) for d in depths])
    rel = peaks - peaks[0]
    slope = float(np.polyfit(depths, rel, 1)[0])
    # Gaussian roll-off: amplitude 2^{-(z/z6)^2}·... with −6.02 dB at z6: dB(z) = −6.02·(z/z6)²
    zz = depths**2 - depths[0] ** 2
    a = float(np.sum(zz * rel) / np.sum(zz * zz))  # dB per mm²
    z6 = math.sqrt(-20 * math.log10(0.5) / -a) if a < 0 else math.inf
    return {
        "fft_length": cfg.fft_length,
        "resampler": proc.resampler,
        "peak_db_re_0p5mm": {
            f"{d:g}": round(float(r), 2) for d, r in zip(depths, rel, strict=True)
        },
        "rolloff_db_per_mm": round(slope, 3),
        "rolloff_6db_mm": round(z6, 2),
        "config_rolloff_6db_mm": cfg.sim_rolloff_6db_mm,
        "fwhm_amplitude_um": {
            f"{d:g}": round(fwhm(oversampled_profile(proc, cfg, d)) * proc.pixel_mm * 1e3 / 16, 2)
            for d in PSF_DEPTHS_MM
        },
    }
