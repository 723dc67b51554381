"""The OCT engine: raw B-scans in, processed B-scans, volumes and MIPs out, in worker threads.

- Processing runs in `cfg.workers` threads, each with its own `Processor` (scratch buffers, FFT
  plans) and one shared rolling background; numba kernels and FFTW release the GIL, so the threads
  run in parallel and the asyncio loop (the 4 ms control loop) is never blocked by them. One worker
  per core, each FFT one-threaded (`octbot.oct.fft`: per core that is faster than one two-thread
  FFT). Each worker plans its FFTs (`Processor.warm_up`) before it takes its first B-scan;
  `wait_ready()` waits for that (the first start on a machine plans for seconds, later ones read
  FFTW wisdom).
- Input is either pushed (`submit(raw)`: never blocks) or pulled from a `RawSource` (a digitizer)
  by the engine's acquisition thread, following the current command: continuous live B-scans
  (`live(pattern)`, the aiming cross by default) or one volume (`acquire_volume(pattern)`, then back
  to live).
- When the CPU cannot keep up, B-scans are DROPPED, never queued without bound: at most
  `cfg.queue_bscans` wait; a newer live B-scan replaces the oldest waiting live one; a volume B-scan
  that finds the queue full of volume B-scans is dropped and its volume marked incomplete. Counters
  in `stats()`.
- Results are published through `Latest` holders (thread-safe: the daemon polls them or waits with
  `wait_newer`) and optional callbacks. Callbacks run on a worker thread: keep them short; to reach
  asyncio use `loop.call_soon_threadsafe`. The engine knows nothing of SharedState.
- With a `SpoilTracker` (`spoil`, fed with the control status by the daemon: oct/service.py,
  oct/process.py), a volume's spoiled B-scans are acquired again after its last slot
  (`_rescan`; the rule in oct/spoil.py): the volume completes only after them, with their data in
  its rows; a volume during which the controller withdraws, or whose re-scans pass the limit, is
  delivered flagged `abandoned` (not `complete`), never raised. Without one: one pass, as before.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from octbot.oct import scan as scan_patterns
from octbot.oct.config import OctConfig
from octbot.oct.processing import Processor, RollingBackground
from octbot.oct.scan import RawBscan, ScanPattern
from octbot.oct.spoil import STATUS_LAG_S, RescanQueue, SpoilTracker, rescan_limit
from octbot.oct.volume import Volume, VolumeAssembler

log = logging.getLogger(__name__)
T = TypeVar("T")


class Latest(Generic[T]):
    """The latest value of a stream, with a sequence number; thread-safe."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._value: T | None = None
        self.seq = 0

    def put(self, value: T) -> int:
        with self._cond:
            self._value = value
            self.seq += 1
            self._cond.notify_all()
            return self.seq

    def get(self) -> T | None:
        with self._cond:
            return self._value

    def get_with_seq(self) -> tuple[int, T | None]:
        with self._cond:
            return self.seq, self._value

    def wait_newer(self, seq: int, timeout_s: float | None = None) -> tuple[int, T] | None:
        """Block (in a thread, never on the event loop) until a value newer than `seq` arrives."""
        with self._cond:
            if not self._cond.wait_for(lambda: self.seq > seq, timeout_s):
                return None
            assert self._value is not None
            return self.seq, self._value


@dataclass(frozen=True)
class BScan:
    """A processed B-scan: `image[a, d]` uint8 (A-scan, depth pixel from the zero delay)."""

    seq: int
    t_s: float  # first A-scan
    pattern: str
    index: int
    offset_mm: tuple[float, float]
    image: NDArray[np.uint8]
    pixel_mm: float
    volume_id: int | None
    latency_s: float  # submit → published (wall clock)


class RawSource(Protocol):
    """A digitizer: the raw B-scan `index` of `pattern` whose first A-scan is at `t_s` (for real
    hardware: the next DMA buffer, acquired while the scan waveform ran)."""

    def read(self, pattern: ScanPattern, index: int, t_s: float, *,
             volume_id: int | None = None) -> RawBscan: ...


