"""The OCT pipeline's FFT: forward complex64 transforms along one axis, in place, with plans made
once (at start-up) and cached per (shape, axis).

Backend, chosen by measurement on the 2-core CI machine (`python -m octbot.oct.fft`: 512 × 3072
complex64 per B-scan, 8 distinct B-scans so the input comes from memory, median of 5 rounds;
issue 12's figures in brackets):

    numpy.fft                          18.1 ms/B-scan  (complex128 inside)
    scipy.fft (pocketfft), 1 worker     5.0 ms         [4.6]
    scipy.fft, 2 workers                3.7 ms
    pyFFTW 1 thread, MEASURE/PATIENT    4.5 / 4.5 ms   [2.7]
    pyFFTW 2 threads, MEASURE/PATIENT   2.6 / 2.4 ms   [1.3]

and in the pipeline's own layout (a (3072, 32) block in cache → rows, one thread, per 512
A-scans): FFTW_MEASURE 3.24 ms, FFTW_PATIENT 2.08 ms; scipy.fft along axis 0 in place 4.5 ms.
pyFFTW (FFTW 3, a 10 MB wheel) is the fastest that installs from PyPI without MKL (mkl_fft:
0.9 ms in the issue, but ≈1 GB). The engine runs one worker per core, each with one-thread plans
on cache-sized blocks: no synchronization between the cores, and the block stays in L2 from the
resampler to the log step. When pyFFTW does not import, scipy.fft takes over (one log line says
so); results agree to float32 rounding (tests/test_oct_engine.py).

Plans are made in `plan()` (called from `Processor.warm_up`), never while processing: a shape
that was not planned is transformed by scipy.fft for that call (`unplanned` counts them), since
FFTW_MEASURE planning takes 0.01–0.2 s and overwrites its arrays.
"""

from __future__ import annotations

import logging
import os
import pickle
import platform
import threading
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import scipy.fft
from numpy.typing import NDArray

log = logging.getLogger(__name__)

# FFTW_PATIENT: on the CI machine its plans for 3072-point blocks of 32 A-scans (transposing,
# one thread) took 2.08 ms per 512 A-scans against MEASURE's 3.24 (16 A-scans: 1.83 vs 2.94), for
# 4–6 s of planning per shape; that planning happens once per machine, then comes from the wisdom
# file (WISDOM_PATH) in milliseconds.
PLANNER = "FFTW_PATIENT"
WISDOM_PATH = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "octbot" / (
    f"fftw-wisdom-{platform.node() or 'host'}-{platform.machine()}.bin")
_warned = False
_warn_lock = threading.Lock()
_wisdom_lock = threading.Lock()  # FFTW's planner is not reentrant; wisdom I/O is serialized too
_wisdom_loaded = False


def _load_wisdom(pyfftw: ModuleType) -> None:
    global _wisdom_loaded
    if _wisdom_loaded:
        return
    _wisdom_loaded = True
    try:
        pyfftw.import_wisdom(pickle.loads(WISDOM_PATH.read_bytes()))
    except FileNotFoundError:
        pass
    except Exception as exc:  # a corrupt or foreign file: plan afresh, overwrite it later
        log.warning("FFTW wisdom %s unreadable (%s): planning afresh", WISDOM_PATH, exc)


def _save_wisdom(pyfftw: ModuleType) -> None:
    try:
        WISDOM_PATH.parent.mkdir(parents=True, exist_ok=True)
        tmp = WISDOM_PATH.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(pickle.dumps(pyfftw.export_wisdom()))
        tmp.replace(WISDOM_PATH)
    except OSError as exc:  # a read-only home: plans still work, only start-up is slower
        log.warning("FFTW wisdom not saved to %s: %s", WISDOM_PATH, exc)


def _load_pyfftw() -> ModuleType:
    """Import pyFFTW (a separate function so that tests can simulate it missing)."""
    import pyfftw

    return pyfftw


