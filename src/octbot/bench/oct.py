"""`octbot bench oct`: raw 512 × 2752 uint16 spectra → 512 × 1376 log B-scans (uint8), the whole
pipeline (background, fused k-linearization + dispersion + window, FFT, log LUT), sustained over
`seconds` in `workers` threads, against the same FFT alone in the same threads in the same run.

Figures: `ascans_per_s` (pipeline), `bscan_ms_median` (one B-scan in one thread),
`fft_only_ascans_per_s`, `ratio_to_fft` = pipeline / FFT-only throughput, `steps_ms` (each step
of one B-scan, one thread), `engine_ascans_per_s` (through `OctEngine.submit` with its queue and
drops) and the engine's drop count at full input rate.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any

import numpy as np
import scipy.fft

from octbot.oct import config as oct_config
from octbot.oct import processing, scan
from octbot.oct.config import OctConfig
from octbot.oct.engine import OctEngine
from octbot.oct.processing import Processor, RollingBackground


def _sample_bscans(cfg: OctConfig, count: int = 4) -> list[np.ndarray]:
    """Realistic input: simulated B-scans of an aligned eye (the simulator is not timed)."""
    from octbot.sim.digitizer import BeamGeometry, SimDigitizer, static_geometry

    apex = (440.0, -31.5, 400.0)
    g = BeamGeometry(0.0, (apex[0] - 93.0, apex[1], apex[2]), (0.0, 0.0), 75.0, apex)
    dig = SimDigitizer(cfg, static_geometry(g), seed=7)
    pattern = scan.raster(cfg, bscans=count)
    return [dig.read(pattern, b, 0.0).data for b in range(count)]


def _threads(n: int, seconds: float, body) -> tuple[int, float, list[float]]:  # type: ignore[no-untyped-def]
    """Run body(thread_index) repeatedly in n threads for `seconds`; (calls, wall s, per-call s)."""
    stop = threading.Event()
    counts = [0] * n
    times: list[list[float]] = [[] for _ in range(n)]
    barrier = threading.Barrier(n + 1)

    def loop(i: int) -> None:
        barrier.wait()
        while not stop.is_set():
            t = time.perf_counter()
            body(i)
            times[i].append(time.perf_counter() - t)
            counts[i] += 1

    ts = [threading.Thread(target=loop, args=(i,)) for i in range(n)]
    for t in ts:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    time.sleep(seconds)
    stop.set()
    for t in ts:
        t.join()
    wall = time.perf_counter() - t0
    return sum(counts), wall, [x for tt in times for x in tt]


def _fft_step(buf: np.ndarray, b: int) -> None:
    """One in-place transform of a (k, A-scan) block along k, as the pipeline does (axis 0),
    forward and inverse in turn (same cost; repeating the forward FFT in place would grow the
    values to inf)."""
    if b % 2:
        scipy.fft.ifft(buf, axis=0, workers=1, overwrite_x=True)
    else:
        scipy.fft.fft(buf, axis=0, workers=1, overwrite_x=True)


def _steps_ms(cfg: OctConfig, raw: np.ndarray, repeats: int = 20) -> dict[str, float]:
    proc = Processor(cfg)
    bg = proc.background.update(raw)
    proc._background_term(bg)
    rows = cfg.block_ascans
    spec = np.ones((cfg.fft_length, rows), dtype=np.complex64)
    out = np.empty((raw.shape[0], cfg.depth_pixels), dtype=np.uint8)
    blocks = range(0, raw.shape[0] - rows + 1, rows)

    def timed(fn) -> float:  # type: ignore[no-untyped-def]
        fn()
        t = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t) / repeats * 1e3

    dr, di = proc._d_parts

    def prepare() -> None:
        for r0 in blocks:
            if proc.use_numba:
                processing._prepare_t_numba(raw, r0, rows, proc._idx, proc._parts, dr, di,
                                            proc._raw_t, spec.view(np.float32))

    def fft() -> None:  # forward and inverse alternate so the buffer stays finite
        for b, _ in enumerate(blocks):
            _fft_step(spec, b)

    def log_u8() -> None:
        for r0 in blocks:
            if proc.use_numba:
                processing._log_u8_t_numba(spec.view(np.float32), rows, cfg.depth_pixels,
                                           proc._lut, out, r0, proc._scratch)

    return {
        "background": round(timed(lambda: RollingBackground.block_median(raw)), 3),
        "transpose_resample_dispersion_window": round(timed(prepare), 3),
        "fft": round(timed(fft), 3),
        "log_u8": round(timed(log_u8), 3),
    }


def run(seconds: float | None = None, cfg: OctConfig | None = None) -> dict[str, Any]:
    cfg = cfg or oct_config.default()
    seconds = 4.0 if seconds is None else float(seconds)
    n_threads = max(1, cfg.workers)
    raws = _sample_bscans(cfg)
    n_ascans = raws[0].shape[0]

    # whole pipeline, one Processor per thread, shared background (as in the engine)
    background = RollingBackground(cfg.samples_per_ascan, cfg.background_bscans)
    procs = [Processor(cfg, background) for _ in range(n_threads)]
    for p in procs:
        p.warm_up()
    outs = [np.empty((n_ascans, cfg.depth_pixels), dtype=np.uint8) for _ in range(n_threads)]
    k = [0] * n_threads

    def pipeline(i: int) -> None:
        procs[i].bscan(raws[(k[i] + i) % len(raws)], outs[i])
        k[i] += 1

    calls, wall, per = _threads(n_threads, seconds / 2, pipeline)
    ascans_per_s = calls * n_ascans / wall

    # the same FFTs alone: same length, dtype, block size, threads
    bufs = [np.ones((cfg.fft_length, cfg.block_ascans), dtype=np.complex64)
            for _ in range(n_threads)]
    blocks = -(-n_ascans // cfg.block_ascans)

    def fft_only(i: int) -> None:
        for b in range(blocks):
            _fft_step(bufs[i], b)

    fcalls, fwall, _ = _threads(n_threads, seconds / 4, fft_only)
    fft_per_s = fcalls * blocks * cfg.block_ascans / fwall

    # through the engine at full input rate: submit as fast as possible for a while
    eng = OctEngine(cfg).start()
    t0 = time.perf_counter()
    j = 0
    while time.perf_counter() - t0 < seconds / 4:
        from octbot.oct.scan import RawBscan

        if eng.stats()["queued"] >= cfg.queue_bscans:
            time.sleep(0.0005)
            continue
        eng.submit(RawBscan(raws[j % len(raws)], float(j), "raster", 0))
        j += 1
    eng.drain(10.0)
    ewall = time.perf_counter() - t0
    est = eng.stats()
    eng.stop()

    return {
        "bench": "oct",
        "ascans_per_s": round(ascans_per_s),
        "bscan_ms_median": round(float(np.median(per)) * 1e3, 3),
        "fft_only_ascans_per_s": round(fft_per_s),
        "ratio_to_fft": round(ascans_per_s / fft_per_s, 3),
        "engine_ascans_per_s": round(est["processed"] * n_ascans / ewall),
        "engine_dropped": int(est["dropped"]),
        "steps_ms": _steps_ms(cfg, raws[0]),
        "threads": n_threads,
        "block_ascans": cfg.block_ascans,
        "fft_length": cfg.fft_length,
        "numba": processing.HAVE_NUMBA,
        "cpus": os.cpu_count(),
        "seconds": seconds,
    }


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run()))
