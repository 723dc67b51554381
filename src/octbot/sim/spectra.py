"""Spectral-domain synthesis of the digitizer's raw samples for a set of reflectors per A-scan.

The model (Izatt & Choma, "Theory of Optical Coherence Tomography", in Drexler & Fujimoto (eds.),
Optical Coherence Tomography, 2008, eq. 2.8, balanced detection so the DC is mostly cancelled):

    I_n = offset + S(k_n)·[R_ref + Σ_m A_m·cos(2·k_n·z_m + φ(κ_n))] + noise_n

- k_n: the wavenumber of raw sample n. The swept source is not linear in k over time, so with
  ν = 2n/(N−1) − 1 the normalized wavenumber is κ_n = κ(ν) (`true_kappa`: a sinusoidally driven
  filter's k(t), a polynomial distortion of it and a ripple, none of them the polynomial that
  calibration fits), and k_n = k_c + κ_n·r·Δk/2 (Δk: the nominal sweep span, r:
  `sim_klin_span_ratio`, the true span over the nominal). Each A-scan's sweep is also shifted in
  time by its own trigger/sample-clock jitter δ_a (samples): k_{a,n} = k(n + δ_a);
- S(k): the Gaussian source spectrum, 1060 nm centre, 100 nm FWHM (SPEC §1), peak 1;
- z_m: the optical depth (air-equivalent, mm) of reflector m from the zero-delay plane;
- A_m = counts_unit·√R_m·(sensitivity roll-off at |z_m|)·(receiver low-pass at the fringe's
  frequency)·(confocal gate): the fringe amplitude in ADC counts. counts_unit comes from the
  detector chain (`detector_budget`: sample and reference power, responsivity, balanced-receiver
  gain, volts per count); the roll-off of a swept source follows its coherence length, modelled as
  a Gaussian that falls by 6 dB at `sim_rolloff_6db_mm`. Nothing is erased at the window's edge: a
  reflector beyond it folds back as the sampling dictates;
- φ(κ) = c2·κ² + c3·κ³: the arms' dispersion mismatch (the truth that calibration must find);
- noise: shot noise of the reference light (∝ √S(k)), the receiver's own noise (white), the
  source's RIN left after balancing (∝ S(k)), and the 12-bit rounding; shot-noise limited.

Samples are rounded and clipped to 12 bits and stored in uint16, as the AlazarTech card delivers.

Scattering volumes (`VolumeLayer`: a complex profile c_j on a uniform optical-depth grid z_0 + j·dz,
hundreds of scatterers per A-scan) are not summed reflector by reflector: with z_c the layer's
centre, Σ_j c_j·cos(2k_n z_j + φ_n) = Re[e^{i(2k_n z_c + φ_n)}·G(x_n)], G(x) = Σ_m c_m·e^{imx},
x_n = 2(k_n − k_c)·dz. G is a type-2 non-uniform FFT: the deapodized profile's FFT on a grid
oversampled ≥ 2×, interpolated at each sample's nominal x_n with 6 "exponential of semicircle"
kernel taps (fixed weights per sample), plus the kernel's x-derivative times this A-scan's jitter
(first order; the layer's depth itself, in the phase ramp, is exact and continuous). Relative
error 9e-5 rms against the direct float64 sum (that of the float32 phase, as for the discrete
reflectors), no spur above −60 dB (tests/test_oct_speckle.py). Cost per A-scan and layer: one
FFT of 2–4× the profile's length and 6 taps per sample, vectorized across A-scans.

Speed: the reflector sum runs in one numba kernel with a vectorizable cosine (range reduction to
[−π, π] and a degree-14 even polynomial: error < 5e-6), so a 512-A-scan B-scan with ~10 reflectors
per A-scan costs a few ms; noise comes from a counter-based generator inside the quantizing kernel
(splitmix64 of a per-acquisition key and the sample's index): fresh for every acquisition, ≈1 ns a
sample, where numpy's generator costs ≈11 ns (15 ms per B-scan).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import OctConfig
from octbot.oct.processing import HAVE_NUMBA

if HAVE_NUMBA:
    import numba

if HAVE_NUMBA:
    _INV_2PI = np.float32(1.0 / (2.0 * math.pi))
    _2PI = np.float32(2.0 * math.pi)
    # Taylor coefficients of cos(y) in y² (|y| ≤ π: truncation after y^14 leaves < 5e-6)
    _C1 = np.float32(-1.0 / 2.0)
    _C2 = np.float32(1.0 / 24.0)
    _C3 = np.float32(-1.0 / 720.0)
    _C4 = np.float32(1.0 / 40320.0)
    _C5 = np.float32(-1.0 / 3628800.0)
    _C6 = np.float32(1.0 / 479001600.0)
    _C7 = np.float32(-1.0 / 87178291200.0)
    _HALF = np.float32(0.5)
    _ONE = np.float32(1.0)

    @numba.njit(inline="always", fastmath=True)
    def _wrapped(x):  # type: ignore[no-untyped-def]
        """x reduced to [−π, π) (float32, where the polynomials below hold)."""
        q = x * _INV_2PI
        return (q - np.floor(q + _HALF)) * _2PI

    @numba.njit(inline="always", fastmath=True)
    def _cos_poly(y2):  # type: ignore[no-untyped-def]
        """cos(y) from y² for |y| ≤ π (Horner on the Taylor coefficients _C1…_C7)."""
        p = _C7
        p = p * y2 + _C6
        p = p * y2 + _C5
        p = p * y2 + _C4
        p = p * y2 + _C3
        p = p * y2 + _C2
        p = p * y2 + _C1
        return p * y2 + _ONE

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _fringes_numba(two_dk, phi, d_two_dk, shift, depth, theta0, amp, acc_out,
                       k_row):  # type: ignore[no-untyped-def]
        # acc_out[a, s] = Σ_c amp[a,c]·cos(theta0[a,c] + K_a[s]·depth[a,c] + phi[s]) with this
        # A-scan's jittered sweep K_a = two_dk + shift[a]·d_two_dk (first order in the shift: the
        # second-order term, k''·δ²/2, is < 2e-5 rad at 7 mm for δ ≤ 0.2 samples). Built once per
        # A-scan into k_row; the reflector loop is as it was. The dispersion's shift, δ·dφ/dn, is
        # left out: 2e-3 rad rms for the rig's 24 rad and δ = 0.05, beneath the noise's phase.
        n_a, n_c = depth.shape
        n_s = two_dk.shape[0]
        for a in range(n_a):
            acc = acc_out[a]
            sh = shift[a]
            for s in range(n_s):
                acc[s] = 0.0
            for s in range(n_s):
                k_row[s] = two_dk[s] + sh * d_two_dk[s]
            for c in range(n_c):
                A = amp[a, c]
                if A == 0.0:
                    continue
                d = depth[a, c]
                t0 = theta0[a, c]
                for s in range(n_s):
                    y = _wrapped(t0 + k_row[s] * d + phi[s])
                    acc[s] += A * _cos_poly(y * y)

    _M1 = np.uint64(0xBF58476D1CE4E5B9)
    _M2 = np.uint64(0x94D049BB133111EB)
    _GOLD = np.uint64(0x9E3779B97F4A7C15)
    _S30 = np.uint64(30)
    _S27 = np.uint64(27)
    _S31 = np.uint64(31)
    _S16 = np.uint64(16)
    _S32 = np.uint64(32)
    _S48 = np.uint64(48)
    _MASK16 = np.uint64(0xFFFF)
    _U16_SCALE = np.float32(1.0 / 65536.0)
    _SQRT3 = np.float32(math.sqrt(3.0))
    _TWO = np.float32(2.0)

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _quantize_numba(acc, env, base, sigma, key, top, out):  # type: ignore[no-untyped-def]
        # noise: a counter-based generator (splitmix64 of key + sample index, Steele et al.,
        # OOPSLA 2014): fresh for every acquisition, no state, vectorizable. Its 64 bits give four
        # 16-bit uniforms whose sum, centred and scaled by √3, has unit variance (Irwin–Hall n=4:
        # Gaussian to within its ±3.46σ tails; the FFT's sum over 2752 samples is Gaussian anyway)
        n_a, n_s = acc.shape
        for a in range(n_a):
            row = key + np.uint64(a) * np.uint64(n_s)
            for s in range(n_s):
                z = (row + np.uint64(s)) * _GOLD
                z = (z ^ (z >> _S30)) * _M1
                z = (z ^ (z >> _S27)) * _M2
                z = z ^ (z >> _S31)
                u = (np.float32(z & _MASK16) + np.float32((z >> _S16) & _MASK16)
                     + np.float32((z >> _S32) & _MASK16) + np.float32(z >> _S48)) * _U16_SCALE
                g = (u - _TWO) * _SQRT3
                v = base[s] + env[s] * acc[a, s] + sigma[s] * g
                v = np.floor(v + np.float32(0.5))
                v = min(max(v, np.float32(0.0)), top)
                out[a, s] = np.uint16(v)


if HAVE_NUMBA:
    # Taylor coefficients of sin(y)/y in y² (|y| ≤ π: truncation after y^15 leaves < 1e-6)
    _S1 = np.float32(-1.0 / 6.0)
    _S2 = np.float32(1.0 / 120.0)
    _S3 = np.float32(-1.0 / 5040.0)
    _S4 = np.float32(1.0 / 362880.0)
    _S5 = np.float32(-1.0 / 39916800.0)
    _S6 = np.float32(1.0 / 6227020800.0)
    _S7 = np.float32(-1.0 / 1307674368000.0)

    # rows padded by 8 floats: a power-of-two row length would put a column's elements in the
    # same cache set (4 kB aliasing) when read across rows
    _PAD = 8
    _BLOCK = 64  # samples per block of the volume kernel's output (64 × 512 A-scans: 128 kB)

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _volume_numba(two_dk, phi, d_two_dk, shift, zc, theta0, grid, l0, wts, dwts, dz, rows,
                      acc):  # type: ignore[no-untyped-def]
        # acc[rows[a], s] += Re[exp(i·θ_a[s])·G_a(x_a[s])]: G_a(x) = Σ_m c_m·e^{i·m·x} of
        # A-scan a's layer profile, interpolated from its deapodized FFT grid (grid[l, re/im, a])
        # with the 6 kernel weights of the nominal x[s] = 2(k_s − k_c)·dz, corrected to first
        # order for this A-scan's sweep shift δ_a (Δx = δ_a·d(2k)/dn·dz: < 0.01 rad at δ = 0.2
        # samples, so the second order is < 1e-4); θ_a[s] = 2·k_a[s]·z_c + φ[s] carries the
        # layer's continuous depth exactly, as _fringes_numba does for a reflector. The inner
        # loop runs over A-scans (contiguous in the grid: it vectorizes, the taps unrolled, the
        # grid padded by 6 rows so they never wrap); each block of samples is then transposed
        # into acc.
        n_a = rows.shape[0]
        n_s = two_dk.shape[0]
        buf = np.empty((_BLOCK, n_a + _PAD), dtype=np.float32)
        for s in range(n_s):
            b = s % _BLOCK
            q = d_two_dk[s] * dz
            c0, c1, c2 = wts[s, 0], wts[s, 1], wts[s, 2]
            c3, c4, c5 = wts[s, 3], wts[s, 4], wts[s, 5]
            e0, e1, e2 = dwts[s, 0] * q, dwts[s, 1] * q, dwts[s, 2] * q
            e3, e4, e5 = dwts[s, 3] * q, dwts[s, 4] * q, dwts[s, 5] * q
            k0 = two_dk[s]
            dk = d_two_dk[s]
            ph = phi[s]
            g = grid[l0[s]:l0[s] + 6]
            o = buf[b]
            for a in range(n_a):
                sh = shift[a]
                w0 = c0 + sh * e0
                w1 = c1 + sh * e1
                w2 = c2 + sh * e2
                w3 = c3 + sh * e3
                w4 = c4 + sh * e4
                w5 = c5 + sh * e5
                gr = (w0 * g[0, 0, a] + w1 * g[1, 0, a] + w2 * g[2, 0, a] + w3 * g[3, 0, a]
                      + w4 * g[4, 0, a] + w5 * g[5, 0, a])
                gi = (w0 * g[0, 1, a] + w1 * g[1, 1, a] + w2 * g[2, 1, a] + w3 * g[3, 1, a]
                      + w4 * g[4, 1, a] + w5 * g[5, 1, a])
                y = _wrapped(theta0[a] + (k0 + sh * dk) * zc[a] + ph)
                y2 = y * y
                p = _cos_poly(y2)
                t = _S7
                t = t * y2 + _S6
                t = t * y2 + _S5
                t = t * y2 + _S4
                t = t * y2 + _S3
                t = t * y2 + _S2
                t = t * y2 + _S1
                t = (t * y2 + _ONE) * y
                o[a] = p * gr - t * gi
            if b == _BLOCK - 1 or s == n_s - 1:  # the block, transposed into acc
                s0 = s - b
                for a in range(n_a):
                    row = acc[rows[a]]
                    for i in range(b + 1):
                        row[s0 + i] += buf[i, a]

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _volume_fill_numba(prof, rows, gain0, gain1, inv_ft, half, spec):  # type: ignore[no-untyped-def]
        # spec[a, (j − half) mod M] = profile[rows[a], j] · gain (linear in j from gain0 to
        # gain1 over the whole profile: counts per √R, the depth factor) / Φ(mode j), j < J
        n_j = inv_ft.shape[0]
        n_full = prof.shape[1]
        n_m = spec.shape[1]
        inv = np.float32(1.0 / max(n_full - 1, 1))
        for a in range(rows.shape[0]):
            r = rows[a]
            g0 = gain0[r]
            dg = gain1[r] - g0
            out = spec[a]
            for j in range(n_j):
                m = j - half
                if m < 0:
                    m += n_m
                out[m] = prof[r, j] * (inv_ft[j] * (g0 + dg * (np.float32(j) * inv)))

    @numba.njit(nogil=True, cache=True)
    def _split_transposed_numba(grid, out):  # type: ignore[no-untyped-def]
        # out[l, 0, a], out[l, 1, a] = re, im of grid[a, l mod M] (out: M + taps rows), 16
        # A-scans at a time: each grid row is read along l, the 16 columns written stay in L1
        n_a, n_m = grid.shape
        n_l = out.shape[0]
        for a0 in range(0, n_a, 16):
            a1 = min(a0 + 16, n_a)
            for gl in range(n_l):
                lm = gl if gl < n_m else gl - n_m
                for a in range(a0, a1):
                    v = grid[a, lm]
                    out[gl, 0, a] = v.real
                    out[gl, 1, a] = v.imag


def _noise_numpy(key: int, n_a: int, n_s: int) -> NDArray[np.float32]:
    """The numba kernel's counter-based noise, in numpy (fallback path and tests)."""
    with np.errstate(over="ignore"):
        idx = np.uint64(key) + np.arange(n_a * n_s, dtype=np.uint64).reshape(n_a, n_s)
        z = idx * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    m = np.uint64(0xFFFF)
    u = sum(((z >> np.uint64(sh)) & m).astype(np.float32) for sh in (0, 16, 32, 48))
    return ((u / np.float32(65536.0) - np.float32(2.0)) * np.float32(math.sqrt(3.0))).astype(
        np.float32
    )


