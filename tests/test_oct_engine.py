"""The OCT engine: processing in threads, drops instead of stalls, live and volume commands, and an
asyncio loop that stays responsive while it works."""

from __future__ import annotations

import asyncio
import dataclasses
import time

import numpy as np
import pytest

from octbot.oct import config as oct_config
from octbot.oct import fft as oct_fft
from octbot.oct import scan
from octbot.oct.engine import Latest, OctEngine
from octbot.oct.processing import Processor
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


# ------------------------------------------------------------------ the FFT backend (oct/fft.py)
# float32 FFTs of length M: the rounding error relative to the peak grows like eps·log2(M)
# (eps = 6e-8, log2(3072) ≈ 11.6: ≈7e-7); measured 1.5–1.8e-7 for pyFFTW at 3072. The bound 5e-6
# is ≈30× the measured error, far below any effect on the uint8 image (0.27 dB a level).
FFT_RTOL = 5e-6


def _complex_block(shape, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)


@pytest.mark.parametrize("use_pyfftw", [None, False])
@pytest.mark.parametrize("points", [CFG.fft_length, 2752, 1000])
def test_fft_backend_matches_numpy(points, use_pyfftw):
    f = oct_fft.Fft(use_pyfftw=use_pyfftw, planner="FFTW_ESTIMATE")
    x = _complex_block((points, 16), seed=points)
    ref = np.fft.fft(x.astype(np.complex128), axis=0)  # double precision reference
    f.plan_t((points, 16))
    f.plan((16, points), axis=1)
    src = f.empty((points, 16))
    src[:] = x
    dst = f.empty((16, points))
    got = f.forward_t(src, dst)
    assert got is dst
    scale = np.abs(ref).max()
    assert np.abs(got - ref.T).max() / scale < FFT_RTOL
    rows = f.empty((16, points))
    rows[:] = x.T
    got_rows = f.forward(rows, axis=1)
    assert np.abs(got_rows - ref.T).max() / scale < FFT_RTOL
    assert f.unplanned == 0
    if f.name == "pyfftw":  # the bound buffers' fast path: the same again (src kept intact)
        first = got.copy()
        assert np.array_equal(f.forward_t(src, dst), first)


def test_fft_unplanned_shape_is_transformed_by_scipy_and_counted():
    f = oct_fft.Fft(planner="FFTW_ESTIMATE")
    x = _complex_block((8, 96))
    got = f.forward(x.copy(), axis=1)
    np.testing.assert_allclose(got, np.fft.fft(x, axis=1), rtol=0, atol=FFT_RTOL * 96)
    assert f.unplanned == (1 if f.name == "pyfftw" else 0)


def test_fft_falls_back_to_scipy_without_pyfftw(monkeypatch, caplog):
    def missing():
        raise ImportError("No module named 'pyfftw'")

    monkeypatch.setattr(oct_fft, "_load_pyfftw", missing)
    monkeypatch.setattr(oct_fft, "_warned", False)
    with caplog.at_level("WARNING", logger="octbot.oct.fft"):
        fs = [oct_fft.Fft(), oct_fft.Fft()]
    assert [f.name for f in fs] == ["scipy", "scipy"]
    lines = [r for r in caplog.records if "pyFFTW unavailable" in r.getMessage()]
    assert len(lines) == 1 and "scipy.fft" in lines[0].getMessage()  # one line, not one a thread
    # the Processor runs on the fallback and gives the same image as on pyFFTW
    raw = SimDigitizer(CFG, static_geometry(aligned_geometry()), seed=4).read(
        scan.line(CFG, ascans=64), 0, 0.0).data
    bg = np.full(CFG.samples_per_ascan, 2048.0)
    fallback = Processor(CFG)
    fallback.warm_up()
    assert fallback.fft.name == "scipy"
    a = fallback.bscan(raw, background=bg)
    monkeypatch.undo()
    fast = Processor(CFG)
    fast.warm_up()
    b = fast.bscan(raw, background=bg)
    # equal up to the LUT bucket a float32 rounding difference may cross: at most one level
    diff = np.abs(a.astype(int) - b.astype(int))
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-3


def test_engine_workers_plan_before_processing():
    with OctEngine(CFG) as eng:
        assert eng.wait_ready(120.0)
        assert eng.submit(RawBscan(_raw(512), 0.0, "line-y", 0))
        assert eng.drain(10.0)
        assert eng.stats()["processed"] == 1
