"""Calibration recovers the simulated engine's sweep, dispersion and depth scale, against a known
truth that is not the polynomial the calibration fits (a sine-driven sweep with a ripple, jitter
between sweeps, a true k-span 2 % off the nominal), and the processing's defaults are identity:
returning them, or the nominal depth scale, or a cubic, fails these tests."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.fft

from octbot import config
from octbot.oct import config as oct_config
from octbot.oct.calibration import calibrate_oct, klin_from_mirrors, peak_pixel
from octbot.oct.processing import Processor, kappa_of_raw, pixel_mm, raw_nu
from octbot.sim.spectra import SpectralModel, mirror_pair, true_kappa

SHIPPED = oct_config.default()  # the built-in rig: identity defaults + sim-oct-calibration.toml
TRUTH = dataclasses.replace(
    SHIPPED,
    sim_klin_coeffs=(-0.04, 1.02, 0.04, -0.02),
    sim_klin_drive_rad=0.6,
    sim_klin_ripple_samples=0.6,
    sim_klin_ripple_cycles=2.5,
    sim_klin_span_ratio=1.02,  # the true sweep is 2 % wider than depth_window_mm says
    sim_dispersion_c2_rad=-15.0,
    sim_dispersion_c3_rad=9.0,
)
POSITIONS = (1.2, 3.2)  # mm: the reference arm moved 2.0 mm between the two measurements
IDENTITY = {"klin_coeffs": (0.0, 1.0), "dispersion_c2_rad": 0.0, "dispersion_c3_rad": 0.0}


@pytest.fixture(scope="module")
def result() -> dict:
    return calibrate_oct(mirror_pair(TRUTH, POSITIONS, seed=4), positions_mm=POSITIONS, cfg=TRUTH,
                         source="simulated mirror")


def phase_error_rad(cfg, klin_coeffs, z_mm: float = 6.0) -> float:
    """rms over the sweep of the fringe-phase error 2·z·δk that this k-linearization leaves at
    depth z (δk: its κ minus the true κ, normalized as the calibration normalizes, to ±1)."""
    truth = true_kappa(cfg) / cfg.sim_klin_span_ratio
    err = kappa_of_raw(klin_coeffs, cfg.samples_per_ascan) - truth
    return float(np.sqrt(np.mean((err * cfg.sweep_k_span_per_mm * cfg.sim_klin_span_ratio
                                  * z_mm) ** 2)))


def calibrated(cfg, res: dict):
    return dataclasses.replace(
        cfg, klin_coeffs=tuple(res["klin_coeffs"]), dispersion_c2_rad=res["dispersion_c2_rad"],
        dispersion_c3_rad=res["dispersion_c3_rad"],
    )


def psf(cfg, model: SpectralModel, z_mm: float, pad: int = 8) -> tuple[float, float]:
    """A mirror at z through the Processor: the FWHM of the A-scans' mean |X| (µm, in true depth)
    on a `pad`× zero-padded transform, and its peak |X| (counts; a fringe of A counts peaks at
    A/2 when perfectly linearized and compensated)."""
    raw = model.mirror(z_mm, ascans=16)
    spec = Processor(cfg, use_numba=False).spectra(raw, background=model.base.astype(float))
    mag = np.abs(scipy.fft.fft(spec.astype(np.complex128), n=cfg.fft_length * pad, axis=-1))
    mag = mag.mean(axis=0)[8 * pad : cfg.depth_pixels * pad]
    i = int(np.argmax(mag))
    half = mag[i] / 2
    left, right = i, i
    while mag[left] > half:
        left -= 1
    while mag[right] > half:
        right += 1
    xl = left + (half - mag[left]) / (mag[left + 1] - mag[left])
    xr = right - 1 + (mag[right - 1] - half) / (mag[right - 1] - mag[right])
    true_pixel_um = pixel_mm(cfg) * 1e3 / cfg.sim_klin_span_ratio
    return float((xr - xl) / pad * true_pixel_um), float(mag[i])


def truth_processing(cfg) -> dict:
    """The best this pipeline can do: the processing keys of the simulator's own truth (its κ as a
    degree-23 polynomial, 3e-9 rad off at 6 mm; its dispersion in the normalized κ, which the
    span ratio r scales by r² and r³) — the baseline for the calibration, with the resampler's
    own losses in it."""
    n, r = cfg.samples_per_ascan, cfg.sim_klin_span_ratio
    nu = raw_nu(n)
    cheb = np.polynomial.chebyshev.chebfit(nu, true_kappa(cfg) / r, 23)
    return {"klin_coeffs": list(np.polynomial.chebyshev.cheb2poly(cheb)),
            "dispersion_c2_rad": cfg.sim_dispersion_c2_rad * r**2,
            "dispersion_c3_rad": cfg.sim_dispersion_c3_rad * r**3}


def test_the_shipped_processing_defaults_are_identity_and_the_rig_is_calibrated():
    import tomllib
    from importlib import resources

    text = resources.files("octbot").joinpath("configs/sim.toml").read_text(encoding="utf-8")
    oct_table = tomllib.loads(text)["oct"]
    assert oct_table["klin_coeffs"] == [0.0, 1.0]
    assert oct_table["dispersion_c2_rad"] == 0.0 == oct_table["dispersion_c3_rad"]
    # the built-in rig processes with a calibration that a fresh run of the calibration on its
    # simulated mirrors gives again (so it is the calibration's output, and not stale) ...
    seed = config.load().sim.seed
    fresh = calibrate_oct(mirror_pair(SHIPPED, POSITIONS, seed=seed), positions_mm=POSITIONS,
                          cfg=SHIPPED)
    kappa = kappa_of_raw(SHIPPED.klin_coeffs, SHIPPED.samples_per_ascan)
    np.testing.assert_allclose(kappa, kappa_of_raw(fresh["klin_coeffs"], kappa.size), atol=1e-8)
    assert SHIPPED.dispersion_c2_rad == pytest.approx(fresh["dispersion_c2_rad"], abs=1e-3)
    assert SHIPPED.dispersion_c3_rad == pytest.approx(fresh["dispersion_c3_rad"], abs=1e-3)
    # ... which is close to the truth but, the truth being no polynomial, not it
    assert 1e-4 < phase_error_rad(SHIPPED, SHIPPED.klin_coeffs) < 0.05
    assert phase_error_rad(SHIPPED, IDENTITY["klin_coeffs"]) > 50  # identity: far off (82 rad)


def test_calibration_recovers_sweep_dispersion_and_depth_scale(result):
    # k-linearization: measured on this truth 0.002 rad rms at 6 mm (0.012 on the built-in one); a
    # cubic (the old fit) leaves 6.6 rad, so the bound tells the degree-15 fit from it
    assert result["klin_degree"] == 15 and len(result["klin_coeffs"]) == 16
    assert phase_error_rad(TRUTH, result["klin_coeffs"]) < 0.05
    cubic, _ = klin_from_mirrors(*mirror_pair(TRUTH, POSITIONS, seed=4), degree=3)
    assert phase_error_rad(TRUTH, cubic) > 0.3  # measured 6.6 rad
    assert result["klin_fit_residual_rad"] < 0.01
    # in the calibration's κ, normalized to ±1 over the sweep: −15·1.02², 9·1.02³
    truth = truth_processing(TRUTH)
    assert result["dispersion_c2_rad"] == pytest.approx(truth["dispersion_c2_rad"], abs=0.3)
    assert result["dispersion_c3_rad"] == pytest.approx(truth["dispersion_c3_rad"], abs=0.3)
    assert result["sharpness"] > 2 * result["sharpness_uncompensated"]
    # depth scale: the true pixel is the nominal one / 1.02; found from the displacement to 1e-4
    true_um = pixel_mm(TRUTH) * 1e3 / TRUTH.sim_klin_span_ratio
    assert result["depth_pixel_um_nominal"] == pytest.approx(pixel_mm(TRUTH) * 1e3)
    assert result["depth_pixel_um"] == pytest.approx(true_um, rel=1e-4)
    assert abs(result["depth_pixel_um"] / result["depth_pixel_um_nominal"] - 1) > 0.015
    assert result["source"] == "simulated mirror"


@pytest.mark.parametrize("z_mm", [0.5, 2.0, 4.0, 6.0])
def test_the_shipped_calibration_makes_the_psf_sharp_and_identity_does_not(z_mm):
    """The built-in rig, before (identity) and after (its shipped calibration), against the
    processing of its truth: measured FWHM 11.47–11.59 µm calibrated (as the truth's), 35–128 µm
    with identity; peak within 0.01 % of the truth's processing, identity 25–33 % of it."""
    model = SpectralModel(SHIPPED, seed=9)
    fwhm_cal, peak_cal = psf(SHIPPED, model, z_mm)
    fwhm_best, peak_best = psf(calibrated(SHIPPED, truth_processing(SHIPPED)), model, z_mm)
    fwhm_id, peak_id = psf(dataclasses.replace(SHIPPED, **IDENTITY), model, z_mm)
    assert fwhm_cal == pytest.approx(fwhm_best, rel=0.02)
    assert peak_cal == pytest.approx(peak_best, rel=0.02)
    assert fwhm_id > 2.5 * fwhm_cal
    assert peak_id < 0.4 * peak_cal


@pytest.mark.parametrize("z_mm", [0.5, 6.0])
def test_calibration_of_another_sweep_gives_its_best_psf(result, z_mm):
    model = SpectralModel(TRUTH, seed=9)
    fwhm_cal, peak_cal = psf(calibrated(TRUTH, result), model, z_mm)
    fwhm_best, peak_best = psf(calibrated(TRUTH, truth_processing(TRUTH)), model, z_mm)
    fwhm_id, peak_id = psf(dataclasses.replace(TRUTH, **IDENTITY), model, z_mm)
    assert fwhm_cal == pytest.approx(fwhm_best, rel=0.02)
    assert peak_cal == pytest.approx(peak_best, rel=0.02)
    assert fwhm_id > 1.4 * fwhm_cal  # measured 1.5× at 0.5 mm, 3× at 6 mm
    assert peak_id < 0.8 * peak_cal  # measured 0.74× at 0.5 mm, 0.37× at 6 mm


def test_a_wrong_calibration_is_detectably_worse(result):
    """The truth's ripple counted twice (a calibration that got it wrong by as much as it is):
    1.1 rad rms of phase error at 6 mm; measured there: 43 % off the peak, FWHM 11.1 → 23.3 µm."""
    model = SpectralModel(TRUTH, seed=9)
    n = TRUTH.samples_per_ascan
    nu = raw_nu(n)
    ripple = TRUTH.sim_klin_ripple_samples * 2 / (n - 1) * np.sin(
        math.pi * TRUTH.sim_klin_ripple_cycles * (nu + 1))
    wrong_kappa = kappa_of_raw(result["klin_coeffs"], n) + ripple
    cheb = np.polynomial.chebyshev.chebfit(nu, wrong_kappa, 15)
    wrong = dict(result, klin_coeffs=list(np.polynomial.chebyshev.cheb2poly(cheb)))
    assert phase_error_rad(TRUTH, wrong["klin_coeffs"]) > 0.5
    fwhm_cal, peak_cal = psf(calibrated(TRUTH, result), model, 6.0)
    fwhm_wrong, peak_wrong = psf(calibrated(TRUTH, wrong), model, 6.0)
    assert peak_wrong < 0.7 * peak_cal
    assert fwhm_wrong > 1.5 * fwhm_cal


def _depths_um(res: dict, model: SpectralModel, depths_mm) -> np.ndarray:
    k, d = tuple(res["klin_coeffs"]), (res["dispersion_c2_rad"], res["dispersion_c3_rad"])
    return np.array([peak_pixel(model.mirror(z, ascans=16), TRUTH, k, d) * res["depth_pixel_um"]
                     for z in depths_mm])


def test_mirror_depths_after_calibration_match_the_truth(result):
    model = SpectralModel(TRUTH, seed=5)
    depths_mm = np.array([0.5, 1.5, 3.0, 4.5, 6.0, 7.0])
    err_um = _depths_um(result, model, depths_mm) - depths_mm * 1e3
    assert np.max(np.abs(err_um)) < 1.0  # measured: ≤ 0.13 µm over the window
    # the nominal scale (depth_window_mm's) is 2 % off this sweep: 120 µm at 6 mm
    nominal = dict(result, depth_pixel_um=result["depth_pixel_um_nominal"])
    assert np.max(np.abs(_depths_um(nominal, model, depths_mm) - depths_mm * 1e3)) > 100
    # a displacement misreported by 0.1 mm (2.1 for 2.0) scales every depth by 1/1.05
    told = calibrate_oct(mirror_pair(TRUTH, POSITIONS, seed=4), positions_mm=(1.2, 3.3),
                         cfg=TRUTH)
    assert np.max(np.abs(_depths_um(told, model, depths_mm) - depths_mm * 1e3)) > 200


def test_depth_scale_from_three_positions_is_a_line(result):
    positions = (0.8, 2.3, 3.8)
    res = calibrate_oct(mirror_pair(TRUTH, positions, seed=6), positions_mm=positions, cfg=TRUTH)
    assert res["depth_pixel_um"] == pytest.approx(result["depth_pixel_um"], rel=1e-4)
    assert res["depth_scale_residual_um"] < 0.5
    assert len(res["mirror_pixels"]) == 3


def test_calibration_input_errors():
    model = SpectralModel(TRUTH, seed=1)
    a = model.mirror(1.0, ascans=8)
    b = model.mirror(2.0, ascans=8)
    with pytest.raises(ValueError, match="same depth"):
        klin_from_mirrors(a, a.copy())
    with pytest.raises(TypeError, match="uint16"):
        calibrate_oct((a.astype(float), b), positions_mm=(1, 2), cfg=TRUTH)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        calibrate_oct((a[:, :100], b), positions_mm=(1, 2), cfg=TRUTH)
    with pytest.raises(ValueError, match="two mirror measurements"):
        calibrate_oct((a,), positions_mm=(1,), cfg=TRUTH)
    with pytest.raises(ValueError, match="positions"):
        calibrate_oct((a, b), positions_mm=(1,), cfg=TRUTH)
    with pytest.raises(ValueError, match="not all the same"):
        calibrate_oct((a, b), positions_mm=(1, 1), cfg=TRUTH)
    with pytest.raises(ValueError, match="toward the zero delay"):
        calibrate_oct((a, b), positions_mm=(2, 1), cfg=TRUTH)


def test_each_sweep_has_its_own_timing_jitter():
    """A still mirror's fringe phase at 6 mm wanders from A-scan to A-scan by 2·z·(dk/dn)·δ:
    0.13 rad rms for δ = 0.05 samples rms, against the noise's few mrad without jitter."""

    def phase_rms(cfg) -> float:
        model = SpectralModel(cfg, seed=3)
        x = Processor(cfg, use_numba=False).complex_depth(model.mirror(6.0, ascans=256),
                                                          background=model.base.astype(float))
        p = np.angle(x[:, int(np.argmax(np.abs(x).mean(axis=0)))])
        return float(np.std(np.angle(np.exp(1j * (p - np.angle(np.exp(1j * p).mean()))))))

    expect = (2 * 6.0 * SHIPPED.sweep_k_span_per_mm / (SHIPPED.samples_per_ascan - 1)
              * SHIPPED.sim_klin_jitter_samples)
    assert phase_rms(SHIPPED) == pytest.approx(expect, rel=0.2)
    assert phase_rms(dataclasses.replace(SHIPPED, sim_klin_jitter_samples=0.0)) < 0.2 * expect
