"""OCT calibration from a mirror: k-linearization, dispersion, and the depth scale.

k-linearization (phase extraction): a single reflector at optical depth z gives the fringe
cos(2·k_n·z + φ(k_n)) (Izatt & Choma 2008, eq. 2.8). Its analytic signal — the Hilbert transform,
done here as a band-pass around the mirror's peak in the Fourier domain, which also removes the DC
and the mirror image — has the unwrapped phase ψ(n) = 2·k_n·z + φ(k_n) + const. Two measurements at
depths z1 ≠ z2 (move the mirror or the reference arm between them) give
ψ2 − ψ1 = 2·(z2 − z1)·k_n: the dispersion and the constants cancel, leaving k_n up to scale and
offset. Normalized to [−1, 1] over the sweep this is κ(ν), fitted by a weighted polynomial of
degree `KLIN_DEGREE` (15). Why a polynomial: the processing resamples through κ(ν) given as
`[oct] klin_coeffs`, and one list of numbers is what a rig's config carries. Why degree 15: a
swept source's k(t) is not a cubic (a resonant filter's drive, ripple): on the simulated sweep
(3 ripple cycles) the fit's model error is 1.1 rad rms of fringe phase at 6 mm with a cubic,
0.03 rad at degree 11, 4e-4 rad at 15, below the measurement's noise; the fit is done in the
Chebyshev basis (well conditioned) and converted to ascending powers.

Dispersion (sharpness): with the new k-linearization, (c2, c3) of φ(κ) = c2·κ² + c3·κ³ are the ones
that make the image sharpest, measured by Σ|X|⁴ / (Σ|X|²)² (a peak that spreads over more pixels
scores lower): a coarse grid, then Nelder–Mead. This works on a mirror and on tissue alike.

Depth scale: the mirror's peak (located to ≈0.01 px in a zero-padded transform through the
calibrated processing) moves by Δp pixels when the mirror, or the reference arm, moves by a known
Δz: the depth per pixel is Δz/Δp (a least-squares line through all positions when there are more
than two). It is measured, not taken from depth_window_mm, so a sweep whose true k-span differs
from the nominal shows here (`depth_pixel_um` against `depth_pixel_um_nominal`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.fft
import scipy.optimize
from numpy.typing import NDArray

from octbot.oct import config as oct_config
from octbot.oct.config import OctConfig
from octbot.oct.processing import (
    Processor,
    RollingBackground,
    pixel_mm,
    raw_nu,
)

KLIN_DEGREE = 15  # the k-linearization polynomial's degree (why: the module's docstring)


def _check(raw: NDArray, cfg: OctConfig, name: str) -> NDArray[np.uint16]:
    if not isinstance(raw, np.ndarray) or raw.dtype != np.uint16:
        raise TypeError(f"{name}: mirror spectra must be a uint16 numpy array")
    if raw.ndim == 1:
        raw = raw[None, :]
    if raw.ndim != 2 or raw.shape[1] != cfg.samples_per_ascan:
        raise ValueError(
            f"{name}: mirror spectra must have shape (A-scans, {cfg.samples_per_ascan}), "
            f"got {raw.shape}"
        )
    return raw


def fringe_phase(
    raw: NDArray[np.uint16], band_bins: int = 200, *, degree: int = KLIN_DEGREE,
    window: int = 64, iterations: int = 3,
) -> tuple[NDArray, NDArray]:
    """Unwrapped phase ψ(n) of a single reflector's fringe and its envelope, from the A-scans'
    mean (the mirror is still, so averaging only reduces noise).

    A first estimate from the analytic signal (a band-pass around the peak) is good inside the
    sweep but wrong by up to ≈0.6 rad near its ends, where the band-pass rings (the fringe is not
    periodic over the sweep). It is refined by local least squares: with ψ0 a smooth fit of the
    estimate, the fringe x(m) ≈ Re(a_n·e^{iψ0(m)}) is solved for the complex a_n over a Hann
    window of `window` samples around each n — both the e^{+iψ0} and the e^{−iψ0} terms are in
    that model, so a window cut short by the sweep's end does not leak one into the other —
    and ψ = ψ0 + arg a_n. Measured on the simulated mirror: 0.001 rad rms, ≈0.01 rad at the ends."""
    x = raw.astype(np.float64).mean(axis=0)
    n = x.size
    spec = np.fft.fft(x - x.mean())
    lo_cut = 8  # leave the DC residue and the slow reference-spectrum shape out of the search
    peak = lo_cut + int(np.argmax(np.abs(spec[lo_cut : n // 2])))
    keep = np.zeros(n)
    lo, hi = max(1, peak - band_bins), min(n // 2, peak + band_bins + 1)
    keep[lo:hi] = 1.0
    analytic = np.fft.ifft(spec * keep)
    psi, env = np.unwrap(np.angle(analytic)), np.abs(analytic)
    x = x - _slow_part(x)
    nu = raw_nu(n)
    ker = np.hanning(window + 2)[1:-1]

    def smooth(v: NDArray) -> NDArray:
        return np.convolve(v, ker, mode="same")

    for _ in range(iterations):
        cheb = np.polynomial.chebyshev.chebfit(nu, psi, degree, w=env / env.max())
        psi0 = np.polynomial.chebyshev.chebval(nu, cheb)
        c, s = np.cos(psi0), np.sin(psi0)
        scc, sss, scs = smooth(c * c), smooth(s * s), smooth(c * s)
        bc, bs = smooth(x * c), -smooth(x * s)
        det = scc * sss - scs * scs
        a = ((sss * bc + scs * bs) + 1j * (scs * bc + scc * bs)) / det
        psi, env = psi0 + np.unwrap(np.angle(a)), np.abs(a)
    return psi, env


def _slow_part(x: NDArray) -> NDArray:
    """The spectrum's slow part (the DC, the reference spectrum's shape): a low-pass over ±8 depth
    bins, below any mirror's fringe."""
    spec = np.fft.rfft(x)
    spec[9:] = 0
    return np.fft.irfft(spec, n=x.size)