def _pyfftw_or_none() -> ModuleType | None:
    global _warned
    try:
        return _load_pyfftw()
    except Exception as exc:  # ImportError, or a broken FFTW shared library (OSError)
        with _warn_lock:
            if not _warned:
                log.warning("pyFFTW unavailable (%s: %s): OCT FFT by scipy.fft (pocketfft), "
                            "≈1.5× slower", type(exc).__name__, exc)
                _warned = True
        return None


class Fft:
    """Forward complex FFTs of complex64 arrays along `axis`, in place where planned. One instance
    per thread (an FFTW plan object holds its arrays); `threads` FFTW threads per transform.
    `use_pyfftw=False` forces scipy.fft; None takes pyFFTW if it imports."""

    def __init__(self, threads: int = 1, *, use_pyfftw: bool | None = None,
                 planner: str = PLANNER) -> None:
        self.threads = max(1, int(threads))
        self.planner = planner
        self._pyfftw = _pyfftw_or_none() if use_pyfftw is not False else None
        self.name = "pyfftw" if self._pyfftw is not None else "scipy"
        self._plans: dict[tuple[tuple[int, ...], int], object] = {}
        self._bound: dict[tuple[int, ...], tuple[object, NDArray, NDArray]] = {}
        self.unplanned = 0  # transforms of shapes that had no plan (done by scipy.fft)

    @property
    def alignment(self) -> int:
        return int(self._pyfftw.simd_alignment) if self._pyfftw is not None else 16

    def empty(self, shape: tuple[int, ...]) -> NDArray[np.complex64]:
        """A complex64 C-contiguous array aligned as FFTW's SIMD plans need (numpy gives 16 B)."""
        if self._pyfftw is None:
            return np.empty(shape, dtype=np.complex64)
        return self._pyfftw.empty_aligned(shape, dtype=np.complex64)

    def plan(self, shape: tuple[int, ...], axis: int) -> None:
        """Make (once) the in-place plan for C-contiguous complex64 arrays of `shape` along `axis`.
        Start-up work: FFTW_MEASURE times candidate algorithms on scratch arrays."""
        if self._pyfftw is None:
            return
        key = (tuple(int(s) for s in shape), axis % len(shape))
        if key in self._plans:
            return
        buf = self._pyfftw.empty_aligned(key[0], dtype=np.complex64)
        self._plans[key] = self._make_plan(buf, buf, key[1])

    def plan_t(self, shape: tuple[int, int]) -> None:
        """Plan `forward_t` for sources of `shape` = (points, rows)."""
        if self._pyfftw is None:
            return
        key = (tuple(int(s) for s in shape), -1)
        if key in self._plans:
            return
        src = self._pyfftw.empty_aligned(key[0], dtype=np.complex64)
        dst = self._pyfftw.empty_aligned(key[0][::-1], dtype=np.complex64)
        self._plans[key] = self._make_plan(src, dst.T, 0)

    def _make_plan(self, src: NDArray, dst: NDArray, axis: int) -> object:
        fftw = self._pyfftw
        assert fftw is not None
        with _wisdom_lock:
            _load_wisdom(fftw)
            before = fftw.export_wisdom()
            t0 = time.perf_counter()
            plan = fftw.FFTW(src, dst, axes=(axis,), direction="FFTW_FORWARD",
                             flags=(self.planner,), threads=self.threads)
            if fftw.export_wisdom() != before:  # a new shape: keep what the planner learnt
                log.info("FFTW %s plan for %s along axis %d made in %.1f s (saved as wisdom)",
                         self.planner, src.shape, axis, time.perf_counter() - t0)
                _save_wisdom(fftw)
        return plan

    def forward_t(self, src: NDArray[np.complex64], dst: NDArray[np.complex64]
                  ) -> NDArray[np.complex64]:
        """dst[r, :] = DFT of src[:, r]: the transform along axis 0 of a (points, rows) block,
        written transposed into (rows, points). FFTW does the transpose in its last pass, which
        is cheaper than the transform in place along the strided axis (2.85 vs 3.3 ms per 512
        A-scans of 3072 points, 32-A-scan blocks, in cache) and leaves rows for the log step."""
        bound = self._bound.get(src.shape)
        if bound is not None and bound[1] is src and bound[2] is dst:  # the Processor's buffers
            bound[0].execute()  # type: ignore[attr-defined]  # releases the GIL
            return dst
        if src.ndim != 2 or dst.shape != src.shape[::-1]:
            raise ValueError(f"forward_t: dst {dst.shape} must be src {src.shape} transposed")
        plan = self._plans.get((src.shape, -1)) if self._plans else None
        a = self.alignment
        if (plan is not None and src.dtype == dst.dtype == np.complex64
                and src.flags.c_contiguous and dst.flags.c_contiguous
                and src.ctypes.data % a == 0 and dst.ctypes.data % a == 0):
            plan.update_arrays(src, dst.T)  # type: ignore[attr-defined]
            # the same buffers come back every block: skip the checks next time (≈10 µs a call,
            # holding the GIL, 32 calls a B-scan)
            self._bound[src.shape] = (plan, src, dst)
            plan.execute()  # type: ignore[attr-defined]
            return dst
        if self._pyfftw is not None:
            self.unplanned += 1
        dst[...] = scipy.fft.fft(src, axis=0, workers=self.threads, overwrite_x=True).T
        return dst

    def forward(self, x: NDArray[np.complex64], axis: int) -> NDArray[np.complex64]:
        """The forward DFT of `x` along `axis` (unnormalized, as numpy's), in place when `x` has
        a plan (aligned, C-contiguous, complex64); returns the result."""
        plan = self._plans.get((x.shape, axis % x.ndim)) if self._plans else None
        if (plan is not None and x.dtype == np.complex64 and x.flags.c_contiguous
                and x.ctypes.data % self.alignment == 0):
            plan.update_arrays(x, x)  # type: ignore[attr-defined]
            plan.execute()  # type: ignore[attr-defined]  # releases the GIL
            return x
        if self._pyfftw is not None:
            self.unplanned += 1
        return scipy.fft.fft(x, axis=axis, workers=self.threads, overwrite_x=True)


