"""Raw spectra → B-scans: background subtraction, k-linearization, dispersion compensation, window,
FFT, log magnitude, uint8.

The signal model that this undoes (Izatt & Choma, "Theory of Optical Coherence Tomography", in
Drexler & Fujimoto (eds.), Optical Coherence Tomography, 2008, eq. 2.8): the detected spectrum of a
sample with reflectors of reflectivity R_n at optical depths z_n is

    I(k) = S(k)·[R_R + Σ R_n]  +  2·S(k)·Σ √(R_R·R_n)·cos(2k·z_n + φ(k))  +  (autocorrelation)

and its Fourier transform over a *linear* k grid is a set of peaks at z_n. The digitizer samples
uniformly in time, not in k, so each raw sample n has a wavenumber κ(n) (normalized to [−1, 1] over
the sweep, from calibration); φ(k) is the sample/reference dispersion mismatch,
φ(κ) = c2·κ² + c3·κ³.

Pipeline per block of A-scans (all in float32/complex64, fused where it pays):

1. background: the rolling average of the last `background_bscans` B-scans' median spectra removes
   the DC terms S(k)·(R_R + ΣR_n) and fixed-pattern fringes (`RollingBackground`);
2. one fused gather (numba): 8-tap Kaiser-windowed-sinc interpolation from raw samples onto the
   linear-k grid (`fft_length` = 4096 points over the same k-span; why: above TAPS), minus the
   resampled background, times the window and
   e^{−iφ(κ)} and 1/Σwindow (so that a fringe of amplitude A reads A/2 in the A-scan);
3. complex FFT (`octbot.oct.fft`: pyFFTW planned at start-up, else scipy.fft), written as rows;
   keep the first `depth_pixels` bins: the positive
   depths, where the dispersion is compensated (the mirror side carries 2φ and is discarded);
4. |X|² → dB → uint8 in one lookup: the float32's top 18 bits (exponent + 10 mantissa bits) index
   a 256 KiB table, exact to 0.004 dB, no logarithm evaluated per pixel.

Without numba the same steps run in numpy (≈5× slower), with identical results to float rounding.
"""

from __future__ import annotations

import math
import os
import threading
from collections import deque

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import OctConfig
from octbot.oct.fft import Fft

try:  # numba is optional: the numpy path is the reference and the fallback
    if os.environ.get("OCTBOT_NO_NUMBA"):
        raise ImportError("disabled by OCTBOT_NO_NUMBA")
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None
    HAVE_NUMBA = False

LUT_SHIFT = 13  # float32 bits >> 13 keeps sign (0), 8 exponent and 10 mantissa bits
LUT_SIZE = 1 << (32 - LUT_SHIFT - 1)  # positive floats only: 2^18 entries


# --------------------------------------------------------------------------- calibration tables
def raw_nu(samples: int) -> NDArray[np.float64]:
    """The normalized raw sample coordinate ν = 2n/(N−1) − 1 ∈ [−1, 1]."""
    return np.linspace(-1.0, 1.0, samples)


def kappa_of_raw(coeffs: tuple[float, ...] | NDArray[np.float64], samples: int) -> NDArray:
    """Normalized wavenumber κ of each raw sample from the k-linearization polynomial κ(ν)
    (ascending powers of ν)."""
    return np.polynomial.polynomial.polyval(raw_nu(samples), np.asarray(coeffs, dtype=float))


def linear_kappa(points: int) -> NDArray[np.float64]:
    """The linear-k grid the FFT runs on, in the same normalized units: κ' ∈ [−1, 1]."""
    return np.linspace(-1.0, 1.0, points)