def klin_from_mirrors(
    raw_a: NDArray[np.uint16], raw_b: NDArray[np.uint16], degree: int = KLIN_DEGREE
) -> tuple[tuple[float, ...], float]:
    """k-linearization polynomial κ(ν) (ascending coefficients, κ(±1) = ±1) from two mirror
    measurements at different depths, and the rms residual of the fit in radians of the measured
    phase difference ψb − ψa (its noise plus what the polynomial cannot follow)."""
    psi_a, env_a = fringe_phase(raw_a)
    psi_b, env_b = fringe_phase(raw_b)
    dpsi = psi_b - psi_a
    nu = raw_nu(dpsi.size)
    weight = np.sqrt(env_a * env_b)
    weight /= weight.max()
    good = weight > 0.05  # the sweep's faint ends carry little phase information
    cheb = np.polynomial.chebyshev.chebfit(nu[good], dpsi[good], degree, w=weight[good])
    lo = np.polynomial.chebyshev.chebval(-1.0, cheb)
    hi = np.polynomial.chebyshev.chebval(1.0, cheb)
    if abs(hi - lo) < 1.0:  # rad: any real displacement gives 2·Δz·Δk ≫ 1 (≈ 1200 rad per mm)
        raise ValueError("the two mirror measurements are at the same depth: move the mirror")
    fit = np.polynomial.chebyshev.chebval(nu, cheb)
    resid = float(np.sqrt(np.average((fit - dpsi)[good] ** 2, weights=weight[good])))
    # normalize so that κ(−1) = −1, κ(1) = +1 (sign included: the sweep direction is found here)
    coef = np.polynomial.chebyshev.cheb2poly(cheb) * (2.0 / (hi - lo))
    coef[0] += -1.0 - np.polynomial.polynomial.polyval(-1.0, coef)
    return tuple(float(c) for c in coef), resid


def sharpness(depth_profile: NDArray) -> float:
    """Σ|X|⁴ / (Σ|X|²)² over each A-scan, averaged: high for sharp peaks."""
    p = np.abs(depth_profile) ** 2
    num = (p**2).sum(axis=-1)
    den = p.sum(axis=-1) ** 2
    return float(np.mean(num / np.maximum(den, 1e-30)))