ELEMENTARY_CHARGE_C = 1.602176634e-19  # SI 2019, exact


@dataclass(frozen=True)
class DetectorBudget:
    """The detector chain in digitizer counts per sample (rms at the spectrum's peak, where the
    reference light, and so shot noise and RIN, is strongest), from `OctConfig`'s physics."""

    unit_fringe_counts: float  # fringe amplitude of a perfect reflector at the spectrum's peak
    shot_counts: float  # reference light's shot noise
    receiver_counts: float  # receiver's input-referred current noise
    rin_counts: float  # source intensity noise left after balancing
    quantization_counts: float  # 12-bit rounding, 1/√12
    residual_reference_counts: float  # reference spectrum left after balancing (CMRR)
    noise_bandwidth_hz: float  # the receiver low-pass's equivalent noise bandwidth
    electrons_per_sweep: float  # sample-arm photoelectrons of a perfect reflector, one sweep
    sensitivity_shot_limited_db: float  # 10·log10 of the above (Choma et al. 2003)
    sensitivity_db: float  # the same, degraded by receiver, RIN and quantization noise

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


def receiver_response(cfg: OctConfig, freq_hz: NDArray | float) -> NDArray:
    """|H(f)| of the receiver's 2-pole Butterworth low-pass (−3 dB at its bandwidth)."""
    x = np.asarray(freq_hz, dtype=float) / (cfg.sim_receiver_bandwidth_mhz * 1e6)
    return 1.0 / np.sqrt(1.0 + x**4)


