"""The OCT engine: processing in threads, drops instead of stalls, live and volume commands, and an
asyncio loop that stays responsive while it works."""

from __future__ import annotations

import asyncio
import dataclasses
import time

import numpy as np
import pytest

from octbot.oct import config as oct_config
from octbot.oct import scan
from octbot.oct.engine import Latest, OctEngine
from octbot.oct.scan import RawBscan
from octbot.sim.digitizer import SimDigitizer, aligned_geometry, static_geometry

CFG = oct_config.default()


def _raw(n: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(2000, 2100, size=(n, CFG.samples_per_ascan)).astype(np.uint16)


def test_submitted_bscans_are_processed_and_published():
    seen = []
    with OctEngine(CFG, on_bscan=seen.append) as eng:
        for i in range(5):
            assert eng.submit(RawBscan(_raw(seed=i), float(i), "line-y", 0))
        assert eng.drain(10.0)
        stats = eng.stats()
    assert stats["processed"] == 5 and stats["dropped"] == 0
    latest = eng.latest_bscan.get()
    assert latest is not None and latest.image.shape == (64, CFG.depth_pixels)
    assert latest.image.dtype == np.uint8 and len(seen) == 5
    assert sorted(b.seq for b in seen) == [1, 2, 3, 4, 5]


def test_overload_drops_bscans_instead_of_blocking():
    cfg = dataclasses.replace(CFG, workers=1, queue_bscans=2)
    with OctEngine(cfg) as eng:
        raw = _raw(512)
        t0 = time.perf_counter()
        results = [eng.submit(RawBscan(raw, float(i), "line-y", 0)) for i in range(40)]
        submit_s = time.perf_counter() - t0
        assert eng.drain(20.0)
        stats = eng.stats()
    assert submit_s < 0.5  # 40 submits of 512-A-scan B-scans: no waiting on the workers
    assert stats["dropped"] > 0
    assert stats["processed"] + stats["dropped"] == stats["submitted"] == 40
    assert all(results)  # live B-scans displace older waiting ones rather than being refused


def test_wrong_raw_buffer_is_rejected_clearly():
    with OctEngine(CFG) as eng:
        with pytest.raises(ValueError, match="uint16"):
            eng.submit(RawBscan(np.zeros((4, 10), dtype=np.uint16), 0.0, "x", 0))
        with pytest.raises(ValueError, match="uint16"):
            eng.submit(RawBscan(np.zeros((4, 2752), dtype=np.int32), 0.0, "x", 0))
    with pytest.raises(RuntimeError, match="RawSource"):
        OctEngine(CFG).acquire_volume()


def test_volume_and_live_acquisition_from_the_simulated_digitizer():
    dig = SimDigitizer(CFG, static_geometry(aligned_geometry(galvo_mm=(0.5, 0.0))), seed=2)
    raster = scan.raster(CFG, ascans=48, bscans=24)
    with OctEngine(CFG, dig, pace=False, live_pattern=scan.cross(CFG, ascans=128)) as eng:
        fut = eng.acquire_volume(raster)
        vol = fut.result(timeout=30)
        assert vol.complete and vol.data.shape == (24, 48, CFG.depth_pixels)
        assert vol.mip.shape == (24, 48) and eng.latest_mip.get() is not None
        np.testing.assert_allclose(vol.offsets_mm, np.tile([0.5, 0.0], (24, 1)))
        seq = eng.latest_bscan.seq
        eng.live()
        got = eng.latest_bscan.wait_newer(seq, timeout_s=10)
        assert got is not None and got[1].pattern == "cross"
        eng.pause()
    assert eng.stats()["volumes"] == 1


def test_latest_wait_times_out():
    holder: Latest[int] = Latest()
    assert holder.wait_newer(0, timeout_s=0.01) is None
    holder.put(7)
    assert holder.wait_newer(0, timeout_s=0.01) == (1, 7)


async def test_event_loop_stays_responsive_while_the_engine_works():
    dig = SimDigitizer(CFG, static_geometry(aligned_geometry()), seed=3)
    eng = OctEngine(CFG, dig, pace=False, live_pattern=scan.line(CFG))
    eng.start()
    eng.live()
    try:
        loop = asyncio.get_running_loop()
        worst = 0.0
        t_prev = loop.time()
        for _ in range(100):  # 0.4 s of a 4 ms cycle
            await asyncio.sleep(0.004)
            now = loop.time()
            worst = max(worst, now - t_prev - 0.004)
            t_prev = now
        processed = eng.stats()["processed"]
    finally:
        await asyncio.to_thread(eng.stop)
    assert processed > 0
    assert worst < 0.05  # no long work on the loop's thread (the GIL is released by the kernels)
