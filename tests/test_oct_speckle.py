"""Volume scattering (issue 12 item 5): the NUFFT synthesis of a layer equals the direct fringe
sum, leaves no spur, gives fully developed (Rayleigh) speckle where the old sparse scatterers did
not, an image brightness that does not depend on the scatterer grid, and an eye-fixed pattern."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from octbot.oct import config as oct_config
from octbot.oct import scan
from octbot.oct.processing import Processor
from octbot.sim import psf
from octbot.sim import spectra as S
from octbot.sim.digitizer import SimDigitizer, aligned_geometry, static_geometry
from octbot.sim.eye_model import EyeModel

CFG = oct_config.default()
RAYLEIGH_CONTRAST = math.sqrt(4 / math.pi - 1)  # std/mean of a Rayleigh amplitude: 0.5227


def _direct(model: S.SpectralModel, layer: S.VolumeLayer, shift: np.ndarray) -> np.ndarray:
    """The layer as discrete reflectors, summed in float64 (the reference)."""
    n_a, n_j = layer.profile.shape
    j = np.arange(n_j)
    modes = j - n_j // 2
    out = np.zeros((n_a, model.samples))
    for a in range(n_a):
        z = layer.depth_mm[a] + j * layer.dz_mm
        k = (model.two_dk.astype(float) + shift[a] * model.d_two_dk.astype(float)) / 2 + model.k_c
        # the profile's phase is re the centre wavenumber, mode by mode (VolumeLayer)
        ph = np.angle(layer.profile[a]) - 2 * model.k_c * modes * layer.dz_mm
        arg = 2 * k[:, None] * z[None, :] + model.phi.astype(float)[:, None] + ph[None, :]
        out[a] = (np.abs(layer.profile[a])[None, :] * np.cos(arg)).sum(axis=1)
    return out


def test_volume_synthesis_is_the_direct_fringe_sum():
    model = S.SpectralModel(CFG, seed=1, noise=False)
    rng = np.random.default_rng(0)
    n_a, n_j = 32, 128
    prof = (rng.standard_normal((n_a, n_j)) + 1j * rng.standard_normal((n_a, n_j))) * 3
    layer = S.VolumeLayer(rng.uniform(0.5, 6.0, n_a), prof.astype(np.complex64), 0.004)
    shift = (0.1 * rng.standard_normal(n_a)).astype(np.float32)  # 2× the rig's jitter
    acc = np.zeros((n_a, model.samples), dtype=np.float32)
    model._add_volume(layer, shift, acc)
    ref = _direct(model, layer, shift)
    err = math.sqrt(np.mean((acc - ref) ** 2) / np.mean(ref**2))
    # measured 9.1e-5 rms: the float32 phase (the discrete reflectors' kernel gives 7.3e-5 on
    # the same scatterers) and the jitter's second order
    assert err < 2e-4
    # the test can fail: without the jitter's first-order term inside the layer (the kernel's
    # x-derivative weights zeroed; the layer's own depth still jittered) the error is ≥ 10×
    key = (n_j, 0.004)
    t = model._volume_cache[key]
    model._volume_cache[key] = dataclasses.replace(t, dweights=np.zeros_like(t.dweights))
    acc0 = np.zeros_like(acc)
    model._add_volume(layer, shift, acc0)
    assert math.sqrt(np.mean((acc0 - ref) ** 2) / np.mean(ref**2)) > 10 * err


@pytest.mark.parametrize("depth_mm", [0.6, 2.3, 4.1, 5.9])
def test_volume_synthesis_leaves_no_spur(depth_mm: float):
    """A single scatterer drawn through the volume path, processed noise-free on a linear sweep
    (the resampler's own images far below −60 dB): nothing above −60 dB re its peak outside its
    PSF (the processing's ghost criterion, tests/test_oct_psf.py)."""
    cfg = psf.noise_free(psf.linear_sweep(CFG))
    model = S.SpectralModel(cfg, seed=3, noise=False)
    proc = Processor(cfg)
    n_a, n_j = 16, 128
    prof = np.zeros((n_a, n_j), dtype=np.complex64)
    prof[:, 37] = 300.0  # ≈ the mirror's fringe: well inside the ADC, far above the rounding
    z0 = depth_mm - 37 * 0.004
    raw = model.synthesize(np.zeros((n_a, 1)), np.zeros((n_a, 1)),
                           volume=(S.VolumeLayer(np.full(n_a, z0), prof, 0.004),))
    x = proc.complex_depth(raw, background=model.base.astype(float)).mean(axis=0)
    level, where = psf.spur_db(x)
    assert level < -60.0, (depth_mm, where)
    peak = int(np.argmax(np.abs(x)))
    assert peak * proc.pixel_mm == pytest.approx(depth_mm, abs=proc.pixel_mm)


def _iris_amplitudes(dig: SimDigitizer, bscans: range) -> np.ndarray:
    """|X| of the iris's first 20 px (108 µm) below its front, A-scans 2.6–4.5 mm from the apex,
    each depth row normalized by its mean (the attenuation, the gate)."""
    proc = Processor(CFG)
    r = scan.raster(CFG, ascans=512, bscans=64)
    vals = []
    for b in bscans:
        raw = dig.read(r, b, 0.0)
        _, beam, apex, axis, x_zd, x_f, _ = dig._ascan_scene(r, b, 0.0)
        refl = dig.eye.trace(beam, apex, axis, x_zd, x_f)
        x = proc.complex_depth(raw.data, background=dig.spectra.base.astype(float))
        rho = np.hypot(*(beam - apex[:, 1:]).T)
        front = refl.volume[1].depth_mm
        for a in np.flatnonzero((rho > 2.6) & (rho < 4.5)):
            f = round(front[a] / proc.pixel_mm)
            vals.append(np.abs(x[a, f + 4 : f + 24]))
    return np.array(vals)


def test_iris_speckle_is_fully_developed():
    dig = SimDigitizer(CFG, static_geometry(aligned_geometry()), seed=1)
    v = _iris_amplitudes(dig, range(40, 48))
    v = v / v.mean(axis=0)
    # measured 0.523–0.525 (Rayleigh 0.5227); the old model's 5 scatterers per A-scan: 2.64
    assert float(v.std() / v.mean()) == pytest.approx(RAYLEIGH_CONTRAST, abs=0.02)


def test_sparse_scatterers_fail_the_speckle_test():
    """The test can fail: the old model's iris (5 point scatterers per A-scan, Rayleigh
    strengths, uniform in its 0.47 mm optical depth) through the same synthesis and processing."""
    model = S.SpectralModel(CFG, seed=2)
    proc = Processor(CFG)
    rng = np.random.default_rng(5)
    n_a, front = 512, 4.0
    depth = front + rng.uniform(0, 0.47, (n_a, 5))
    amp = 200 * np.sqrt(rng.exponential(size=(n_a, 5)))
    x = np.abs(proc.complex_depth(model.synthesize(depth, amp),
                                  background=model.base.astype(float)))
    f = round(front / proc.pixel_mm)
    v = x[:, f + 4 : f + 24]
    v = v / v.mean(axis=0)
    assert float(v.std() / v.mean()) > RAYLEIGH_CONTRAST + 0.3


def test_brightness_does_not_depend_on_the_scatterer_grid():
    """Backscatter per mm, not per scatterer: halving the field's depth and lateral spacing (8×
    the scatterers per resolution cell) leaves the iris's mean intensity as it was."""
    means = []
    for dz, lateral in ((0.004, 0.010), (0.002, 0.005)):
        dig = SimDigitizer(CFG, static_geometry(aligned_geometry()), seed=1)
        dig.eye = EyeModel(CFG, field_dz_mm=dz, field_lateral_mm=lateral)
        means.append(float(np.mean(_iris_amplitudes(dig, range(40, 44)) ** 2)))
    # measured: within 0.2 dB (the two fields are different speckle realizations)
    assert 10 * math.log10(means[1] / means[0]) == pytest.approx(0.0, abs=0.5)


def test_speckle_is_eye_fixed():
    """The same spot on the eye gives the same speckle, wherever the eye is; 40 µm away (about
    the spot size) it is another."""
    model = EyeModel(CFG)
    apex = np.array([440.0, -31.5, 400.0])
    beam = np.stack([apex[1] + np.linspace(2.6, 4.0, 64), np.full(64, apex[2])], axis=1)

    def iris(shift_yz: tuple[float, float], beam_shift: float = 0.0) -> np.ndarray:
        d = np.array([0.0, *shift_yz])
        refl = model.trace(beam + d[1:] + [beam_shift, 0.0], apex + d, None, apex[0] - 1.0,
                           apex[0])
        return refl.volume[1].profile[:, :100]

    base = iris((0.0, 0.0))
    moved = iris((0.73, -0.41))  # eye and beam moved together
    other = iris((0.0, 0.0), beam_shift=0.04)

    def corr(a: np.ndarray, b: np.ndarray) -> float:
        return float(abs(np.vdot(a, b)) / math.sqrt(np.vdot(a, a).real * np.vdot(b, b).real))

    assert corr(base, moved) > 0.999
    assert corr(base, other) < 0.5