def fringe_frequency_hz(cfg: OctConfig, depth_mm: NDArray | float) -> NDArray:
    """Electrical frequency of a reflector's fringe: a reflector at the window's edge
    (depth_window_mm) makes N/2 cycles per sweep of N samples, the digitizer's Nyquist rate."""
    return np.abs(np.asarray(depth_mm, dtype=float)) / cfg.depth_window_mm * (
        cfg.sim_sample_rate_msps * 1e6 / 2
    )


def detector_budget(cfg: OctConfig) -> DetectorBudget:
    """Signal and noise per sample from the detector's physics.

    Balanced detection of P_ref and P_s = R·P_eye·η (both ∝ S(k)): the fringe current is
    2ρ√(P_ref·P_s); the noise current densities (A²/Hz, one-sided) are shot 2e·ρ·P_ref (both
    diodes' currents), receiver i_n², and RIN·(ρ·P_ref)²·10^(−CMRR/10) (common-mode, rejected).
    Sampling folds all the noise the receiver passes into the Nyquist band, so a sample's variance
    is density × the low-pass's equivalent noise bandwidth (2-pole Butterworth: π/(2√2)·f_c).
    Counts: × transimpedance / (volts per count); quantization adds 1/12 count².

    Sensitivity (shot-noise limited, one perfect reflector): SNR = ρ·P_s·τ/e, the photoelectrons
    the sample arm gives in the sweep's τ = N/f_s (Choma, Sarunic, Yang & Izatt, "Sensitivity
    advantage of swept source and Fourier domain optical coherence tomography", Opt. Express 11,
    2183 (2003); Leitgeb, Hitzenberger & Fercher, Opt. Express 11, 889 (2003)); the other noises
    reduce it by shot/total noise power, averaged over the sweep's spectrum."""
    s_mean = cfg.sim_spectrum_mean
    rho = cfg.sim_responsivity_a_per_w
    gain = cfg.sim_transimpedance_v_per_a / cfg.sim_volts_per_count  # counts per ampere
    i_ref_peak = rho * cfg.sim_reference_power_mw * 1e-3 / s_mean
    enbw = cfg.sim_receiver_bandwidth_mhz * 1e6 * math.pi / (2 * math.sqrt(2))
    cm = 10 ** (-cfg.sim_cmrr_db / 10)
    shot = math.sqrt(2 * ELEMENTARY_CHARGE_C * i_ref_peak * enbw) * gain
    rx = cfg.sim_receiver_noise_pa_per_rthz * 1e-12 * math.sqrt(enbw) * gain
    rin = math.sqrt(10 ** (cfg.sim_rin_db_per_hz / 10) * enbw * cm) * i_ref_peak * gain
    quant = 1 / math.sqrt(12)
    tau = cfg.samples_per_ascan * cfg.sim_sample_period_s
    p_s = cfg.sim_sample_power_mw * 1e-3 * cfg.sim_return_efficiency
    electrons = rho * p_s * tau / ELEMENTARY_CHARGE_C
    # the sweep's spectrum on a linear sweep: shot ∝ S, RIN ∝ S², the others flat
    nu = np.linspace(-1, 1, cfg.samples_per_ascan)
    env = np.exp(-4 * math.log(2) * (nu * cfg.sweep_k_span_per_mm / 2
                                     / cfg.source_fwhm_k_per_mm) ** 2)
    shot_var = shot**2 * env
    total_var = shot_var + rx**2 + rin**2 * env**2 + quant**2
    # the shot-limited SNR grows with S (signal² ∝ S², shot ∝ S); weight each sample by S
    fraction = float(np.sum(env * env / total_var) / np.sum(env * env / shot_var))
    return DetectorBudget(
        unit_fringe_counts=cfg.sim_counts_unit_reflectance, shot_counts=shot,
        receiver_counts=rx, rin_counts=rin, quantization_counts=quant,
        residual_reference_counts=math.sqrt(cm) * i_ref_peak * gain,
        noise_bandwidth_hz=enbw, electrons_per_sweep=electrons,
        sensitivity_shot_limited_db=10 * math.log10(electrons),
        sensitivity_db=10 * math.log10(electrons * fraction),
    )