@dataclass
class _Job:
    raw: RawBscan
    t_submit: float


class OctEngine:
    def __init__(
        self,
        cfg: OctConfig,
        source: RawSource | None = None,
        *,
        now: Callable[[], float] = time.monotonic,
        pace: bool = True,
        on_bscan: Callable[[BScan], None] | None = None,
        on_volume: Callable[[Volume], None] | None = None,
        live_pattern: ScanPattern | None = None,
        spoil: SpoilTracker | None = None,
    ) -> None:
        self.cfg = cfg
        self.source = source
        self.now = now
        self.pace = pace
        self.on_bscan = on_bscan
        self.on_volume = on_volume
        self.spoil = spoil  # None: no re-scans (the paper's modes)
        self.background = RollingBackground(cfg.samples_per_ascan, cfg.background_bscans)
        self.pixel_mm = Processor(cfg, self.background).pixel_mm
        self.latest_bscan: Latest[BScan] = Latest()
        self.latest_volume: Latest[Volume] = Latest()
        self.latest_mip: Latest[NDArray[np.uint8]] = Latest()
        self._live_pattern = live_pattern or scan_patterns.cross(cfg)
        self._live_on = False
        self._queue: deque[_Job] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._volumes: dict[int, VolumeAssembler] = {}
        self._futures: dict[int, Future[Volume]] = {}
        self._volume_requests: deque[tuple[int, ScanPattern]] = deque()
        self._next_volume_id = 1
        self._seq = 0
        self._counts = {"submitted": 0, "processed": 0, "dropped": 0, "dropped_volume": 0,
                        "skipped": 0, "volumes": 0, "errors": 0, "rescans": 0,
                        "volumes_abandoned": 0}
        self._busy_s = 0.0
        self._warm = 0  # workers that have planned their FFTs and compiled their kernels
        self._ready = threading.Event()
        self.last_error: str | None = None

    # --------------------------------------------------------------------------- lifecycle
    def start(self) -> OctEngine:
        if self._threads:
            return self
        self._stop.clear()
        self._warm = 0
        self._ready.clear()
        for i in range(max(1, self.cfg.workers)):
            t = threading.Thread(target=self._worker, name=f"oct-worker-{i}", daemon=True)
            t.start()
            self._threads.append(t)
        if self.source is not None:
            t = threading.Thread(target=self._acquire, name="oct-acquire", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout_s)
        self._threads.clear()
        for fut in self._futures.values():
            fut.cancel()
        self._futures.clear()

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Block (in a thread, not on the event loop) until every worker has planned its FFTs."""
        return self._ready.wait(timeout_s)

    def __enter__(self) -> OctEngine:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----------------------------------------------------------------------------- commands
    def live(self, pattern: ScanPattern | None = None) -> None:
        """Continuous live B-scans along `pattern` (default: the aiming cross)."""
        with self._cond:
            if pattern is not None:
                self._live_pattern = pattern
            self._live_on = True
            self._cond.notify_all()

    def pause(self) -> None:
        """Stop live acquisition (a requested volume still completes)."""
        with self._cond:
            self._live_on = False

    def acquire_volume(self, pattern: ScanPattern | None = None) -> Future[Volume]:
        """Acquire one volume along `pattern` (default: the config's raster) after the current
        B-scan; returns at once. Await it with `asyncio.wrap_future(fut)`."""
        if self.source is None:
            raise RuntimeError("acquire_volume needs a RawSource; push B-scans with submit()")
        pattern = pattern or scan_patterns.raster(self.cfg)
        with self._cond:
            vid = self._new_volume(pattern.bscans, pattern.ascans, pattern.extent_mm)
            self._volume_requests.append((vid, pattern))
            self._cond.notify_all()
            return self._futures[vid]

    def _new_volume(self, bscans: int, ascans: int, extent: tuple[float, float]) -> int:
        vid = self._next_volume_id
        self._next_volume_id += 1
        # with re-scans to come, the acquisition thread seals it (`_rescan`)
        self._volumes[vid] = VolumeAssembler(vid, bscans, ascans, self.cfg.depth_pixels,
                                             self.pixel_mm, extent, sealed=self.spoil is None)
        self._futures[vid] = Future()
        return vid

    def submit(self, raw: RawBscan) -> bool:
        """Queue a raw B-scan for processing; never blocks. False if it was dropped (a live one may
        instead displace the oldest waiting live B-scan, which is then counted as dropped)."""
        if raw.data.dtype != np.uint16 or raw.data.ndim != 2 or (
            raw.data.shape[1] != self.cfg.samples_per_ascan
        ):
            raise ValueError(
                f"raw B-scan must be uint16 (A-scans, {self.cfg.samples_per_ascan}), "
                f"got {raw.data.dtype} {raw.data.shape}"
            )
        dropped: _Job | None = None
        accepted = True
        with self._cond:
            self._counts["submitted"] += 1
            vid = raw.volume_id
            if vid is not None and vid not in self._volumes:
                if raw.volume_bscans < 1:
                    raise ValueError("a volume B-scan needs volume_bscans")
                self._next_volume_id = max(self._next_volume_id, vid) + 1
                self._volumes[vid] = VolumeAssembler(
                    vid, raw.volume_bscans, raw.data.shape[0], self.cfg.depth_pixels,
                    self.pixel_mm, (0.0, 0.0))
                self._futures[vid] = Future()
            if len(self._queue) >= max(1, self.cfg.queue_bscans):
                live_waiting = next((j for j in self._queue if j.raw.volume_id is None), None)
                if live_waiting is not None:
                    self._queue.remove(live_waiting)
                    dropped = live_waiting
                else:
                    dropped = _Job(raw, 0.0)
                    accepted = False
            if accepted:
                self._queue.append(_Job(raw, time.perf_counter()))
                self._cond.notify_all()  # a worker (not only the unpaced acquirer) must wake
        if dropped is not None:
            self._count_drop(dropped.raw)
        return accepted

    def _count_drop(self, raw: RawBscan) -> None:
        with self._cond:
            self._counts["dropped"] += 1
            if raw.volume_id is not None:
                self._counts["dropped_volume"] += 1
        if raw.volume_id is not None:
            asm = self._volumes.get(raw.volume_id)
            if asm is not None and asm.drop(raw.index):
                self._finish_volume(raw.volume_id)
            self._accounted()

    def stats(self) -> dict[str, float]:
        with self._cond:
            out: dict[str, float] = dict(self._counts)
            out["queued"] = len(self._queue)
            out["busy_s"] = self._busy_s
        return out

    # ------------------------------------------------------------------------------ workers
    def _worker(self) -> None:
        proc = Processor(self.cfg, self.background)
        try:
            proc.warm_up()  # FFT plans: never made while processing
        except Exception:  # pragma: no cover - unplanned shapes still run, by scipy.fft
            log.exception("OCT worker warm-up failed")
        with self._cond:
            self._warm += 1
            if self._warm >= max(1, self.cfg.workers):
                self._ready.set()
        while True:
            with self._cond:
                while not self._queue and not self._stop.is_set():
                    self._cond.wait(0.1)
                if self._stop.is_set():
                    return
                job = self._queue.popleft()
                self._cond.notify_all()  # room for an unpaced acquirer
            t0 = time.perf_counter()
            try:
                self._process(proc, job)
            except Exception as exc:  # a bad buffer must not kill the engine
                log.exception("OCT processing failed")
                with self._cond:
                    self._counts["errors"] += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
            with self._cond:
                self._busy_s += time.perf_counter() - t0

    def _process(self, proc: Processor, job: _Job) -> None:
        raw = job.raw
        asm = self._volumes.get(raw.volume_id) if raw.volume_id is not None else None
        out = asm.slot(raw.index) if asm is not None else None
        image = proc.bscan(raw.data, out)
        with self._cond:
            self._seq += 1
            seq = self._seq
            self._counts["processed"] += 1
        b = BScan(seq, raw.t_s, raw.pattern, raw.index, raw.offset_mm, image, proc.pixel_mm,
                  raw.volume_id, time.perf_counter() - job.t_submit)
        self.latest_bscan.put(b)
        if self.on_bscan is not None:
            self.on_bscan(b)
        if asm is not None:
            if asm.add(raw.index, raw.t_s, raw.offset_mm):
                self._finish_volume(asm.volume_id)
            self._accounted()

    def _accounted(self) -> None:
        """A volume B-scan was processed or dropped: wake `_wait_accounted`."""
        if self.spoil is not None:
            with self._cond:
                self._cond.notify_all()

    def _finish_volume(self, vid: int) -> None:
        with self._cond:
            asm = self._volumes.pop(vid, None)
            fut = self._futures.pop(vid, None)
            if asm is None:
                return
            self._counts["volumes"] += 1
            if asm.abandoned is not None:
                self._counts["volumes_abandoned"] += 1
        vol = asm.result()
        self.latest_volume.put(vol)
        self.latest_mip.put(vol.mip)
        if self.on_volume is not None:
            self.on_volume(vol)
        if fut is not None and not fut.cancelled():
            fut.set_result(vol)

    # -------------------------------------------------------------------------- acquisition
    def _wait_until(self, t_s: float) -> bool:
        """Sleep (interruptibly) until `now() >= t_s`; False if stopping."""
        while not self._stop.is_set():
            dt = t_s - self.now()
            if dt <= 0:
                return True
            self._stop.wait(min(dt, 0.05))
        return False

    def _acquire(self) -> None:
        assert self.source is not None
        period = self.cfg.bscan_period_s
        k_live = 0
        next_live = self.now()
        while not self._stop.is_set():
            with self._cond:
                while (not self._volume_requests and not self._live_on
                       and not self._stop.is_set()):
                    self._cond.wait(0.1)
                if self._stop.is_set():
                    return
                request = self._volume_requests.popleft() if self._volume_requests else None
                pattern = self._live_pattern
            try:
                if request is not None:
                    self._acquire_volume(*request)
                    next_live = self.now()
                    continue
                t = max(next_live, self.now())
                if self.pace and not self._wait_until(t + pattern.bscan_period_s):
                    return
                raw = self.source.read(pattern, pattern.index_of(k_live), t)
                k_live += 1
                self.submit(raw)
                # the live rate limit (sim: the CPU budget); slots in between are skipped
                min_gap = 1.0 / self.cfg.live_max_rate_hz
                next_live = t + max(period, min_gap)
                late = self.now() - (t + pattern.bscan_period_s)
                if late > min_gap:
                    with self._cond:
                        self._counts["skipped"] += int(late // period)
            except Exception as exc:
                log.exception("OCT acquisition failed")
                with self._cond:
                    self._counts["errors"] += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
                self._stop.wait(0.1)

    def _acquire_volume(self, vid: int, pattern: ScanPattern) -> None:
        assert self.source is not None
        t0 = self.now()
        for b in range(pattern.bscans):
            if self._stop.is_set():
                return
            t = t0 + b * pattern.bscan_period_s
            if self.pace and not self._wait_until(t + pattern.bscan_period_s):
                return
            if not self.pace:
                self._wait_for_room()
            self._read_volume_bscan(vid, pattern, b, t, never_coming=range(b, pattern.bscans))
        if self.spoil is not None:
            self._rescan(vid, pattern, t0, t0 + pattern.bscans * pattern.bscan_period_s)

    def _read_volume_bscan(self, vid: int, pattern: ScanPattern, index: int, t_s: float, *,
                           never_coming: Iterable[int]) -> None:
        """Read and submit one B-scan of volume `vid`. Should the source raise, the B-scans
        `never_coming` will not: the volume is abandoned (delivered, flagged, once those in
        flight are processed) before the error goes on to the acquisition loop, so that no
        volume waits forever on a failed card."""
        assert self.source is not None
        try:
            raw = self.source.read(pattern, index, t_s, volume_id=vid)
        except Exception as exc:
            asm = self._volumes.get(vid)
            if asm is not None and asm.abandon(f"acquisition failed: {type(exc).__name__}: {exc}",
                                               never_coming):
                self._finish_volume(vid)
            raise
        if raw.volume_id != vid:  # a source that ignores volume ids
            raw = RawBscan(raw.data, raw.t_s, raw.pattern, raw.index, raw.offset_mm, vid,
                           pattern.bscans, raw.meta)
        self.submit(raw)

    def _rescan(self, vid: int, pattern: ScanPattern, t0_s: float, t_end_s: float) -> None:
        """After the first pass [t0_s, t_end_s): acquire its spoiled B-scans again (oct/spoil.py's
        rule), then seal the volume (abandoned if the controller withdrew or the re-scans ran
        past the limit). Returns early (the volume unsealed, its future cancelled by `stop`) only
        when the engine stops."""
        tracker = self.spoil
        assert tracker is not None
        asm = self._volumes.get(vid)
        if asm is None:
            return
        bs, n = pattern.bscan_period_s, pattern.bscans
        # the first pass processed: the workers write into the rows in place, and a re-scan of
        # a row still being written would race it
        if not self._wait_accounted(asm, None):
            return
        if self.pace and not self._wait_until(t_end_s + STATUS_LAG_S):  # the statuses are in
            return
        if tracker.withdrew(t0_s, t_end_s):
            self._seal(vid, asm, "withdrawn during the volume")
            return
        bad = [tracker.spoiled(t0_s + b * bs, t0_s + (b + 1) * bs) for b in range(n)]
        queue = RescanQueue(bad, tracker.margin_bscans, rescan_limit(n, tracker.max_fraction))
        t_next = t_end_s
        while queue:
            if self._stop.is_set():
                return
            if queue.over_limit:
                self._seal(vid, asm, "re-scans past the limit")
                return
            k = queue.pop()
            if not self._wait_accounted(asm, k):  # its earlier re-scan, still being processed
                return
            t = max(t_next, self.now()) if self.pace else t_next
            if self.pace and not self._wait_until(t + bs):
                return
            if not self.pace:
                self._wait_for_room()
            asm.reopen(k)
            self._read_volume_bscan(vid, pattern, k, t, never_coming=(k,))
            with self._cond:
                self._counts["rescans"] += 1
            if self.pace and not self._wait_until(t + bs + STATUS_LAG_S):
                return
            if tracker.withdrew(t, t + bs):
                self._seal(vid, asm, "withdrawn during re-scans")
                return
            queue.done(k, tracker.spoiled(t, t + bs))
            t_next = t + bs
        self._seal(vid, asm, None)

    def _wait_accounted(self, asm: VolumeAssembler, index: int | None) -> bool:
        """Wait until B-scan `index` (None: all) of `asm` is processed or dropped; False if
        stopping."""
        with self._cond:
            while not asm.accounted_for(index):
                if self._stop.is_set():
                    return False
                self._cond.wait(0.05)
        return True

    def _seal(self, vid: int, asm: VolumeAssembler, abandoned: str | None) -> None:
        if asm.seal(abandoned):
            self._finish_volume(vid)

    def _wait_for_room(self) -> None:
        """Unpaced acquisition (a recorded or simulated source with no real-time deadline) waits
        for the workers instead of outrunning them into drops."""
        with self._cond:
            while len(self._queue) >= max(1, self.cfg.queue_bscans) and not self._stop.is_set():
                self._cond.wait(0.05)

    def drain(self, timeout_s: float = 10.0) -> bool:
        """Wait (in the caller's thread: tests, scripts) until the queue is empty and the workers
        idle. Not for the event loop."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._cond:
                idle = not self._queue
            if idle:
                time.sleep(0.01)
                with self._cond:
                    if not self._queue:
                        s = self._counts
                        if s["processed"] + s["dropped"] + s["errors"] >= s["submitted"]:
                            return True
            time.sleep(0.005)
        return False


__all__ = ["BScan", "Latest", "OctEngine", "RawBscan", "RawSource", "Volume"]