# The resampler: an 8-tap Kaiser-windowed sinc onto a 4096-point linear-k grid.
#
# Why (measured with `sim.psf.mirror_ascan` / `spur_db`, as tests/test_oct_psf.py does):
# interpolating the raw samples (2752, spanning the window's 2·7.4 mm of depth period) onto M
# linear-k points leaves images of each fringe at raw frequency 1 − f; on the M grid they land at z
# + (M − 2752)·pixel (and, chirped by the k-nonlinearity, ±≈1.2 mm about it). With M = 3072 that is
# z + 1.72 mm, inside the window; Keys' cubic (4 taps) leaves them at −11 dB (linear k) / −25 dB
# (the configured k) re the mirror, and its passband costs 5.1 dB at 7.1 mm (the roll-off error of
# the issue). With M = 4096 they land at z + 7.23 mm, outside the window for z > 0.2 mm, so the
# kernel needs no sharp stopband — only a flat passband to f = 0.5 and a stopband above f ≈ 0.9
# (the images of shallow mirrors): 8 Kaiser-sinc taps with cutoff 0.7 cycles/sample, β = 6.
# Worst spur, mirror at 10 depths 0.3–7.1 mm, outside ±12 px (psf.PSF_EXCLUSION_PX) (noise-free
# simulation), and the extra loss of the pixel peak at 7.1 mm vs no interpolation:
#   M=3072 keys4      −11 dB (lin k) / −25 dB (cfg k)   −5.3 dB
#   M=3072 sinc8 fc.5 −19 / −26                          −4.6 dB
#   M=3072 sinc16 fc.5 −66 / −28 (cfg: −71 to 6.34 mm)   −3.5 dB
#   M=2752 keys4      −75 / −19                          −5.1 dB (cfg k); 0 (lin: no interp.)
#   M=4096 keys4      −48 / −25 (cfg: −57 to 6.34 mm)    −5.1 dB
#   M=4096 sinc8 fc.7 −71 / −24 (cfg: ≤ −74 to 6.2 mm)   +0.2 dB   ← chosen
# With the configured k (local sample spacing +8 % at the sweep's end) a fringe deeper than
# ≈6.2 mm has local frequencies within 0.5 ± 0.05 cycles/sample, whose images lie next to
# them in frequency and land near 14.8 mm − z ± 1.2 mm, i.e. inside the window: no interpolator
# separates them (beyond 6.85 mm the raw data is itself aliased there); that is the raw
# sampling's limit, not the resampler's. Cost per 512-A-scan B-scan (Processor.bscan, one
# thread, 2-core CI machine, same run, median of 40): before (keys4 unrolled, M=3072) 7.9–8.1 ms;
# sinc8/4096 12.7–13.3 ms (gather 5.2–6.0 ms); sinc8/3072 11.0; keys4/2752 11.8–12.0 ms.
# The gather with real taps (_prepare_t8_numba): 2.4–2.7 ms (bench oct steps_ms, quiet machine).
# Shorter FFTs do not pay (issue 12 item 6, measured: sinc8 spur worst linear k / configured k,
# mirror at the tests' depths; FFT ms per 512 A-scans, pyFFTW PATIENT, one thread, (M, 32) →
# (32, M), the five interleaved in one run beside others' 54 % CPU):
#   M=2752 −70 / −14 dB   29–39 ms (43 is prime: FFTW's generic codelet)
#   M=2816  −1 / −14      8.8–9.6
#   M=2880  −1 / −15      5.9–6.6
#   M=3072  −3 / −16      6.5–7.3
#   M=4096 −67 / −71      8.6–10.3
# Below 4096 the image of a fringe at f lands inside the window (z + (M − 2752) px), so the kernel
# must itself separate f from 1 − f for f up to 0.42 (6.2 mm): a stopband from 0.58 at −60 dB
# with a flat passband to 0.47 needs 23–33 Kaiser taps (transition 0.16–0.11 cycles/sample,
# Kaiser's estimate (A − 8)/(2.285·2π·Δf)): 3–4× this gather's taps, to save ≤ 1/3 of the FFT.
# Fewer taps at M=4096 (measured as above; roll-off: worst |pipeline − model| over 0.5–7 mm):
#   8 taps fc 0.7 β 6: −67 / −71 dB, 0.06 dB   ← kept
#   6 taps fc 0.7 β 6: −49 / −60,    0.39      6 taps fc 0.65 β 5: −53 / −65, 0.68
#   6 taps fc 0.7 β 4: −41 / −53,    0.11      6 taps fc 0.75 β 5: −42 / −53, 0.07
# none of the 6-tap kernels keeps the ghosts below −60 dB for linear k.
TAPS = 8
KAISER_CUTOFF = 0.7  # cycles per raw sample: −0.1 dB at 0.5, stopband above ≈0.9
KAISER_BETA = 6.0
RESAMPLERS = ("sinc8", "keys4")  # keys4: the previous kernel, kept for the measurements