@dataclass(frozen=True)
class VolumeLayer:
    """A scattering volume along each A-scan, as a complex depth profile on a uniform grid of
    optical depth: sample j of A-scan a lies at depth_mm[a] + j·dz_mm (air-equivalent, from the
    zero delay) with complex amplitude profile[a, j] (√reflectance from the eye model; counts
    once `SpectralModel.volume_counts` has scaled it). depth_mm is nan where the beam meets no
    such layer. The profile's phase is that of the scatterer's fringe at the centre wavenumber
    re the layer's front, so its modulus and phase are the eye's, not the sweep's."""

    depth_mm: NDArray[np.float64]  # (A-scans,)
    profile: NDArray[np.complex64]  # (A-scans, J)
    dz_mm: float
    # samples filled per A-scan (None: all J); the FFT need only span the longest
    count: NDArray[np.int64] | None = None
    # counts per √reflectance at the first and last sample (None: the profile is in counts)
    gain0: NDArray[np.float32] | None = None
    gain1: NDArray[np.float32] | None = None


# Volume synthesis (a non-uniform FFT of type 2, after Dutt & Rokhlin, SIAM J. Sci. Comput. 14,
# 1368 (1993), with the "exponential of semicircle" kernel of Barnett, Magland & af Klinteberg,
# SIAM J. Sci. Comput. 41, C479 (2019)): NUFFT_TAPS = 6 taps on a grid oversampled ≥ 2× give a
# relative error ≈ 1e-5 (measured in tests/test_oct_speckle.py), far below the noise.
NUFFT_TAPS = 6  # _volume_numba unrolls exactly 6
NUFFT_BETA = 2.30 * NUFFT_TAPS  # the kernel's width parameter for 2× oversampling (Barnett 2019)


