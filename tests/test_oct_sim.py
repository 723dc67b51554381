"""The simulated anterior eye through the whole chain (digitizer → processing → metrics): an aligned
eye, the reference-arm and galvo conventions, a misaligned eye, and SimWorld's axial convention."""

from __future__ import annotations

import numpy as np
import pytest

from octbot import config as octbot_config
from octbot.oct import config as oct_config
from octbot.oct import metrics, scan
from octbot.oct.processing import Processor
from octbot.sim.digitizer import (
    GeometryRecorder,
    RigOptics,
    SimDigitizer,
    aligned_geometry,
    static_geometry,
    world_geometry,
)
from octbot.sim.world import SimWorld

CFG = oct_config.default()
N = 64  # a 64 × 64 raster over 12 × 12 mm keeps each volume well under a second


def _volume(geometry, seed: int = 3) -> tuple[np.ndarray, float]:  # type: ignore[no-untyped-def]
    dig = SimDigitizer(CFG, static_geometry(geometry), seed=seed)
    proc = Processor(CFG)
    r = scan.raster(CFG, ascans=N, bscans=N)
    vol = np.empty((N, N, CFG.depth_pixels), dtype=np.uint8)
    for b in range(N):
        proc.bscan(dig.read(r, b, 0.0).data, vol[b])
    return vol, proc.pixel_mm


def _bscan(geometry, ascans: int = 256, seed: int = 3) -> tuple[np.ndarray, float]:  # type: ignore[no-untyped-def]
    dig = SimDigitizer(CFG, static_geometry(geometry), seed=seed)
    proc = Processor(CFG)
    line = scan.line(CFG, ascans=ascans)
    for _ in range(3):  # let the rolling background fill
        img = proc.bscan(dig.read(line, 0, 0.0).data)
    return img, proc.pixel_mm


@pytest.fixture(scope="module")
def aligned() -> tuple[np.ndarray, float]:
    return _volume(aligned_geometry())


def test_aligned_eye_shows_apex_at_target_depth_and_pupil_centred(aligned):
    vol, px = aligned
    m = metrics.volume_metrics(vol, None, CFG, px)
    assert m.apex.found and m.pupil.found
    assert abs(m.apex.depth_mm - RigOptics().apex_target_depth_mm) <= px  # within one pixel
    assert np.hypot(*m.apex.lateral_mm) < 0.05
    assert np.hypot(*m.pupil.centre_mm) < 0.1
    assert m.pupil.diameter_mm == pytest.approx(2 * CFG.eye.pupil_radius_mm, abs=0.3)


def test_reference_arm_shift_moves_the_image_by_the_same_distance():
    base, px = _bscan(aligned_geometry())
    # the apex reflex stands ≈80 dB over the noise (98 dB sensitivity, Fresnel 2 %): the metric's
    # default leading-edge threshold (noise + 15 dB) then meets the Hann window's sidelobes (−65 dB
    # at ±10 px) and lands up to 2.3 px early depending on the sub-pixel position (measured over
    # 18 shifts); 30 dB clears them (measured error ≤ 0.03 px), so the tolerance is a quarter pixel
    for d_mm in (0.4, -0.25, -1.3):  # the apex (at 1.0 mm) stays inside the window
        moved, _ = _bscan(aligned_geometry(ref_arm_mm=75.0 + d_mm))
        a0 = metrics.bscan_apex(base, CFG, px, margin_db=30.0)
        a1 = metrics.bscan_apex(moved, CFG, px, margin_db=30.0)
        assert a1.depth_mm - a0.depth_mm == pytest.approx(-d_mm, abs=0.25 * px)  # longer: shallower
        # and the whole image, not only the apex: the B-scans correlate best at that depth shift
        b0 = base.astype(float) - base.mean()
        b1 = moved.astype(float) - moved.mean()
        xc = np.fft.ifft(np.fft.fft(b1, axis=1) * np.conj(np.fft.fft(b0, axis=1)), axis=1)
        score = np.real(xc).sum(axis=0)
        lag = int(np.argmax(score))
        lag = lag - base.shape[1] if lag > base.shape[1] // 2 else lag
        assert lag * px == pytest.approx(-d_mm, abs=1.5 * px)


