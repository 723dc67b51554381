"""Scan patterns: geometry, timing (SPEC §1), galvo waveforms, and the galvo-range check."""

from __future__ import annotations

import numpy as np
import pytest

from octbot.oct import config as oct_config
from octbot.oct import scan

CFG = oct_config.default()


def test_raster_matches_spec():
    r = scan.raster(CFG)
    assert r.positions_mm.shape == (512, 512, 2)
    assert r.bscan_period_s == pytest.approx(0.0064)  # SPEC §1: 6.4 ms per B-scan
    assert r.flyback_ascans == 128
    assert r.bscans * r.bscan_period_s == pytest.approx(3.2768)  # ≈3.3 s per volume
    y = r.positions_mm[0, :, 0]
    z = r.positions_mm[:, 0, 1]
    assert np.allclose(np.diff(y), 12.0 / 512) and np.allclose(np.diff(z), 12.0 / 512)
    assert y[0] == pytest.approx(-6 + 6 / 512) and y[-1] == pytest.approx(6 - 6 / 512)
    assert not r.repeat


def test_cross_is_two_orthogonal_bscans_repeated():
    c = scan.cross(CFG)
    assert c.bscans == 2 and c.repeat
    assert np.all(c.positions_mm[0, :, 1] == 0) and np.ptp(c.positions_mm[0, :, 0]) > 11
    assert np.all(c.positions_mm[1, :, 0] == 0) and np.ptp(c.positions_mm[1, :, 1]) > 11
    assert [c.index_of(k) for k in range(5)] == [0, 1, 0, 1, 0]
    with pytest.raises(IndexError):
        scan.raster(CFG, bscans=4).index_of(4)


def test_waveform_volts_offset_and_clamp():
    r = scan.raster(CFG, ascans=64, bscans=8)
    v = r.waveform_v(3, v_per_mm=CFG.galvo_v_per_mm)
    assert v.shape == (64 + 128, 2)
    np.testing.assert_allclose(v[:64], r.positions_mm[3] * CFG.galvo_v_per_mm)
    off = (1.5, -0.75)
    v_off = r.waveform_v(3, off, v_per_mm=CFG.galvo_v_per_mm)
    np.testing.assert_allclose(v_off - v, np.broadcast_to(np.array(off) * CFG.galvo_v_per_mm,
                                                          v.shape))
    # a large offset saturates at the NI-9263's ±10 V instead of wrapping or overflowing
    v_sat = r.waveform_v(3, (14.0, 0.0), v_per_mm=CFG.galvo_v_per_mm, limit_v=10.0)
    assert v_sat[:, 0].max() == pytest.approx(10.0) and v_sat[:, 0].min() > 0
    assert not r.fits((14.0, 0.0)) and r.fits((1.0, 1.0))


def test_flyback_is_smooth_and_ends_at_next_start():
    r = scan.raster(CFG, ascans=64, bscans=8)
    whole = r.volume_waveform_v(v_per_mm=1.0)
    step = np.abs(np.diff(whole, axis=0)).max()
    assert step < 0.3  # mm per A-scan period: no jumps anywhere, flyback included
    traj = r.trajectory_mm(2)
    nxt = r.positions_mm[3, 0]
    assert np.linalg.norm(traj[-1] - nxt) < 0.01 * np.linalg.norm(traj[63] - nxt)
    with pytest.raises(ValueError, match="offsets must have shape"):
        r.volume_waveform_v(np.zeros((3, 2)), v_per_mm=1.0)


def test_scan_outside_the_galvo_range_is_an_error():
    with pytest.raises(ValueError, match=r"outside the galvo range of ±15 mm"):
        scan.raster(CFG, width_mm=32.0)
    with pytest.raises(ValueError, match="galvo range"):
        scan.cross(CFG, length_mm=40.0)
    with pytest.raises(ValueError, match="positive size"):
        scan.raster(CFG, width_mm=-1.0)
    scan.raster(CFG, width_mm=29.9)  # just inside ±15 mm is fine