def _es_kernel(t: NDArray) -> tuple[NDArray, NDArray]:
    """The kernel φ(t) = exp(β(√(1 − (2t/W)²) − 1)) on |t| < W/2 (grid units) and dφ/dt."""
    half = NUFFT_TAPS / 2
    u = np.clip(1 - (np.asarray(t, dtype=float) / half) ** 2, 0.0, None)
    root = np.sqrt(u)
    val = np.where(u > 0, np.exp(NUFFT_BETA * (root - 1)), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        der = np.where(u > 1e-12, -val * NUFFT_BETA * t / (half**2 * root), 0.0)
    return val, der


@dataclass(frozen=True)
class _VolumeTables:
    """For one layer length J and grid spacing dz: the FFT length M (≥ 2J), the deapodization
    1/Φ(2πm/M) of each mode m = j − J/2, and each raw sample's first tap and W weights (and their
    x-derivatives) at its nominal x_s = 2·(k_s − k_c)·dz."""

    fft_length: int
    inv_kernel_ft: NDArray[np.complex64]  # (J,)
    first_tap: NDArray[np.int64]  # (N,)
    weights: NDArray[np.float32]  # (N, W)
    dweights: NDArray[np.float32]  # (N, W) per radian of x


def _volume_tables(two_dk: NDArray, length: int, dz_mm: float) -> _VolumeTables:
    m_len = 1 << max(math.ceil(math.log2(2 * length)), 4)
    h = 2 * math.pi / m_len
    # Φ(ω) = ∫ φ(t)·cos(ωt) dt over the kernel's support (Gauss–Legendre, 64 nodes: exact to
    # float64 rounding for this smooth kernel)
    nodes, wq = np.polynomial.legendre.leggauss(64)
    t = nodes * NUFFT_TAPS / 2
    phi_t, _ = _es_kernel(t)
    modes = np.arange(length) - length // 2
    ft = (wq * phi_t * NUFFT_TAPS / 2) @ np.cos(np.outer(t, modes * h))
    x = two_dk.astype(float) * dz_mm  # 2·(k − k_c)·dz, radians per grid step of depth
    if np.max(np.abs(x)) >= math.pi:
        raise ValueError(f"volume grid dz {dz_mm} mm is coarser than the depth pixel")
    s = x / h
    first = np.floor(s).astype(np.int64) - NUFFT_TAPS // 2 + 1
    taps = first[:, None] + np.arange(NUFFT_TAPS)
    val, der = _es_kernel(s[:, None] - taps)
    return _VolumeTables(
        fft_length=m_len, inv_kernel_ft=(1.0 / ft).astype(np.complex64),
        first_tap=np.mod(first, m_len), weights=val.astype(np.float32),
        dweights=(der / h).astype(np.float32),
    )


class SpectralModel:
    """The simulated engine's fixed per-sample tables (true k of each sample, source spectrum,
    dispersion mismatch, background, noise) and the synthesis of raw A-scans from reflectors."""

    def __init__(self, cfg: OctConfig, seed: int = 0, noise: bool = True) -> None:
        """`noise=False`: no shot, receiver or RIN noise (the 12-bit rounding stays), for
        measuring what the processing itself does (`sim.psf`)."""
        self.cfg = cfg
        n = cfg.samples_per_ascan
        self.samples = n
        self.kappa = true_kappa(cfg)  # true normalized k of each sample (re the nominal span)
        self.k_c = cfg.center_k_per_mm
        dk = self.kappa * cfg.sweep_k_span_per_mm / 2  # k_n − k_c (1/mm)
        self.k_mm = self.k_c + dk
        env = np.exp(-4 * math.log(2) * (dk / cfg.source_fwhm_k_per_mm) ** 2)
        phi = cfg.sim_dispersion_c2_rad * self.kappa**2 + cfg.sim_dispersion_c3_rad * self.kappa**3
        self.two_dk = (2 * dk).astype(np.float32)
        self.phi = phi.astype(np.float32)
        # its derivative per raw sample, for each A-scan's jittered sweep k(n + δ_a)
        self.d_two_dk = np.gradient(2 * dk).astype(np.float32)
        self.jitter_samples = cfg.sim_klin_jitter_samples
        # a stream of its own, so that the jitter leaves the noise draws as they were
        self.jitter_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x717E]))
        self.env = env.astype(np.float32)
        # background: the receiver's offset, the reference spectrum left after balancing, and a
        # stray reflection inside the interferometer (a fixed fringe in every A-scan)
        self.budget = detector_budget(cfg)
        b = self.budget
        zf = cfg.sim_fixed_pattern_depth_mm
        fixed = cfg.sim_fixed_pattern_counts * np.cos(2 * self.k_mm * zf + phi)
        self.base = (cfg.sim_offset_counts + env * (b.residual_reference_counts + fixed)).astype(
            np.float32
        )
        # per-sample noise (quantization comes from the rounding itself): shot ∝ √S, RIN ∝ S
        self.sigma = np.sqrt(
            b.receiver_counts**2 + b.shot_counts**2 * env + b.rin_counts**2 * env**2
        ).astype(np.float32)
        if not noise:
            self.sigma[:] = 0
        # counter-based noise: each acquisition takes the next 2⁴⁰ counter values of this seed's
        # stream, so no two acquisitions (up to 2²⁴ of them) share noise
        seq = np.random.SeedSequence([seed, 0x5EC7])
        self._noise_key = int(seq.generate_state(1, np.uint64)[0])
        self.acquisitions = 0
        self.top = np.float32(cfg.adc_max)
        self._volume_cache: dict[tuple[int, float], _VolumeTables] = {}

    def sweep_shifts(self, ascans: int) -> NDArray[np.float32]:
        """Each A-scan's sweep timing error δ_a (raw samples, Gaussian, rms
        `sim_klin_jitter_samples`): the trigger / sample-clock jitter between sweeps."""
        if self.jitter_samples == 0:
            return np.zeros(ascans, dtype=np.float32)
        return (self.jitter_samples * self.jitter_rng.standard_normal(ascans)).astype(np.float32)

    # ----------------------------------------------------------------------------- amplitudes
    def depth_factor(self, depth_mm: NDArray) -> NDArray:
        """Sensitivity vs optical depth: the source's roll-off (−6 dB at `sim_rolloff_6db_mm`) and
        the receiver's low-pass at the fringe's frequency. Nothing is cut at the window's edge: a
        reflector beyond it makes a fringe above the digitizer's Nyquist rate, which the sampling
        folds back to 2·window − z (as on the rig), attenuated only by the receiver (−3 dB at the
        edge for a 400 MHz receiver at 800 MS/s). A reflector in front of the zero delay shows as
        its mirror image at |z|."""
        z = np.abs(depth_mm)
        rolloff = np.exp(-math.log(2) * (z / self.cfg.sim_rolloff_6db_mm) ** 2)
        return rolloff * receiver_response(self.cfg, fringe_frequency_hz(self.cfg, z))

    def amplitude_counts(self, reflectance: NDArray, depth_mm: NDArray) -> NDArray:
        """Fringe amplitude (counts) of reflectors with these (effective) reflectances."""
        return self.cfg.sim_counts_unit_reflectance * np.sqrt(reflectance) * self.depth_factor(
            depth_mm
        )

    # ------------------------------------------------------------------------------ synthesis
    def next_noise_key(self) -> int:
        """The counter-based generator's start for the next acquisition (fresh noise each time;
        the same seed gives the same sequence of acquisitions: deterministic tests)."""
        key = (self._noise_key + (self.acquisitions << 40)) & ((1 << 64) - 1)
        self.acquisitions += 1
        return key

    def volume_counts(self, layer: VolumeLayer) -> VolumeLayer:
        """The layer with its √reflectance → counts gains: counts_unit × the depth factor
        (roll-off, receiver) at its first and last sample, applied linearly in j in between
        (the factor changes by < 1 % over a 2 mm layer at `sim_rolloff_6db_mm` 7 mm)."""
        n = layer.profile.shape[1]
        z0 = np.nan_to_num(layer.depth_mm)
        unit = self.cfg.sim_counts_unit_reflectance
        g0 = unit * self.depth_factor(z0)
        g1 = unit * self.depth_factor(z0 + (n - 1) * layer.dz_mm)
        return dataclasses.replace(layer, gain0=g0.astype(np.float32),
                                   gain1=g1.astype(np.float32))

    def _tables(self, length: int, dz_mm: float) -> _VolumeTables:
        key = (length, float(dz_mm))
        t = self._volume_cache.get(key)
        if t is None:
            t = self._volume_cache[key] = _volume_tables(self.two_dk, length, dz_mm)
        return t

    def _add_volume(self, layer: VolumeLayer, shift: NDArray, acc: NDArray) -> None:
        """Add one layer's fringes to `acc` (A-scans, samples): the profile's spectrum by FFT on
        a uniform grid, interpolated to each sample's true k (a type-2 NUFFT). A-scans are
        grouped by their profile's length (the next power of two, ≥ 64), so that each FFT spans
        only what its A-scans hold (the thin central stroma beside the long oblique periphery)."""
        ok = ~np.isnan(layer.depth_mm)
        full = layer.profile.shape[1]
        if layer.count is None:
            self._add_volume_rows(layer, np.flatnonzero(ok), full, shift, acc)
            return
        count = np.where(ok, layer.count, 0)
        bucket = 1 << np.maximum(np.ceil(np.log2(np.maximum(count, 1))), 6).astype(np.int64)
        for length in np.unique(bucket[count > 0]):
            rows = np.flatnonzero((bucket == length) & (count > 0))
            self._add_volume_rows(layer, rows, min(int(length), full), shift, acc)

    def _add_volume_rows(self, layer: VolumeLayer, rows: NDArray, length: int, shift: NDArray,
                         acc: NDArray) -> None:
        """`_add_volume` for these A-scans, their profiles' first `length` samples."""
        import scipy.fft

        if rows.size == 0:
            return
        prof = np.asarray(layer.profile, dtype=np.complex64)
        n_a = prof.shape[0]
        t = self._tables(length, layer.dz_mm)
        m_len, half = t.fft_length, length // 2
        zc = layer.depth_mm[rows] + half * layer.dz_mm  # mode 0's depth
        theta0 = np.mod(2 * self.k_c * zc, 2 * math.pi).astype(np.float32)
        ones = np.ones(n_a, dtype=np.float32)
        g0 = ones if layer.gain0 is None else np.asarray(layer.gain0, dtype=np.float32)
        g1 = ones if layer.gain1 is None else np.asarray(layer.gain1, dtype=np.float32)
        spec = np.zeros((rows.size, m_len), dtype=np.complex64)
        if HAVE_NUMBA:
            _volume_fill_numba(prof, rows, g0, g1, t.inv_kernel_ft, half, spec)
        else:  # pragma: no cover - numpy fallback
            ramp = (np.arange(length) / max(prof.shape[1] - 1, 1)).astype(np.float32)
            gain = g0[rows, None] + (g1 - g0)[rows, None] * ramp
            spec[:, np.mod(np.arange(length) - half, m_len)] = (prof[rows, :length] * gain
                                                                * t.inv_kernel_ft)
        grid = scipy.fft.ifft(spec, axis=1, norm="forward", workers=1, overwrite_x=True)
        shift = np.asarray(shift)[rows]
        zc32 = zc.astype(np.float32)
        dz = np.float32(layer.dz_mm)
        if HAVE_NUMBA:
            # (grid point, A-scan), padded rows (see _PAD)
            g = np.empty((m_len + NUFFT_TAPS, 2, rows.size + _PAD), dtype=np.float32)
            _split_transposed_numba(grid, g)
            _volume_numba(self.two_dk, self.phi, self.d_two_dk, shift, zc32, theta0, g,
                          t.first_tap, t.weights, t.dweights, dz, rows, acc)
        else:  # pragma: no cover - numpy fallback, slow
            taps = (t.first_tap[:, None] + np.arange(NUFFT_TAPS)) % m_len
            g = grid.T[taps]  # (N, W, A)
            dx = self.d_two_dk[:, None] * dz * shift[None, :]  # (N, A)
            val = (np.einsum("nw,nwa->na", t.weights, g)
                   + dx * np.einsum("nw,nwa->na", t.dweights, g))
            th = theta0 + (self.two_dk[:, None] + shift[None, :] * self.d_two_dk[:, None]) * zc32
            th = th + self.phi[:, None]
            acc[rows] += (np.cos(th) * val.real - np.sin(th) * val.imag).T

    def synthesize(
        self, depth_mm: NDArray, amp_counts: NDArray, out: NDArray[np.uint16] | None = None,
        volume: Sequence[VolumeLayer] = (),
    ) -> NDArray[np.uint16]:
        """Raw samples (A-scans, N) uint16 for reflectors at optical depths `depth_mm` (A-scans,
        C) with fringe amplitudes `amp_counts` (A-scans, C; 0 = absent), plus the scattering
        `volume` layers (profiles in counts: `volume_counts`)."""
        depth = np.asarray(depth_mm, dtype=np.float64)
        amp = np.asarray(amp_counts, dtype=np.float32)
        if depth.ndim != 2 or depth.shape != amp.shape:
            raise ValueError(f"depth {depth.shape} and amplitude {amp.shape} must be (A-scans, C)")
        n_a = depth.shape[0]
        if out is None:
            out = np.empty((n_a, self.samples), dtype=np.uint16)
        # 2·k_c·z is large (≈1.2e4 rad/mm): reduce it in float64, leave the small part to float32
        theta0 = np.mod(2 * self.k_c * depth, 2 * math.pi).astype(np.float32)
        d32 = depth.astype(np.float32)
        key = self.next_noise_key()
        acc = np.empty((n_a, self.samples), dtype=np.float32)
        shift = self.sweep_shifts(n_a)
        if HAVE_NUMBA:
            k_row = np.empty(self.samples, dtype=np.float32)
            _fringes_numba(self.two_dk, self.phi, self.d_two_dk, shift, d32, theta0, amp, acc,
                           k_row)
            for layer in volume:
                self._add_volume(layer, shift, acc)
            _quantize_numba(acc, self.env, self.base, self.sigma, np.uint64(key), self.top, out)
        else:  # pragma: no cover - numpy fallback, slow
            acc[:] = 0
            for c in range(depth.shape[1]):
                rows = amp[:, c] != 0
                if np.any(rows):
                    sh = shift[rows, None]
                    x = (theta0[rows, c, None] + (self.two_dk + sh * self.d_two_dk)
                         * d32[rows, c, None] + self.phi)
                    acc[rows] += amp[rows, c, None] * np.cos(x)
            for layer in volume:
                self._add_volume(layer, shift, acc)
            noise = _noise_numpy(key, n_a, self.samples)
            v = np.floor(self.base + self.env * acc + self.sigma * noise + 0.5)
            out[:] = np.clip(v, 0, self.top).astype(np.uint16)
        return out

    def mirror(self, depth_mm: float, ascans: int = 64, reflectance: float | None = None
               ) -> NDArray[np.uint16]:
        """A calibration measurement: a mirror (behind an ND filter) at one optical depth."""
        r = self.cfg.sim_mirror_reflectance if reflectance is None else reflectance
        depth = np.full((ascans, 1), float(depth_mm))
        amp = self.amplitude_counts(np.full((ascans, 1), r), depth)
        return self.synthesize(depth, amp)