def dispersion_by_sharpness(
    raw: NDArray[np.uint16],
    cfg: OctConfig,
    klin_coeffs: tuple[float, ...],
    *,
    c2_range_rad: tuple[float, float] = (-60.0, 60.0),
    c3_range_rad: tuple[float, float] = (-30.0, 30.0),
    grid: int = 25,
    background: NDArray | None = None,
    average: bool = False,
) -> tuple[float, float, float, float]:
    """(c2, c3, sharpness, sharpness without compensation) maximizing the sharpness of `raw`
    (A-scans of a mirror or tissue).
    `average`: the A-scans see the same still reflector (a mirror): average their spectra first
    (coherently), which removes noise and makes each trial one FFT."""
    proc = Processor(cfg, klin_coeffs=klin_coeffs, dispersion_rad=(0.0, 0.0), use_numba=False)
    bg = RollingBackground.block_median(raw) if background is None else background
    # The linearized, windowed spectra without dispersion compensation; each trial (c2, c3) is a
    # multiplication by e^{−iφ} and an FFT of a few A-scans.
    if raw.shape[0] > 32:
        raw = raw[:: raw.shape[0] // 32]
    spec = proc.spectra(raw, background=bg).astype(np.complex128)
    if average:
        spec = spec.mean(axis=0, keepdims=True)
    kappa = np.linspace(-1.0, 1.0, cfg.fft_length)
    k2, k3 = kappa**2, kappa**3
    # 4× zero-padding: on the bare pixel grid the score depends on where the peak falls between
    # pixels, and the cubic term moves the peak (group delay), which would bias c3
    pad = 4
    pixels = cfg.depth_pixels * pad

    def score(c: NDArray) -> float:
        phase = np.exp(-1j * (c[0] * k2 + c[1] * k3))
        x = scipy.fft.fft(spec * phase, n=cfg.fft_length * pad, axis=-1)
        return -sharpness(x[..., 8 * pad : pixels])  # skip residual DC

    best = (np.inf, 0.0, 0.0)
    for c2 in np.linspace(*c2_range_rad, grid):
        for c3 in np.linspace(*c3_range_rad, grid):
            s = score(np.array([c2, c3]))
            if s < best[0]:
                best = (s, c2, c3)
    step2 = (c2_range_rad[1] - c2_range_rad[0]) / (grid - 1)
    step3 = (c3_range_rad[1] - c3_range_rad[0]) / (grid - 1)
    x0 = np.array(best[1:])
    simplex = np.array([x0, x0 + np.array([step2, 0.0]), x0 + np.array([0.0, step3])])
    res = scipy.optimize.minimize(
        score, x0, method="Nelder-Mead",
        options={"initial_simplex": simplex, "xatol": 0.01, "fatol": 1e-9, "maxiter": 400},
    )
    return float(res.x[0]), float(res.x[1]), float(-res.fun), -score(np.zeros(2))


def _mirror_background(cfg: OctConfig, raw: NDArray[np.uint16]) -> NDArray[np.float64]:
    """A mirror's fringe is the same in every A-scan, so neither a mean nor a median over A-scans
    isolates the background; take the spectrum's slow part instead, leaving the fringe intact."""
    return _slow_part(raw.astype(np.float64).mean(axis=0))


def peak_pixel(
    raw: NDArray[np.uint16], cfg: OctConfig, klin_coeffs: tuple[float, ...],
    dispersion_rad: tuple[float, float], *, pad: int = 8,
) -> float:
    """A mirror's peak position (fractional pixel) through the processing with this calibration:
    the A-scans' mean |X| on a `pad`× zero-padded transform, refined by a parabola through the
    log of the three samples at the top (a Gaussian-like peak: exact for a Gaussian)."""
    proc = Processor(cfg, klin_coeffs=klin_coeffs, dispersion_rad=dispersion_rad,
                     use_numba=False)
    spec = proc.spectra(raw, background=_mirror_background(cfg, raw)).astype(np.complex128)
    mag = np.abs(scipy.fft.fft(spec, n=cfg.fft_length * pad, axis=-1)).mean(axis=0)
    mag = mag[: cfg.depth_pixels * pad]
    lo = 8 * pad  # past the residual DC
    i = lo + int(np.argmax(mag[lo:-1]))
    y0, y1, y2 = np.log(mag[i - 1 : i + 2])
    den = y0 - 2 * y1 + y2
    off = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    return (i + off) / pad


def calibrate_oct(
    spectra: Sequence[NDArray[np.uint16]],
    *,
    positions_mm: Sequence[float],
    cfg: OctConfig | None = None,
    degree: int = KLIN_DEGREE,
    source: str = "measured mirror",
) -> dict[str, Any]:
    """Calibrate k-linearization, dispersion and the depth scale.

    `spectra`: two or more raw mirror measurements (each (A-scans, samples) uint16), the mirror or
    the reference arm moved between them; `positions_mm`: where each was taken, in mm of optical
    path (air) away from the zero delay, relative to any origin (the stage's readings): their
    differences are the known displacements. On the simulated rig `octbot.sim.spectra.
    mirror_pair` makes them. The first and the last measurement give the k-linearization.

    Returns the config keys to write into `[oct]` (`klin_coeffs`: κ(ν), dimensionless;
    `dispersion_c2_rad`, `dispersion_c3_rad`) plus what was measured: `depth_pixel_um` (depth per
    pixel from the displacements) beside `depth_pixel_um_nominal` (from depth_window_mm),
    `mirror_pixels` (each measurement's peak), `depth_scale_residual_um` (rms of the peaks about
    the fitted line; 0 with two positions), `klin_fit_residual_rad`, `klin_degree`, `sharpness`,
    `sharpness_uncompensated`, and `source` (where the spectra came from)."""
    cfg = cfg or oct_config.default()
    if len(spectra) < 2:
        raise ValueError("calibrate_oct needs two mirror measurements at different depths")
    if len(positions_mm) != len(spectra):
        raise ValueError(
            f"{len(spectra)} mirror measurements but {len(positions_mm)} positions: give each "
            "measurement's mirror (or reference-arm) position"
        )
    raws = [_check(r, cfg, f"measurement {i + 1}") for i, r in enumerate(spectra)]
    pos = np.asarray(positions_mm, dtype=float)
    if not np.all(np.isfinite(pos)) or np.ptp(pos) <= 0:
        raise ValueError("the mirror positions must be finite and not all the same")
    klin, resid = klin_from_mirrors(raws[0], raws[-1], degree)
    scores = []
    for raw in (raws[0], raws[-1]):
        bg = _mirror_background(cfg, raw)
        scores.append(dispersion_by_sharpness(raw, cfg, klin, background=bg, average=True))
    c2 = float(np.mean([s[0] for s in scores]))
    c3 = float(np.mean([s[1] for s in scores]))
    sharp = float(np.mean([s[2] for s in scores]))
    flat = float(np.mean([s[3] for s in scores]))
    peaks = np.array([peak_pixel(r, cfg, klin, (c2, c3)) for r in raws])
    slope, icpt = np.polyfit(pos, peaks, 1)  # pixels per mm
    if slope <= 0:
        raise ValueError(
            "the mirror's peak moves toward the zero delay as the positions increase: give the "
            "positions as distances away from the zero delay"
        )
    um_per_px = 1e3 / slope
    line_resid = peaks - (icpt + slope * pos)
    return {
        "klin_coeffs": list(klin),
        "dispersion_c2_rad": c2,
        "dispersion_c3_rad": c3,
        "depth_pixel_um": float(um_per_px),
        "depth_pixel_um_nominal": pixel_mm(cfg) * 1e3,
        "mirror_pixels": [float(p) for p in peaks],
        "depth_scale_residual_um": float(np.sqrt(np.mean(line_resid**2)) * um_per_px),
        "klin_fit_residual_rad": resid,
        "klin_degree": degree,
        "sharpness": sharp,
        "sharpness_uncompensated": flat,
        "source": source,
    }
