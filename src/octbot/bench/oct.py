"""`octbot bench oct`: raw 512 × 2752 uint16 spectra → 512 × 1376 log B-scans (uint8), the whole
pipeline (background, fused k-linearization + dispersion + window, FFT, log LUT), sustained over
`seconds` in `workers` threads, against the fastest FFT available alone in the same threads, and
through the engine end to end, all in the same run.

Inputs leave the cache: `pool_mb` (default 512 MiB, above the 480 MiB L3 that lscpu reports on the
CI machine) of distinct raw B-scans (rolled copies of simulated ones) for the pipeline and the
engine, and as many bytes of distinct complex64 spectra for the FFT alone.

Figures:
- `ascans_per_s`: the processing kernel (`Processor.bscan`), one Processor per thread;
  `bscan_ms_median`: one B-scan in one thread (while the others run);
- `fft_only_ascans_per_s`: the FFT alone (`fft_backend`, planned as the pipeline's, in the same
  layout, block size and threads); `ratio_to_fft` = kernel / FFT-only;
- `engine_ascans_per_s`: `OctEngine` end to end, in its own threads: a volume of `volume_bscans`
  raw B-scans acquired unpaced from a memory source → the assembled volume out (queue, workers,
  publishing, volume assembly); `volume_s` its wall time and `volume_acquisition_s` the time the
  scanner takes to acquire it (bscans × bscan_period_s: 3.28 s for 512 × 512);
  `engine_fraction_of_fft` = engine / FFT-only, `engine_fraction_of_kernel` = engine / kernel;
  `engine_dropped`: B-scans the engine dropped (0 unless it fell behind its queue);
- `steps_ms`: each step of one B-scan in one thread (input in cache);
- `engine_with_loop_ascans_per_s`: the same volume again with the control loop's pacing
  (`control.loop.bare_loop`, SCHED_FIFO where permitted, GIL switch interval 0.5 ms as `serve`
  sets it) running beside the engine in this process — the engine in threads, the worst case
  for the loop (the daemon's default runs it in a process of its own); `loop_missed` /
  `loop_jitter_p99_ms` beside `loop_baseline_*`: the same pacing alone for as long, just before;
  `engine_process_with_loop_ascans_per_s`, `loop_beside_process_*`: the same with the engine in a
  child process of its own (the daemon's default layout), the loop in this one;
- `other_cpu_pct`: the share of the machine's CPU time that other processes took during the timed
  phases (/proc/stat less this process; None off Linux): the CI machine is shared, and a figure
  measured beside another job's 50 % is not this code's.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any

import numpy as np

from octbot.oct import config as oct_config
from octbot.oct import processing, scan
from octbot.oct.config import OctConfig
from octbot.oct.engine import OctEngine
from octbot.oct.processing import Processor, RollingBackground
from octbot.oct.scan import RawBscan, ScanPattern

POOL_MB = 512.0  # > the CI machine's L3 (480 MiB, lscpu), so that inputs come from memory
LOOP_PERIOD_S = 0.004  # SPEC §4: the control loop's period (`control.period_s`)


def _sample_bscans(cfg: OctConfig, count: int = 4) -> list[np.ndarray]:
    """Realistic input: simulated B-scans of an aligned eye (the simulator is not timed)."""
    from octbot.sim.digitizer import BeamGeometry, SimDigitizer, static_geometry

    apex = (440.0, -31.5, 400.0)
    g = BeamGeometry(0.0, (apex[0] - 93.0, apex[1], apex[2]), (0.0, 0.0), 75.0, apex)
    dig = SimDigitizer(cfg, static_geometry(g), seed=7)
    pattern = scan.raster(cfg, bscans=count)
    return [dig.read(pattern, b, 0.0).data for b in range(count)]


def _raw_pool(base: list[np.ndarray], mb: float) -> list[np.ndarray]:
    """≥ `mb` MiB of distinct raw B-scans: the simulated ones rolled by j A-scans."""
    count = max(len(base), int(np.ceil(mb * 2**20 / base[0].nbytes)))
    return [np.roll(base[j % len(base)], j // len(base), axis=0) for j in range(count)]


class _PoolSource:
    """A RawSource that replays the pool (no simulation cost inside the timed engine run)."""

    def __init__(self, pool: list[np.ndarray]) -> None:
        self.pool = pool

    def read(self, pattern: ScanPattern, index: int, t_s: float, *,
             volume_id: int | None = None) -> RawBscan:
        return RawBscan(self.pool[index % len(self.pool)], t_s, pattern.name, index, (0.0, 0.0),
                        volume_id, pattern.bscans)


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


def _steps_ms(cfg: OctConfig, raw: np.ndarray, repeats: int = 20) -> dict[str, float]:
    proc = Processor(cfg)
    proc.warm_up()
    bg = proc.background.update(raw)
    proc._background_term(bg)
    rows = proc.block
    spec_t = proc.fft.empty((cfg.fft_length, rows))
    spec = proc.fft.empty((rows, cfg.fft_length))
    out = np.empty((raw.shape[0], cfg.depth_pixels), dtype=np.uint8)
    blocks = range(0, raw.shape[0] - rows + 1, rows)

    def timed(fn) -> float:  # type: ignore[no-untyped-def]
        fn()
        t = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t) / repeats * 1e3

    def prepare() -> None:
        for r0 in blocks:
            if proc.use_numba:
                proc.prepare_t(raw, r0, rows, spec_t)

    def fft() -> None:
        for _ in blocks:
            proc.fft.forward_t(spec_t, spec)

    def log_u8() -> None:
        for r0 in blocks:
            if proc.use_numba:
                processing._log_u8_numba(spec.view(np.float32), cfg.depth_pixels, proc._lut,
                                         out[r0:r0 + rows], proc._scratch)

    return {
        "background": round(timed(lambda: RollingBackground.block_median(raw)), 3),
        "transpose_resample_dispersion_window": round(timed(prepare), 3),
        "fft": round(timed(fft), 3),
        "log_u8": round(timed(log_u8), 3),
    }


class _OtherLoad:
    """CPU time of the whole machine (/proc/stat) less this process's (os.times), between
    start() and stop() calls, summed."""

    def __init__(self) -> None:
        self.total = 0.0
        self.other = 0.0
        self._t0: tuple[float, float, float] | None = None

    @staticmethod
    def _now() -> tuple[float, float, float]:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:8]]
        t = os.times()
        hz = os.sysconf("SC_CLK_TCK")
        return sum(v) / hz, (sum(v) - v[3] - v[4]) / hz, t.user + t.system

    def start(self) -> None:
        try:
            self._t0 = self._now()
        except (OSError, ValueError):
            self._t0 = None

    def stop(self) -> None:
        if self._t0 is None:
            return
        t1 = self._now()
        self.total += t1[0] - self._t0[0]
        self.other += max(0.0, (t1[1] - self._t0[1]) - (t1[2] - self._t0[2]))
        self._t0 = None

    def pct(self) -> float | None:
        return round(100 * self.other / self.total, 1) if self.total > 0 else None


def _paced_loop(seconds: float, period_s: float, realtime: bool) -> dict[str, float]:
    """The control loop's pacing (`control.loop.bare_loop`: its own thread, absolute deadlines,
    the event loop stepping aside) for `seconds`, in this thread: cycles, missed, jitter."""
    import asyncio

    from octbot.clock import PreciseClock
    from octbot.control.loop import bare_loop

    clock = PreciseClock()
    try:
        stats, status, _ = asyncio.run(bare_loop(clock, period_s, seconds, realtime))
    finally:
        clock.close()
    jitter_ms = stats.jitter_s.values() * 1e3
    return {"cycles": stats.cycles, "missed": stats.missed, "realtime": status,
            "jitter_p99_ms": round(float(np.percentile(jitter_ms, 99)), 4) if jitter_ms.size
            else 0.0}


def _engine_volume(cfg: OctConfig, pool: list[np.ndarray], bscans: int,
                   load: _OtherLoad | None = None, *,
                   loop_s: float = 0.0, loop_period_s: float = LOOP_PERIOD_S,
                   realtime: bool = False, started: Any = None) -> dict[str, Any]:
    """One volume of `bscans` raw B-scans through the engine, unpaced: wall seconds from the
    request to the assembled volume, and what the engine counted. With `loop_s` > 0, the
    control loop's pacing runs beside it for that long (started with the volume), and its
    figures come back as "loop"."""
    pattern = scan.raster(cfg, ascans=pool[0].shape[0], bscans=bscans)
    eng = OctEngine(cfg, _PoolSource(pool), pace=False).start()
    try:
        if not eng.wait_ready(120.0):
            raise RuntimeError("OCT engine workers did not warm up in 120 s")
        # a short volume first, as the engine has run live B-scans before any real volume (the
        # first B-scans of a process run ≈30 % slower: first-touch of buffers, cold caches)
        eng.acquire_volume(scan.raster(cfg, ascans=pool[0].shape[0], bscans=8)).result(60.0)
        base = eng.stats()
        if load is not None:
            load.start()
        loop: dict[str, Any] = {}
        beside = None
        if loop_s > 0:
            beside = threading.Thread(
                target=lambda: loop.update(_paced_loop(loop_s, loop_period_s, realtime)))
        t0 = time.perf_counter()
        fut = eng.acquire_volume(pattern)
        if beside is not None:
            beside.start()
        if started is not None:
            started()
        vol = fut.result(timeout=600.0)
        wall = time.perf_counter() - t0
        if beside is not None:
            beside.join()
        if load is not None:
            load.stop()
        st = {k: v - base[k] for k, v in eng.stats().items()}
    finally:
        eng.stop()
    return {"volume_s": wall, "complete": float(vol.complete), "dropped": st["dropped"],
            "processed": st["processed"], "loop": loop}


def _engine_child(cfg: OctConfig, pool: list[np.ndarray], bscans: int, started: Any,
                  results: Any) -> None:
    results.put(_engine_volume(cfg, pool, bscans, started=started.set))


def _engine_in_process(cfg: OctConfig, pool: list[np.ndarray], bscans: int, loop_s: float,
                       loop_period_s: float, realtime: bool) -> dict[str, Any]:
    """The daemon's default layout (`daemon.oct_process`): the engine in a child process (forked:
    it inherits the pool), the control loop's pacing here, started when the child's volume is
    requested; the engine's figures with the loop's as "loop"."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    started = ctx.Event()
    results = ctx.Queue()
    child = ctx.Process(target=_engine_child, args=(cfg, pool, bscans, started, results),
                        daemon=True)
    child.start()
    try:
        if not started.wait(180.0):
            raise RuntimeError("the engine's child process did not start its volume in 180 s")
        loop = _paced_loop(loop_s, loop_period_s, realtime)
        ev = results.get(timeout=600.0)
    finally:
        child.join(10.0)
        if child.is_alive():
            child.terminate()
    ev["loop"] = loop
    return ev