def true_kappa(cfg: OctConfig) -> NDArray[np.float64]:
    """The simulated source's true normalized wavenumber κ(ν) of each raw sample, in units of the
    nominal half-span (κ = ±r at the sweep's ends, r = `sim_klin_span_ratio`):

        s(ν) = sin(α·ν)/sin(α)                  a filter driven sinusoidally (α: drive phase at the
                                                sweep's end; a MEMS tunable filter's k follows its
                                                drive, k ∝ sin ωt, over part of each period)
        κ(ν) = r·[P(s(ν)) + a·sin(π·c·(ν + 1))]  P: `sim_klin_coeffs`, a polynomial distortion;
                                                the ripple (a: amplitude, c: cycles per sweep)

    Neither s nor the ripple is a polynomial: calibration must fit, not re-find, them."""
    n = cfg.samples_per_ascan
    nu = np.linspace(-1.0, 1.0, n)
    alpha = cfg.sim_klin_drive_rad
    s = np.sin(alpha * nu) / math.sin(alpha) if alpha > 0 else nu
    ripple = cfg.sim_klin_ripple_samples * 2.0 / (n - 1)  # samples → κ units (2/(N−1) per sample)
    kappa = np.polynomial.polynomial.polyval(s, np.asarray(cfg.sim_klin_coeffs, dtype=float))
    kappa = cfg.sim_klin_span_ratio * (
        kappa + ripple * np.sin(math.pi * cfg.sim_klin_ripple_cycles * (nu + 1.0))
    )
    if not np.all(np.diff(kappa) > 0):
        raise ValueError(
            f"the simulated sweep (sim_klin_coeffs {cfg.sim_klin_coeffs}, drive "
            f"{alpha} rad, ripple {cfg.sim_klin_ripple_samples} samples) is not monotonic"
        )
    return kappa