def test_galvo_offset_shifts_the_mip_by_the_same_distance(aligned):
    vol0, _px = aligned
    offset = (1.5, -0.75)
    vol1, _ = _volume(aligned_geometry(galvo_mm=offset))
    p0 = metrics.pupil_centre(vol0.max(axis=2), (12.0, 12.0))
    p1 = metrics.pupil_centre(vol1.max(axis=2), (12.0, 12.0))
    # the beam moves by +offset, so the eye appears moved by −offset in scan coordinates
    assert p1.centre_mm[0] - p0.centre_mm[0] == pytest.approx(-offset[0], abs=0.1)
    assert p1.centre_mm[1] - p0.centre_mm[1] == pytest.approx(-offset[1], abs=0.1)
    # image shift by cross-correlation of the MIPs: 1.5 mm = 8 A-scans, 0.75 mm = 4 B-scans
    m0 = vol0.max(axis=2).astype(float)
    m1 = vol1.max(axis=2).astype(float)
    m0 -= m0.mean()
    m1 -= m1.mean()
    xc = np.real(np.fft.ifft2(np.fft.fft2(m1) * np.conj(np.fft.fft2(m0))))
    dz, dy = np.unravel_index(int(np.argmax(xc)), xc.shape)
    dy = dy - N if dy > N // 2 else dy
    dz = dz - N if dz > N // 2 else dz
    step = 12.0 / N
    assert (dy * step, dz * step) == pytest.approx((-offset[0], -offset[1]), abs=step)


def test_misaligned_eye_looks_misaligned(aligned):
    _vol0, px = aligned
    # laterally off by 2.5 mm: pupil off-centre, no apex reflex in the central B-scan, dimmer cornea
    ok, _ = _bscan(aligned_geometry())
    off, _ = _bscan(aligned_geometry(scanner_offset_mm=(0.0, 0.0, 2.5)))
    assert metrics.bscan_apex(ok, CFG, px).peak_u8 > metrics.bscan_apex(off, CFG, px).peak_u8 + 60
    vol1, _ = _volume(aligned_geometry(scanner_offset_mm=(0.0, 2.0, 0.0)))
    p = metrics.pupil_centre(vol1.max(axis=2), (12.0, 12.0))
    assert p.centre_mm[0] == pytest.approx(-2.0, abs=0.15)
    # axially off by 8 mm (eye too far): the apex is beyond the 7.4 mm window and not found
    far, _ = _bscan(aligned_geometry(scanner_offset_mm=(-8.0, 0.0, 0.0)))
    assert not metrics.bscan_apex(far, CFG, px).found or (
        metrics.bscan_apex(far, CFG, px).peak_u8 < metrics.bscan_apex(ok, CFG, px).peak_u8 - 60
    )
    # axially off by 3 mm: the apex sits 3 mm deeper, and dimmer (out of focus, rolled off)
    deep, _ = _bscan(aligned_geometry(scanner_offset_mm=(-3.0, 0.0, 0.0)))
    a = metrics.bscan_apex(deep, CFG, px)
    assert a.depth_mm == pytest.approx(4.0, abs=px)


def test_axial_convention_matches_simworld_errors():
    cfg = octbot_config.load()
    world = SimWorld(cfg)
    apex = world.head.apex_mm(world.target_eye, 0.0)
    target = apex.copy()
    target[0] -= cfg.sim.scanner.working_distance_mm + 0.6  # 0.6 mm too far
    target[1] += 0.3
    world.robot.command(0.0, target)
    world.stage.command(0.0, cfg.control.stage_neutral_mm + 0.2)
    recorder = GeometryRecorder()
    for t in np.arange(0.0, 2.0, 0.004):
        recorder.record(world_geometry(world, float(t)))
    lateral, axial = world.errors(2.0)
    dig = SimDigitizer(CFG, recorder, RigOptics.from_config(cfg), seed=1)
    proc = Processor(CFG)
    line = scan.line(CFG, ascans=256)
    for _ in range(3):
        img = proc.bscan(dig.read(line, 0, 1.99).data)
    # the rolling background of three identical B-scans holds 1/256 of the apex reflex (≈ 8 dB
    # re one count, 48 dB under it) at the apex depth in every A-scan: noise + 15 dB meets it in
    # scattered peripheral A-scans and the parabola fit takes them (measured: 13.6 µm off with
    # the volume speckle of issue 12 item 5); 30 dB clears it (measured 2.7 µm, as the exact
    # background gives)
    a = metrics.bscan_apex(img, CFG, proc.pixel_mm, margin_db=30.0)
    assert a.depth_mm - cfg.sim.scanner.apex_target_depth_mm == pytest.approx(axial, abs=0.01)
    assert a.lateral_mm[0] == pytest.approx(lateral[0], abs=0.05)  # apex at the pupil's y


def test_recorder_interpolates_and_rejects_disorder():
    rec = GeometryRecorder()
    with pytest.raises(LookupError):
        rec(0.0)
    rec.record(aligned_geometry(t_s=0.0, ref_arm_mm=70.0))
    rec.record(aligned_geometry(t_s=1.0, ref_arm_mm=80.0))
    assert rec(0.25).ref_arm_mm == pytest.approx(72.5)
    assert rec(5.0).ref_arm_mm == 80.0
    with pytest.raises(ValueError, match="time order"):
        rec.record(aligned_geometry(t_s=0.5))