def compare(fft_length: int = 3072, ascans: int = 512, distinct: int = 8,
            repeats: int = 8, rounds: int = 5) -> list[tuple[str, float]]:
    """ms per (ascans × fft_length) complex64 forward FFT for each library and thread count, over
    `distinct` different inputs (so that they come from memory, not the cache); the median of
    `rounds` interleaved rounds (the shared CI machine's speed drifts by ±20 % within a minute)."""
    rng = np.random.default_rng(0)
    shape = (ascans, fft_length)
    bufs = []
    for _ in range(distinct):
        b = Fft().empty(shape)
        b[:] = rng.standard_normal(shape) + 1j * rng.standard_normal(shape)
        bufs.append(b)

    def timed(fn) -> float:  # type: ignore[no-untyped-def]
        fn(bufs[0])
        t = time.perf_counter()
        for r in range(repeats):
            fn(bufs[r % distinct])
        return (time.perf_counter() - t) / repeats * 1e3

    cases = [("numpy.fft", lambda b: np.fft.fft(b, axis=1))]
    for w in (1, 2):
        cases.append((f"scipy.fft workers={w}",
                      lambda b, w=w: scipy.fft.fft(b, axis=1, workers=w, overwrite_x=True)))
    if _pyfftw_or_none() is not None:
        for th in (1, 2):
            for planner in ("FFTW_MEASURE", PLANNER):
                f = Fft(th, planner=planner)
                f.plan(shape, 1)
                cases.append((f"pyfftw threads={th} {planner}", lambda b, f=f: f.forward(b, 1)))
    times: dict[str, list[float]] = {name: [] for name, _ in cases}
    for _ in range(rounds):
        for name, fn in cases:
            times[name].append(timed(fn))
    return [(name, float(np.median(t))) for name, t in times.items()]


if __name__ == "__main__":  # pragma: no cover
    import sys

    for name, ms in compare(int(sys.argv[1]) if len(sys.argv) > 1 else 3072):
        print(f"{name:34s} {ms:7.2f} ms/B-scan  {512 / ms * 1e3:9.0f} A-scans/s")