def run(seconds: float | None = None, cfg: OctConfig | None = None, *,
        pool_mb: float = POOL_MB, volume_bscans: int | None = None,
        loop_period_s: float = LOOP_PERIOD_S, realtime: bool = True) -> dict[str, Any]:
    cfg = cfg or oct_config.default()
    seconds = 4.0 if seconds is None else float(seconds)
    n_threads = max(1, cfg.workers)
    base = _sample_bscans(cfg)
    n_ascans = base[0].shape[0]
    pool = _raw_pool(base, pool_mb)

    # the processing kernel: one Processor per thread, shared background (as in the engine)
    background = RollingBackground(cfg.samples_per_ascan, cfg.background_bscans)
    procs = [Processor(cfg, background) for _ in range(n_threads)]
    for p in procs:
        p.warm_up()
    outs = [np.empty((n_ascans, cfg.depth_pixels), dtype=np.uint8) for _ in range(n_threads)]
    k = [0] * n_threads

    def pipeline(i: int) -> None:
        procs[i].bscan(pool[(k[i] * n_threads + i) % len(pool)], outs[i])
        k[i] += 1

    load = _OtherLoad()
    load.start()
    calls, wall, per = _threads(n_threads, seconds / 2, pipeline)
    load.stop()
    ascans_per_s = calls * n_ascans / wall

    # the FFT alone: the fastest backend, planned and laid out as in the pipeline ((k, A-scan)
    # blocks → rows), same block size and threads, over distinct spectra from memory
    ffts = [procs[i].fft for i in range(n_threads)]
    rows = procs[0].block
    spectra = procs[0].spectra(base[0], background=np.full(cfg.samples_per_ascan, 2048.0))
    block_bytes = cfg.fft_length * rows * 8
    src: list[np.ndarray] = []
    for j in range(max(2 * n_threads, int(pool_mb * 2**20 // block_bytes))):
        b = ffts[0].empty((cfg.fft_length, rows))
        r0 = (j * rows) % (n_ascans - rows + 1)
        b[:] = spectra[r0:r0 + rows].T
        src.append(b)
    dsts = [ffts[i].empty((rows, cfg.fft_length)) for i in range(n_threads)]
    blocks = max(1, n_ascans // rows)
    kf = [0] * n_threads

    def fft_only(i: int) -> None:
        for _ in range(blocks):
            ffts[i].forward_t(src[(kf[i] * n_threads + i) % len(src)], dsts[i])
            kf[i] += 1

    load.start()
    fcalls, fwall, _ = _threads(n_threads, seconds / 4, fft_only)
    load.stop()
    fft_per_s = fcalls * blocks * rows / fwall
    src.clear()  # 512 MiB

    # the engine end to end: one volume, raw B-scans in → the assembled volume out
    nb = cfg.bscans_per_volume if volume_bscans is None else int(volume_bscans)
    ev = _engine_volume(cfg, pool, nb, load)
    engine_per_s = ev["processed"] * n_ascans / ev["volume_s"]

    # the control loop beside the engine: its pacing alone (the baseline, as long as the volume
    # took), then again beside a second volume; the GIL switch interval as `serve` sets it
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    try:
        bare = _paced_loop(ev["volume_s"], loop_period_s, realtime)
        evl = _engine_volume(cfg, pool, nb, load, loop_s=ev["volume_s"],
                             loop_period_s=loop_period_s, realtime=realtime)
        evp = _engine_in_process(cfg, pool, nb, ev["volume_s"], loop_period_s, realtime)
    finally:
        sys.setswitchinterval(old_switch)
    engine_loop_per_s = evl["processed"] * n_ascans / evl["volume_s"]
    engine_proc_per_s = evp["processed"] * n_ascans / evp["volume_s"]

    return {
        "bench": "oct",
        "ascans_per_s": round(ascans_per_s),
        "bscan_ms_median": round(float(np.median(per)) * 1e3, 3),
        "fft_only_ascans_per_s": round(fft_per_s),
        "ratio_to_fft": round(ascans_per_s / fft_per_s, 3),
        "engine_ascans_per_s": round(engine_per_s),
        "engine_fraction_of_fft": round(engine_per_s / fft_per_s, 3),
        "engine_fraction_of_kernel": round(engine_per_s / ascans_per_s, 3),
        "engine_dropped": int(ev["dropped"]),
        "engine_with_loop_ascans_per_s": round(engine_loop_per_s),
        "engine_with_loop_dropped": int(evl["dropped"]),
        "loop_cycles": int(evl["loop"].get("cycles", 0)),
        "loop_missed": int(evl["loop"].get("missed", 0)),
        "loop_jitter_p99_ms": evl["loop"].get("jitter_p99_ms"),
        "loop_baseline_cycles": int(bare["cycles"]),
        "loop_baseline_missed": int(bare["missed"]),
        "loop_baseline_jitter_p99_ms": bare["jitter_p99_ms"],
        "loop_realtime": evl["loop"].get("realtime"),
        "engine_process_with_loop_ascans_per_s": round(engine_proc_per_s),
        "engine_process_with_loop_dropped": int(evp["dropped"]),
        "loop_beside_process_cycles": int(evp["loop"]["cycles"]),
        "loop_beside_process_missed": int(evp["loop"]["missed"]),
        "loop_beside_process_jitter_p99_ms": evp["loop"]["jitter_p99_ms"],
        "volume_bscans": nb,
        "volume_s": round(ev["volume_s"], 3),
        "volume_acquisition_s": round(nb * cfg.bscan_period_s, 3),
        "volume_complete": bool(ev["complete"]),
        "fft_backend": ffts[0].name,
        "fft_planner": ffts[0].planner if ffts[0].name == "pyfftw" else None,
        "fft_unplanned": sum(f.unplanned for f in ffts),
        "steps_ms": _steps_ms(cfg, base[0]),
        "threads": n_threads,
        "block_ascans": cfg.block_ascans,
        "fft_length": cfg.fft_length,
        "numba": processing.HAVE_NUMBA,
        "cpus": os.cpu_count(),
        "other_cpu_pct": load.pct(),
        "input_mb": round(sum(r.nbytes for r in pool) / 2**20),
        "seconds": seconds,
    }


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run()))