def _keys(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Keys' cubic convolution kernel (R. Keys, IEEE Trans. ASSP 29(6), 1981), a = −1/2."""
    a = -0.5
    t = np.abs(t)
    return np.where(
        t <= 1, (a + 2) * t**3 - (a + 3) * t**2 + 1,
        np.where(t < 2, a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a, 0.0),
    )


def kaiser_sinc(t: NDArray[np.float64], taps: int = TAPS, cutoff: float = KAISER_CUTOFF,
                beta: float = KAISER_BETA) -> NDArray[np.float64]:
    """Windowed-sinc interpolation kernel (J. F. Kaiser's window, e.g. Oppenheim & Schafer,
    Discrete-Time Signal Processing, 3rd ed., §7.5.3): low-pass at `cutoff` cycles per sample,
    windowed over ±taps/2 samples."""
    half = taps / 2
    arg = np.clip(1.0 - (np.asarray(t) / half) ** 2, 0.0, 1.0)
    return 2 * cutoff * np.sinc(2 * cutoff * t) * np.i0(beta * np.sqrt(arg)) / np.i0(beta)


def resampling_table(
    coeffs: tuple[float, ...], samples: int, points: int, resampler: str = "sinc8"
) -> tuple[NDArray[np.int32], NDArray[np.float64]]:
    """For each linear-k point j, the first raw sample i_j and the taps' weights w_jt with
    value_j = Σ_t w_jt·raw[i_j + t] (taps = the kernel's length; see the comment above TAPS for
    why this kernel and FFT length). Each row is normalized to unit DC gain (exact at the ends,
    where the taps are clipped)."""
    if resampler == "sinc8":
        taps, kernel = TAPS, kaiser_sinc
    elif resampler == "keys4":
        taps, kernel = 4, _keys
    else:
        raise ValueError(f"unknown resampler {resampler!r} ({', '.join(RESAMPLERS)})")
    kappa = kappa_of_raw(coeffs, samples)
    if not np.all(np.diff(kappa) > 0):
        raise ValueError(
            f"k-linearization coefficients {tuple(coeffs)} are not monotonic over the sweep: "
            "recalibrate (octbot calibrate oct)"
        )
    pos = np.interp(linear_kappa(points), kappa, np.arange(samples, dtype=float))
    idx = np.clip(np.floor(pos).astype(np.int64) - (taps // 2 - 1), 0, samples - taps)
    offsets = pos[:, None] - (idx[:, None] + np.arange(taps)[None, :])
    weights = kernel(offsets)
    weights /= weights.sum(axis=1, keepdims=True)
    return idx.astype(np.int32), weights


def window_values(name: str, points: int) -> NDArray[np.float64]:
    j = np.arange(points)
    x = 2 * math.pi * j / (points - 1)
    match name:
        case "hann":
            return 0.5 - 0.5 * np.cos(x)
        case "hamming":
            return 0.54 - 0.46 * np.cos(x)
        case "blackman":
            return 0.42 - 0.5 * np.cos(x) + 0.08 * np.cos(2 * x)
        case "none":
            return np.ones(points)
    raise ValueError(f"unknown window {name!r} (hann, hamming, blackman, none)")


def dispersion_phase(c2_rad: float, c3_rad: float, points: int) -> NDArray[np.float64]:
    """φ(κ') = c2·κ'² + c3·κ'³ on the linear-k grid (rad)."""
    k = linear_kappa(points)
    return c2_rad * k**2 + c3_rad * k**3


def pixel_mm(cfg: OctConfig) -> float:
    """Depth (air-equivalent) per output pixel: π/(M·dk) with dk = Δk/(M−1) on the linear grid."""
    m = cfg.fft_length
    return math.pi * (m - 1) / (m * cfg.sweep_k_span_per_mm)


def db_lut(min_db: float, max_db: float) -> NDArray[np.uint8]:
    """uint8 value of |X|² for every float32 bucket (sign 0, exponent, top 10 mantissa bits),
    evaluated at the bucket's centre: 255·(10·log10|X|² − min)/(max − min), clipped."""
    bits = (np.arange(LUT_SIZE, dtype=np.uint64) << LUT_SHIFT) | (1 << (LUT_SHIFT - 1))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        power = bits.astype(np.uint32).view(np.float32).astype(np.float64)  # NaN buckets too
        db = 10.0 * np.log10(power)
        scaled = np.round((db - min_db) * (255.0 / (max_db - min_db)))
    scaled = np.nan_to_num(scaled, nan=0.0, posinf=255.0, neginf=0.0)
    return np.clip(scaled, 0, 255).astype(np.uint8)


def u8_to_db(value: NDArray | float, cfg: OctConfig) -> NDArray | float:
    """The dB (re one count) that a uint8 pixel stands for (inverse of the display mapping)."""
    return cfg.display_min_db + np.asarray(value, dtype=float) * (
        (cfg.display_max_db - cfg.display_min_db) / 255.0
    )


def theoretical_psf(cfg: OctConfig, oversample: int = 16) -> tuple[NDArray, float]:
    """The ideal axial point-spread |X(z)| (amplitude) of this source and window (perfect
    k-linearization, no dispersion, no noise), sampled at pixel/oversample, and its FWHM in µm
    (air-equivalent): the FWHM of |X|, the usual axial-resolution figure (that of |X|² is
    √2-ish narrower: 8.3 vs 11.6 µm for this Hann-windowed source)."""
    m = cfg.fft_length
    kappa = linear_kappa(m)
    dk_rel = kappa * cfg.sweep_k_span_per_mm / 2  # k − k_c
    source = np.exp(-4 * math.log(2) * (dk_rel / cfg.source_fwhm_k_per_mm) ** 2)
    spectrum = source * window_values(cfg.window, m)
    psf = np.abs(np.fft.fft(spectrum, m * oversample))
    psf = np.fft.fftshift(psf)
    step_um = pixel_mm(cfg) * 1e3 / oversample
    return psf / psf.max(), fwhm(psf) * step_um


def fwhm(profile: NDArray) -> float:
    """Full width at half maximum of the main peak of a sampled profile, in samples (linear
    interpolation of the half-maximum crossings)."""
    p = np.asarray(profile, dtype=float)
    i = int(np.argmax(p))
    half = p[i] / 2
    left = i
    while left > 0 and p[left] > half:
        left -= 1
    right = i
    while right < len(p) - 1 and p[right] > half:
        right += 1
    xl = left + (half - p[left]) / (p[left + 1] - p[left]) if p[left + 1] != p[left] else left
    xr = right - 1 + (p[right - 1] - half) / (p[right - 1] - p[right]) if right > left else right
    return float(xr - xl)


# --------------------------------------------------------------------------------- background
class RollingBackground:
    """The background spectrum: the rolling average, over the last `bscans` blocks (B-scans), of
    each block's per-sample median over (up to) 64 of its A-scans. The median rather than the mean
    because a specular reflex (the corneal apex, a few A-scans at one depth) would otherwise enter
    the mean coherently and, subtracted from every A-scan, draw a horizontal line across the
    B-scan. Shared by the processing threads; `update` includes the block itself, so the very first
    B-scan already has a background. Cost ≈0.25 ms per 512-A-scan block (a partial sort)."""

    SUBSAMPLE = 64

    def __init__(self, samples: int, bscans: int) -> None:
        if bscans < 1:
            raise ValueError("background_bscans must be at least 1")
        self.samples = samples
        self._ring: deque[NDArray[np.float64]] = deque()
        self._bscans = bscans
        self._sum = np.zeros(samples)
        self._lock = threading.Lock()

    @classmethod
    def block_median(cls, raw: NDArray[np.uint16]) -> NDArray[np.float64]:
        step = max(1, raw.shape[0] // cls.SUBSAMPLE)
        sub = np.ascontiguousarray(raw[::step].T)  # (samples, m): partition along rows
        m = sub.shape[1]
        if m == 1:
            return sub[:, 0].astype(np.float64)
        k = m // 2
        part = np.sort(sub, axis=1)  # 0.1 ms here; np.partition with two kth is 15× slower
        if m % 2:
            return part[:, k].astype(np.float64)
        return (part[:, k - 1].astype(np.float64) + part[:, k]) / 2

    def update(self, raw: NDArray[np.uint16]) -> NDArray[np.float64]:
        block = self.block_median(raw)
        with self._lock:
            self._ring.append(block)
            self._sum += block
            if len(self._ring) > self._bscans:
                self._sum -= self._ring.popleft()
            return self._sum / len(self._ring)

    def mean(self) -> NDArray[np.float64] | None:
        with self._lock:
            return None if not self._ring else self._sum / len(self._ring)

    def reset(self) -> None:
        with self._lock:
            self._ring.clear()
            self._sum[:] = 0


# ------------------------------------------------------------------------------------- kernels
def _prepare_numpy(raw, r0, r1, idx, coef, d, out):  # type: ignore[no-untyped-def]
    # coef: (taps, points) complex64
    block = raw[r0:r1].astype(np.float32)
    np.multiply(block[:, idx], coef[0], out=out)
    for t in range(1, coef.shape[0]):
        out += block[:, idx + t] * coef[t]
    out += d


def _log_u8_numpy(spec, pixels, lut, out):  # type: ignore[no-untyped-def]
    x = spec[:, :pixels]
    power = (x.real * x.real + x.imag * x.imag).astype(np.float32)
    np.take(lut, power.view(np.uint32) >> LUT_SHIFT, out=out)


if HAVE_NUMBA:

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _prepare_numba(raw, r0, r1, idx, cf, dr, di, out_f):  # type: ignore[no-untyped-def]
        # cf: (2·taps, points) float32 = re, im of each tap's coefficient; out_f: float32 view of
        # the complex64 output (rows, 2·points), interleaved re, im
        points = idx.shape[0]
        taps = cf.shape[0] // 2
        for r in range(r1 - r0):
            row = raw[r0 + r]
            for j in range(points):
                i = idx[j]
                acc_r = dr[j]
                acc_i = di[j]
                for t in range(taps):
                    a = np.float32(row[i + t])
                    acc_r += a * cf[2 * t, j]
                    acc_i += a * cf[2 * t + 1, j]
                out_f[r, 2 * j] = acc_r
                out_f[r, 2 * j + 1] = acc_i

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _log_u8_numba(spec_f, pixels, lut, out, scratch):  # type: ignore[no-untyped-def]
        # spec_f: float32 view (rows, 2·points); scratch: float32 (pixels,)
        bits = scratch.view(np.uint32)
        for r in range(spec_f.shape[0]):
            for p in range(pixels):
                re = spec_f[r, 2 * p]
                im = spec_f[r, 2 * p + 1]
                scratch[p] = re * re + im * im
            for p in range(pixels):
                out[r, p] = lut[bits[p] >> 13]

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _transpose_u16(raw, r0, rows, raw_t):  # type: ignore[no-untyped-def]
        # raw_t[s, r] = raw[r0 + r, s], still uint16: half the bytes of a float32 copy, converted
        # where the gather loads them (one call with it: no GIL between). Sample-outer: each raw
        # row's cache line serves 32 consecutive s (float32 copy measured 0.8 ms per 512 A-scans;
        # row-outer 2.2, 16-sample tiles 1.1; the uint16 one ≈ half)
        for s in range(raw.shape[1]):
            dst = raw_t[s]
            for r in range(rows):
                dst[r] = raw[r0 + r, s]

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _prepare_t8_numba(raw, r0, rows, idx, w, cr, ci, bgl, raw_t, spec_t):  # type: ignore[no-untyped-def]
        # The B-scan path, vectorized across A-scans instead of along k (LLVM does not emit gathers
        # for the k-direction lookups): transpose the block into raw_t (samples, rows); then each
        # linear-k point j is the real 8-tap sum of 8 contiguous row-vectors (the resampling is
        # real: raw and weights are), minus the resampled background, and only then times the
        # complex c_j = window·e^{−iφ}/Σw: 8 FMAs + 2 multiplies per output instead of the 16
        # FMAs of complex taps, and the sum stays in registers (taps unrolled, no partial sums
        # stored). Measured per 512 A-scans, 32-A-scan blocks, same run: 2.6–3.0 ms against the
        # complex-tap kernel's 4.8–5.4; with the uint16 transpose 2.6–2.9 vs 3.0–3.2 (thread CPU
        # time, others at ≈60 %). raw_t: uint16 (samples, rows); spec_t: float32 view (points,
        # 2·rows) of complex64.
        _transpose_u16(raw, r0, rows, raw_t)
        for j in range(idx.shape[0]):
            i = idx[j]
            a0 = raw_t[i]
            a1 = raw_t[i + 1]
            a2 = raw_t[i + 2]
            a3 = raw_t[i + 3]
            a4 = raw_t[i + 4]
            a5 = raw_t[i + 5]
            a6 = raw_t[i + 6]
            a7 = raw_t[i + 7]
            w0, w1, w2, w3 = w[j, 0], w[j, 1], w[j, 2], w[j, 3]
            w4, w5, w6, w7 = w[j, 4], w[j, 5], w[j, 6], w[j, 7]
            b = bgl[j]
            c_r = cr[j]
            c_i = ci[j]
            o = spec_t[j]
            for r in range(rows):
                v = (w0 * np.float32(a0[r]) + w1 * np.float32(a1[r]) + w2 * np.float32(a2[r])
                     + w3 * np.float32(a3[r]) + w4 * np.float32(a4[r])
                     + w5 * np.float32(a5[r]) + w6 * np.float32(a6[r])
                     + w7 * np.float32(a7[r])) - b
                o[2 * r] = v * c_r
                o[2 * r + 1] = v * c_i

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _prepare_t_numba(raw, r0, rows, idx, w, cr, ci, bgl, raw_t, spec_t, acc):  # type: ignore[no-untyped-def]
        # Any tap count (keys4): as _prepare_t8_numba, the tap sum in `acc` (rows,) float32
        # (≈15 % slower for 8 taps: each tap loads and stores acc)
        _transpose_u16(raw, r0, rows, raw_t)
        taps = w.shape[1]
        for j in range(idx.shape[0]):
            i = idx[j]
            a = raw_t[i]
            wt = w[j, 0]
            b = bgl[j]
            for r in range(rows):
                acc[r] = wt * np.float32(a[r]) - b
            for t in range(1, taps):
                a = raw_t[i + t]
                wt = w[j, t]
                for r in range(rows):
                    acc[r] += wt * np.float32(a[r])
            c_r = cr[j]
            c_i = ci[j]
            o = spec_t[j]
            for r in range(rows):
                o[2 * r] = acc[r] * c_r
                o[2 * r + 1] = acc[r] * c_i

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _log_u8_t_numba(spec_t, rows, pixels, lut, out, r0, scratch):  # type: ignore[no-untyped-def]
        # spec_t: float32 view (points, 2·rows); out[r0 + r, p] = LUT[|X[p, r]|²]
        bits = scratch.view(np.uint32)
        for p in range(pixels):
            src = spec_t[p]
            for r in range(rows):
                re = src[2 * r]
                im = src[2 * r + 1]
                scratch[r] = re * re + im * im
            for r in range(rows):
                out[r0 + r, p] = lut[bits[r] >> 13]


# ---------------------------------------------------------------------------------- processor
class Processor:
    """Turns blocks of raw A-scans (uint16, N samples each) into log B-scan rows (uint8,
    `depth_pixels` each). One instance per thread (it owns scratch buffers); the background may be
    shared. k-linearization and dispersion coefficients default to the config's."""

    def __init__(
        self,
        cfg: OctConfig,
        background: RollingBackground | None = None,
        *,
        klin_coeffs: tuple[float, ...] | None = None,
        dispersion_rad: tuple[float, float] | None = None,
        use_numba: bool | None = None,
        resampler: str = "sinc8",
    ) -> None:
        self.cfg = cfg
        self.resampler = resampler
        self.samples = cfg.samples_per_ascan
        self.points = cfg.fft_length
        self.pixels = cfg.depth_pixels
        self.pixel_mm = pixel_mm(cfg)
        self.background = background or RollingBackground(self.samples, cfg.background_bscans)
        if self.background.samples != self.samples:
            raise ValueError("background has a different number of samples per A-scan")
        self.use_numba = HAVE_NUMBA if use_numba is None else (use_numba and HAVE_NUMBA)
        self.block = max(1, cfg.block_ascans)
        self._lut = db_lut(cfg.display_min_db, cfg.display_max_db)
        self.fft = Fft()  # one FFTW thread: the engine runs one Processor per core
        self._spec = self.fft.empty((self.block, self.points))
        self._scratch = np.empty(max(self.pixels, self.block), dtype=np.float32)
        self._raw_t = np.empty((self.samples, self.block), dtype=np.uint16)
        self._acc = np.empty(self.block, dtype=np.float32)
        self._spec_t: dict[int, NDArray[np.complex64]] = {}
        self.set_calibration(
            klin_coeffs if klin_coeffs is not None else cfg.klin_coeffs,
            dispersion_rad
            if dispersion_rad is not None
            else (cfg.dispersion_c2_rad, cfg.dispersion_c3_rad),
        )

    def set_calibration(self, klin_coeffs: tuple[float, ...], dispersion_rad: tuple[float, float]):
        """Rebuild the fused gather table (cheap: O(fft_length))."""
        self.klin_coeffs = tuple(float(c) for c in klin_coeffs)
        self.dispersion_rad = (float(dispersion_rad[0]), float(dispersion_rad[1]))
        idx, weights = resampling_table(self.klin_coeffs, self.samples, self.points,
                                        self.resampler)
        taps = weights.shape[1]
        w = window_values(self.cfg.window, self.points)
        phase = dispersion_phase(*self.dispersion_rad, self.points)
        c = w * np.exp(-1j * phase) / w.sum()
        self._idx = idx
        self._weights = weights  # (points, taps)
        self._c = c
        self._coef = (weights.T * c[None, :]).astype(np.complex64)  # (taps, points)
        parts = np.empty((2 * taps, self.points), dtype=np.float32)
        parts[0::2] = self._coef.real
        parts[1::2] = self._coef.imag
        self._parts = parts
        # the B-scan path's real taps and complex factor (_prepare_t8_numba)
        self._w32 = np.ascontiguousarray(weights, dtype=np.float32)  # (points, taps)
        self._c_re = np.ascontiguousarray(c.real, dtype=np.float32)
        self._c_im = np.ascontiguousarray(c.imag, dtype=np.float32)

    # ------------------------------------------------------------------------------ checks
    def _check_raw(self, raw: NDArray) -> NDArray[np.uint16]:
        if not isinstance(raw, np.ndarray):
            raise TypeError(f"raw spectra must be a numpy array, got {type(raw).__name__}")
        if raw.dtype != np.uint16:
            raise TypeError(f"raw spectra must be uint16 digitizer samples, got {raw.dtype}")
        if raw.ndim != 2 or raw.shape[1] != self.samples or raw.shape[0] < 1:
            raise ValueError(
                f"raw spectra must have shape (A-scans, {self.samples}), got {raw.shape}"
            )
        return np.ascontiguousarray(raw)

    def _background_term(self, bg: NDArray[np.float64]) -> NDArray[np.complex64]:
        """−(resampled background)·window·e^{−iφ}/Σw: the constant term of the fused gather."""
        taps = self._idx[:, None] + np.arange(self._weights.shape[1])[None, :]
        bg_lin = (self._weights * bg[taps]).sum(axis=1)
        d = (-bg_lin * self._c).astype(np.complex64)
        self._d_parts = (np.ascontiguousarray(d.real), np.ascontiguousarray(d.imag))
        self._bg_lin32 = bg_lin.astype(np.float32)
        return d

    def _bg(self, raw: NDArray[np.uint16], background: NDArray | None, update: bool) -> NDArray:
        if background is not None:
            bg = np.asarray(background, dtype=np.float64)
            if bg.shape != (self.samples,):
                raise ValueError(f"background must have shape ({self.samples},), got {bg.shape}")
            return bg
        if update:
            return self.background.update(raw)
        mean = self.background.mean()
        return RollingBackground.block_median(raw) if mean is None else mean

    def _prepare(self, raw: NDArray[np.uint16], r0: int, r1: int, d: NDArray, out: NDArray):
        if self.use_numba:
            dr, di = self._d_parts  # set with `d` by _background_term
            _prepare_numba(raw, r0, r1, self._idx, self._parts, dr, di, out.view(np.float32))
        else:
            _prepare_numpy(raw, r0, r1, self._idx, self._coef, d, out)

    # ------------------------------------------------------------------------------ public
    def spectra(
        self, raw: NDArray, *, background: NDArray | None = None, update_background: bool = False
    ) -> NDArray[np.complex64]:
        """Linearized, background-subtracted, windowed, dispersion-compensated spectra (A-scans,
        fft_length), complex64: the FFT's input (for calibration and tests)."""
        raw = self._check_raw(raw)
        d = self._background_term(self._bg(raw, background, update_background))
        out = np.empty((raw.shape[0], self.points), dtype=np.complex64)
        self._prepare(raw, 0, raw.shape[0], d, out)
        return out

    def complex_depth(
        self, raw: NDArray, *, background: NDArray | None = None, update_background: bool = False
    ) -> NDArray[np.complex64]:
        """The complex A-scans (A-scans, depth_pixels), normalized so a fringe of amplitude A counts
        has |X| = A/2 at its depth (before the log)."""
        spec = self.spectra(raw, background=background, update_background=update_background)
        return self.fft.forward(spec, axis=1)[:, : self.pixels]

    def bscan(
        self,
        raw: NDArray,
        out: NDArray[np.uint8] | None = None,
        *,
        background: NDArray | None = None,
        update_background: bool = True,
    ) -> NDArray[np.uint8]:
        """Raw block (A-scans, samples) uint16 → log B-scan rows (A-scans, depth_pixels) uint8.
        `out` (preallocated, C-contiguous uint8) is filled and returned. Depth increases with the
        column index; pixel 0 is the zero delay."""
        raw = self._check_raw(raw)
        n = raw.shape[0]
        if out is None:
            out = np.empty((n, self.pixels), dtype=np.uint8)
        elif out.dtype != np.uint8 or out.shape != (n, self.pixels) or not out.flags.c_contiguous:
            raise ValueError(
                f"out must be a C-contiguous uint8 array of shape {(n, self.pixels)}, "
                f"got {out.dtype} {out.shape}"
            )
        d = self._background_term(self._bg(raw, background, update_background))
        if self.use_numba:
            self._bscan_numba(raw, out)
            return out
        for r0 in range(0, n, self.block):
            r1 = min(n, r0 + self.block)
            spec = self._spec[: r1 - r0]
            self._prepare(raw, r0, r1, d, spec)
            spec = self.fft.forward(spec, axis=1)
            if self.use_numba:
                _log_u8_numba(spec.view(np.float32), self.pixels, self._lut, out[r0:r1],
                              self._scratch)
            else:
                _log_u8_numpy(spec, self.pixels, self._lut, out[r0:r1])
        return out

    def _bscan_numba(self, raw: NDArray[np.uint16], out: NDArray[np.uint8]) -> None:
        """Blocks in the (k, A-scan) layout: gather across A-scans, FFT along axis 0 (pocketfft
        runs several transforms at once in SIMD there), log LUT writing the rows back."""
        n = raw.shape[0]
        for r0 in range(0, n, self.block):
            rows = min(self.block, n - r0)
            spec_t = self._spec_t.get(rows)
            if spec_t is None:
                spec_t = self._spec_t[rows] = self.fft.empty((self.points, rows))
            self.prepare_t(raw, r0, rows, spec_t)
            spec = self.fft.forward_t(spec_t, self._spec[:rows])  # (rows, points)
            _log_u8_numba(spec.view(np.float32), self.pixels, self._lut, out[r0:r0 + rows],
                          self._scratch)

    def prepare_t(self, raw: NDArray[np.uint16], r0: int, rows: int,
                  spec_t: NDArray[np.complex64]) -> None:
        """The fused gather of raw[r0:r0 + rows] into spec_t (fft_length, rows), the FFT's input
        in the (k, A-scan) layout (numba only; after `_background_term`)."""
        args = (raw, r0, rows, self._idx, self._w32, self._c_re, self._c_im, self._bg_lin32,
                self._raw_t, spec_t.view(np.float32))
        if self._w32.shape[1] == 8:
            _prepare_t8_numba(*args)
        else:
            _prepare_t_numba(*args, self._acc)

    def warm_up(self) -> None:
        """Compile the numba kernels now (a second or two, once per process and cache) and plan
        the FFTs of full and last partial blocks (FFTW_MEASURE: never during a run)."""
        tail = self.cfg.ascans_per_bscan % self.block
        for rows in {self.block, tail} - {0}:
            if self.use_numba:
                self.fft.plan_t((self.points, rows))
            else:
                self.fft.plan((rows, self.points), axis=1)
        raw = np.full((2, self.samples), 2048, dtype=np.uint16)
        self.bscan(raw, update_background=False, background=np.full(self.samples, 2048.0))
        self.fft.unplanned = 0  # that 2-A-scan block had no plan, by design