def mirror_pair(
    cfg: OctConfig, depths_mm: Sequence[float] = (1.2, 3.2), seed: int = 0
) -> tuple[NDArray[np.uint16], ...]:
    """Simulated mirror measurements at these optical depths, as `oct.calibration.calibrate_oct`
    takes them from the rig: the reference arm moved between them by the depths' differences (the
    known displacements that set the depth scale)."""
    model = SpectralModel(cfg, seed)
    return tuple(model.mirror(float(d)) for d in depths_mm)


def measure_sensitivity(
    cfg: OctConfig, depth_mm: float = 1.0, reflectance: float | None = None,
    ascans: int = 512, seed: int = 0,
) -> dict[str, float]:
    """Sensitivity as a rig measures it, through `octbot.oct.processing.Processor`: a mirror of
    known reflectance (`sim_mirror_reflectance`: the ND attenuation) at `depth_mm`, its peak power
    over the noise floor's variance (the same bins of an acquisition with no reflector), plus the
    attenuation: SNR_dB − 10·log10(R). Returns the figures in dB with the model's beside them."""
    from octbot.oct.processing import Processor

    r = cfg.sim_mirror_reflectance if reflectance is None else reflectance
    model = SpectralModel(cfg, seed)
    proc = Processor(cfg)
    bg = model.base.astype(float)
    x = np.abs(proc.complex_depth(model.mirror(depth_mm, ascans, r), background=bg)) ** 2
    dark = model.synthesize(np.zeros((ascans, 1)), np.zeros((ascans, 1)))
    n = proc.complex_depth(dark, background=bg)
    px = round(depth_mm / proc.pixel_mm)
    peak = float(x[:, px - 3 : px + 4].max(axis=1).mean())
    lo, hi = max(px - 100, 20), min(px + 100, cfg.depth_pixels)
    floor = n[:, lo:hi]
    noise = float(np.mean(np.abs(floor - floor.mean(axis=0)) ** 2))
    snr_db = 10 * math.log10(peak / noise)
    b = model.budget
    # what the processing gives up against the model's matched-filter figure: the window is no
    # matched filter for a Gaussian spectrum under shot noise (∝ S), and the mirror's roll-off
    from octbot.oct.processing import window_values

    w = window_values(cfg.window, cfg.samples_per_ascan)
    env = model.env.astype(float)
    var = model.sigma.astype(float) ** 2 + 1 / 12
    window_loss = float(np.sum(w * env) ** 2 / np.sum(w * w * var) / np.sum(env * env / var))
    depth_loss = float(model.depth_factor(np.array(depth_mm))) ** 2
    return {
        "sensitivity_measured_db": snr_db - 10 * math.log10(r),
        "mirror_snr_db": snr_db,
        "attenuation_db": -10 * math.log10(r),
        "sensitivity_model_db": b.sensitivity_db,
        "sensitivity_model_shot_limited_db": b.sensitivity_shot_limited_db,
        "window_loss_db": 10 * math.log10(window_loss),
        "depth_loss_db": 10 * math.log10(depth_loss),
        "depth_mm": depth_mm,
    }

