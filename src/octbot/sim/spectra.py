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
- A_m = counts_unit·√R_m·(sensitivity roll-off at |z_m|)·(confocal gate)·(anti-alias filter): the
  fringe amplitude in ADC counts; the roll-off of a swept source follows its coherence length,
  modelled as a Gaussian that falls by 6 dB at `sim_rolloff_6db_mm`;
- φ(κ) = c2·κ² + c3·κ³: the arms' dispersion mismatch (the truth that calibration must find);
- noise: receiver + ADC noise (white) and shot noise ∝ √S(k) from the reference light.

Samples are rounded and clipped to 12 bits and stored in uint16, as the AlazarTech card delivers.

Speed: the reflector sum runs in one numba kernel with a vectorizable cosine (range reduction to
[−π, π] and a degree-14 even polynomial: error < 5e-6), so a 512-A-scan B-scan with ~10 reflectors
per A-scan costs a few ms; noise comes from a bank drawn once (rng draws cost ≈11 ns per sample,
which alone would be 15 ms per B-scan) at a random offset per A-scan.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import OctConfig
from octbot.oct.processing import HAVE_NUMBA

if HAVE_NUMBA:
    import numba

NOISE_BANK = 1 << 20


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
                    x = t0 + k_row[s] * d + phi[s]
                    q = x * _INV_2PI
                    r = q - np.floor(q + _HALF)
                    y = r * _2PI
                    y2 = y * y
                    p = _C7
                    p = p * y2 + _C6
                    p = p * y2 + _C5
                    p = p * y2 + _C4
                    p = p * y2 + _C3
                    p = p * y2 + _C2
                    p = p * y2 + _C1
                    p = p * y2 + _ONE
                    acc[s] += A * p

    @numba.njit(nogil=True, fastmath=True, cache=True)
    def _quantize_numba(acc, env, base, sigma, bank, offsets, top, out):  # type: ignore[no-untyped-def]
        n_a, n_s = acc.shape
        for a in range(n_a):
            o = offsets[a]
            for s in range(n_s):
                v = base[s] + env[s] * acc[a, s] + sigma[s] * bank[o + s]
                v = np.floor(v + np.float32(0.5))
                v = min(max(v, np.float32(0.0)), top)
                out[a, s] = np.uint16(v)


class SpectralModel:
    """The simulated engine's fixed per-sample tables (true k of each sample, source spectrum,
    dispersion mismatch, background, noise) and the synthesis of raw A-scans from reflectors."""

    def __init__(self, cfg: OctConfig, seed: int = 0) -> None:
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
        # background: the receiver's offset, the residual reference spectrum, and a stray
        # reflection inside the interferometer (a fixed fringe in every A-scan)
        zf = cfg.sim_fixed_pattern_depth_mm
        fixed = cfg.sim_fixed_pattern_counts * np.cos(2 * self.k_mm * zf + phi)
        self.base = (cfg.sim_offset_counts + env * (cfg.sim_reference_counts + fixed)).astype(
            np.float32
        )
        self.sigma = np.sqrt(
            cfg.sim_detector_noise_counts**2 + cfg.sim_shot_noise_counts**2 * env
        ).astype(np.float32)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EC7]))
        self.bank = rng.standard_normal(NOISE_BANK + n, dtype=np.float32)
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0xD161]))
        self.top = np.float32(cfg.adc_max)

    def sweep_shifts(self, ascans: int) -> NDArray[np.float32]:
        """Each A-scan's sweep timing error δ_a (raw samples, Gaussian, rms
        `sim_klin_jitter_samples`): the trigger / sample-clock jitter between sweeps."""
        if self.jitter_samples == 0:
            return np.zeros(ascans, dtype=np.float32)
        return (self.jitter_samples * self.jitter_rng.standard_normal(ascans)).astype(np.float32)

    # ----------------------------------------------------------------------------- amplitudes
    def depth_factor(self, depth_mm: NDArray) -> NDArray:
        """Sensitivity vs optical depth: the source's roll-off (−6 dB at `sim_rolloff_6db_mm`) and
        the receiver's anti-alias low-pass, which removes what lies beyond the depth window
        (a reflector in front of the zero delay shows as its mirror image at |z|)."""
        z = np.abs(depth_mm)
        rolloff = np.exp(-math.log(2) * (z / self.cfg.sim_rolloff_6db_mm) ** 2)
        edge = self.cfg.depth_window_mm
        with np.errstate(over="ignore"):
            antialias = 1.0 / (1.0 + np.exp((z - edge) / 0.05))
        return rolloff * antialias

    def amplitude_counts(self, reflectance: NDArray, depth_mm: NDArray) -> NDArray:
        """Fringe amplitude (counts) of reflectors with these (effective) reflectances."""
        return self.cfg.sim_counts_unit_reflectance * np.sqrt(reflectance) * self.depth_factor(
            depth_mm
        )

    # ------------------------------------------------------------------------------ synthesis
    def synthesize(
        self, depth_mm: NDArray, amp_counts: NDArray, out: NDArray[np.uint16] | None = None
    ) -> NDArray[np.uint16]:
        """Raw samples (A-scans, N) uint16 for reflectors at optical depths `depth_mm` (A-scans,
        C) with fringe amplitudes `amp_counts` (A-scans, C; 0 = absent)."""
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
        offsets = self.rng.integers(0, NOISE_BANK, size=n_a).astype(np.int64)
        acc = np.empty((n_a, self.samples), dtype=np.float32)
        shift = self.sweep_shifts(n_a)
        if HAVE_NUMBA:
            k_row = np.empty(self.samples, dtype=np.float32)
            _fringes_numba(self.two_dk, self.phi, self.d_two_dk, shift, d32, theta0, amp, acc,
                           k_row)
            _quantize_numba(acc, self.env, self.base, self.sigma, self.bank, offsets, self.top,
                            out)
        else:  # pragma: no cover - numpy fallback, slow
            acc[:] = 0
            for c in range(depth.shape[1]):
                rows = amp[:, c] != 0
                if np.any(rows):
                    sh = shift[rows, None]
                    x = (theta0[rows, c, None] + (self.two_dk + sh * self.d_two_dk)
                         * d32[rows, c, None] + self.phi)
                    acc[rows] += amp[rows, c, None] * np.cos(x)
            noise = self.bank[offsets[:, None] + np.arange(self.samples)]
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
