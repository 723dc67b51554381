"""The OCT engine's RawSource over the AlazarTech driver, with the fake ATS-SDK board beneath it
(tests/fake_atsapi.py): B-scans cut from the record stream across DMA buffers, old B-scans
skipped for a fresh live one, a restart after a fault, and a volume through the real OCT
processing."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import numpy as np
import pytest

from fake_atsapi import FakeAtsApi, backend, ramp
from octbot.hw.alazar import AlazarDigitizer
from octbot.hw.protocols import DeviceFault
from octbot.oct import config as oct_config
from octbot.oct import scan
from octbot.oct.digitizer_source import DigitizerSource
from octbot.oct.engine import OctEngine
from octbot.sim.spectra import SpectralModel

CFG = oct_config.default()
BACKEND = backend()
RASTER = scan.raster(CFG, ascans=48, bscans=3)  # 48 + 128 flyback = 176 records a B-scan
PER_BSCAN = RASTER.ascans + RASTER.flyback_ascans


@pytest.fixture
def api() -> Iterator[FakeAtsApi]:
    board = FakeAtsApi(fifo_records=512)
    yield board
    assert board.errors == [] and board.undeclared() == []


def _source(api: FakeAtsApi, **changes: object) -> DigitizerSource:
    ring = {"records_per_buffer": 100, "buffers": 40, **changes}
    backend = dataclasses.replace(BACKEND, **ring)
    dig = AlazarDigitizer(backend, api.clock, library=api)
    return DigitizerSource(dig, 0.5, samples_per_ascan=200)


def test_bscans_are_cut_from_the_record_stream_across_buffers(api: FakeAtsApi) -> None:
    src = _source(api)
    t0 = api.clock.now()
    period = RASTER.bscan_period_s
    raws = [src.read(RASTER, b, t0 + b * period, volume_id=7) for b in range(RASTER.bscans)]
    src.close()
    assert not api.acquiring
    for b, raw in enumerate(raws):
        first = b * PER_BSCAN  # B-scan boundaries every 176 records, buffers every 100
        assert raw.meta["first_record"] == first
        assert raw.data.shape == (48, 200) and raw.data.dtype == np.uint16
        assert raw.data.flags.c_contiguous
        # the active A-scans, cropped to the processed samples; the flyback records dropped
        assert (raw.data == ramp(first, 48, 256)[:, :200]).all()
        assert 0 <= raw.t_s - api.trigger_time(first) < 1e-6
        assert (raw.pattern, raw.index, raw.volume_id, raw.volume_bscans) == ("raster", b, 7, 3)
    assert src.skipped_bscans == 0


def test_a_late_live_read_skips_to_a_fresh_bscan(api: FakeAtsApi) -> None:
    src = _source(api)
    line = scan.line(CFG, ascans=48)
    src.read(line, 0, api.clock.now())
    api.advance(0.006)  # the engine away for 6 ms: about 3 B-scans of 1.76 ms went by
    t_s = api.clock.now()
    raw = src.read(line, 0, t_s)
    src.close()
    # the first B-scan that started no earlier than half a period before t_s
    period = line.bscan_period_s
    k = math.ceil((t_s - period / 2 - api.trigger_time(0)) / period)
    assert k >= 4 and src.skipped_bscans == k - 1
    assert raw.meta["first_record"] == k * PER_BSCAN  # still on a B-scan boundary
    assert raw.t_s >= t_s - period / 2 > raw.t_s - period
    assert (raw.data == ramp(k * PER_BSCAN, 48, 256)[:, :200]).all()


def test_after_a_fault_the_next_read_starts_a_new_stream(api: FakeAtsApi) -> None:
    src = _source(api, buffers=2)
    src.read(RASTER, 0, api.clock.now())
    api.advance(0.05)  # 2 buffers + 512 FIFO records overflow in ≈7 ms
    with pytest.raises(DeviceFault, match="overflow"):
        for b in range(30):
            src.read(RASTER, b % 3, 0.0)  # an old t_s: take whatever comes next
    assert not api.acquiring and src.digitizer.lost_records > 0
    raw = src.read(RASTER, 0, api.clock.now())
    assert raw.meta["first_record"] == 0 and (raw.data == ramp(0, 48, 256)[:, :200]).all()
    src.close()


def test_samples_per_ascan_must_fit_the_record(api: FakeAtsApi) -> None:
    dig = AlazarDigitizer(BACKEND, api.clock, library=api)
    with pytest.raises(ValueError, match="records 256 samples"):
        DigitizerSource(dig, 0.5, samples_per_ascan=300)


def test_a_volume_from_the_board_through_the_oct_engine() -> None:
    """Simulated spectra of a tilted surface (each A-scan of a B-scan at its own depth), recorded
    by the fake board, cut into B-scans by the adapter, processed by the real engine: every
    A-scan peaks at its own depth, so the B-scans were cut at the right records."""
    raster = scan.raster(CFG, ascans=48, bscans=4)
    per_bscan = raster.ascans + raster.flyback_ascans
    model = SpectralModel(CFG, seed=3)
    depth_mm = 1.0 + 2.0 * np.arange(per_bscan)[:, None] / (raster.ascans - 1)  # flyback: deeper
    amp = model.amplitude_counts(np.full_like(depth_mm, CFG.sim_mirror_reflectance), depth_mm)
    table = model.synthesize(depth_mm, amp)  # (176, 2752): one B-scan period of records

    def spectra(first: int, count: int, samples: int) -> np.ndarray:
        out = np.zeros((count, samples), dtype=np.uint16)  # the record's tail: not processed
        out[:, : CFG.samples_per_ascan] = table[(first + np.arange(count)) % per_bscan]
        return out

    api = FakeAtsApi(spectrum=spectra)
    backend = dataclasses.replace(BACKEND, samples_per_record=2816, records_per_buffer=176,
                                  buffers=8)  # fmt: skip
    source = DigitizerSource(AlazarDigitizer(backend, api.clock, library=api), 1.0,
                             samples_per_ascan=CFG.samples_per_ascan)  # fmt: skip
    with OctEngine(CFG, source, now=api.clock.now, pace=False) as eng:
        vol = eng.acquire_volume(raster).result(timeout=20)
    source.close()
    assert api.errors == [] and api.undeclared() == []
    assert vol.complete and vol.data.shape == (4, 48, CFG.depth_pixels)
    peak_mm = (vol.data[:, :, 8:].argmax(axis=2) + 8) * vol.pixel_mm  # past the residual DC
    np.testing.assert_allclose(peak_mm, np.tile(depth_mm[:48, 0], (4, 1)), atol=3 * vol.pixel_mm)
    # the B-scans a period apart on the board's clock: 176 records at 100 kHz
    assert vol.t_end_s - vol.t_start_s == pytest.approx(3 * raster.bscan_period_s, abs=1e-6)
    assert vol.t_start_s - api.trigger_time(0) == pytest.approx(0, abs=5e-6)
