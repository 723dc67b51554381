"""The AlazarTech digitizer (an 800 MS/s ATS9360/ATS9373-class card, SPEC §1) over the ATS-SDK,
with ctypes on `libATSApi.so`; implements `octbot.hw.frames.Digitizer`.

The rig. The balanced receiver drives one input (±400 mV, 50 Ω, DC: the ATS9360's only range);
the Axsun swept source's k-clock is the sample clock (`FAST_EXTERNAL_CLOCK`, the ATS9360's
external clock input), its sweep trigger the external trigger (TRIG IN), one record per sweep:
100 kHz A-scans (`[rig.digitizer] ascan_rate_hz`). The acquisition is NPT AutoDMA
(`ADMA_NPT | ADMA_EXTERNAL_STARTCAPTURE`, acquiring until aborted): a ring of `buffers`
page-aligned host buffers of `records_per_buffer` × `samples_per_record` uint16 is posted to the
board; `read()` waits for the oldest (`AlazarWaitAsyncBufferComplete`: buffers complete in the
order they were posted), copies it out and posts it again.

Calls, in the ATS-SDK programmer's guide's order: AlazarGetBoardBySystemID, AlazarGetBoardKind,
AlazarGetChannelInfo (bits per sample), AlazarSetCaptureClock, AlazarInputControlEx,
AlazarSetTriggerOperation (engine J on TRIG IN, K disabled), AlazarSetExternalTrigger,
AlazarSetTriggerDelay, AlazarSetTriggerTimeOut (0: never trigger by itself, a record without a
sweep is no A-scan), AlazarOCTIgnoreBadClock (optional), AlazarSetRecordSize (no pre-trigger
samples: NPT), AlazarBeforeAsyncRead, AlazarPostAsyncBuffer × buffers, AlazarStartCapture; then
AlazarWaitAsyncBufferComplete / AlazarPostAsyncBuffer per buffer, AlazarAbortAsyncRead to stop.
Every function's argtypes and restype are declared from AlazarApi.h before its first call (the
board handle is a `void *`: undeclared, ctypes would cut it to a C int). Any return code but
ApiSuccess is a `DeviceFault` naming the function and `AlazarErrorToText`'s text; so is a ctypes
error in the call (a library that raises instead of returning must not end the engine).

Samples. The ATS9360/ATS9373 are 12-bit cards whose codes sit in the upper 12 bits of each
16-bit sample (QCoDeS ATS9373 driver: "converted to uint16 type with a bit shift by 4 bits"); the
driver shifts them down by 16 − bits per sample (AlazarGetChannelInfo), so a `SpectraBuffer`
holds 0…4095 counts, as the OCT engine takes them (`[oct] adc_bits = 12`).

Time. A record's trigger time is not in an NPT buffer (record headers are traditional-mode only,
AlazarApi.h), so it is estimated from the record counter: the swept source triggers at a
constant rate, so record k is at k / ascan_rate_hz on the board's time line (0 = the first
trigger), and buffer n's last record, (n + 1)·R − 1 (R records a buffer), triggered at
((n + 1)·R − 1) / ascan_rate_hz. The host sees the buffer when `AlazarWaitAsyncBufferComplete`
returns: after that record's samples (samples_per_record / the k-clock's rate: 3.5 µs for 2816
samples at 800 MS/s), its DMA and the host's wake-up. `ClockMap` takes the least-delayed of the
last 256 buffers (≈1.6 s at 6.4 ms each, which follows a clock drift of ppm) as the offset
between the two time lines; `t_s` = that offset + first record / rate. So `t_s` is late, never
early, by the least such delay in the window (the record's few µs plus a wake-up of µs to a
fraction of a ms on a loaded host: an estimate, not a measured figure). A buffer the host takes
late (complete before the wait began) does not make it look younger.

Overflow. If the host does not post buffers back in time, the card's FIFO overflows, the
acquisition stops and the wait returns ApiBufferOverflow. The SDK keeps no count of what was lost
(`GET_RECORDS_CAPTURED` counts per buffer in dual-port mode), so `lost_records` is estimated from
the time gap: the triggers, at ascan_rate_hz, between the last record delivered and the moment
the overflow was reported (on the board's time line above) — the records the card acquired and
dropped, and the sweeps after it stopped. The acquisition is then aborted; `start()` re-arms it.

Threads. `start()`, `read()` and `stop()` are blocking calls for the OCT engine's thread. `stop()`
may come from another thread while `read()` waits: the wait then ends (the abort) and `read()`
raises; buffers are released only after the abort succeeded (a failed abort keeps them alive for
the life of the process: the board may still write into them). The clock must be readable from
any thread (`clock.thread_safe`: the daemon's `PreciseClock`).
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import mmap
import threading
from typing import Any

import numpy as np
from numpy.typing import NDArray

from octbot.clock import Clock
from octbot.config import AlazarBackend
from octbot.hw.frames import ClockMap, SpectraBuffer
from octbot.hw.protocols import DeviceFault

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------- ATS-SDK values
# Return codes: AlazarError.h, enum RETURN_CODE (API_RETURN_CODE_STARTS = 0x200).
API_SUCCESS = 512  # ApiSuccess
API_FAILED = 513  # ApiFailed
API_DMA_IN_PROGRESS = 518  # ApiDmaInProgress: the buffer waited on is not the oldest posted
API_BUFFER_NOT_READY = 573  # ApiBufferNotReady: the buffer is not posted
API_WAIT_TIMEOUT = 579  # ApiWaitTimeout
API_WAIT_CANCELED = 580  # ApiWaitCanceled
API_BUFFER_OVERFLOW = 582  # ApiBufferOverflow: the on-board memory overflowed

# Clock: AlazarCmd.h, enum ALAZAR_CLOCK_SOURCES / ALAZAR_SAMPLE_RATES / ALAZAR_CLOCK_EDGES.
FAST_EXTERNAL_CLOCK = 0x2  # the ATS9360/ATS9373 external clock (QCoDeS: "FAST_EXTERNAL_CLOCK": 2)
SAMPLE_RATE_USER_DEF = 0x40  # "the clock source is external, pass SAMPLE_RATE_USER_DEF"
CLOCK_EDGE_RISING = 0x0
# Inputs: AlazarCmd.h, ALAZAR_CHANNELS / ALAZAR_COUPLINGS / ALAZAR_IMPEDANCES.
CHANNELS = {"A": 0x1, "B": 0x2}  # CHANNEL_A, CHANNEL_B
DC_COUPLING = 0x2
IMPEDANCE_50_OHM = 0x2
# AlazarCmd.h, enum ALAZAR_INPUT_RANGES: the ± ranges, by their full scale in mV.
INPUT_RANGES_MV = {
    20: 0x1,
    40: 0x2,
    50: 0x3,
    80: 0x4,
    100: 0x5,
    125: 0x28,
    200: 0x6,
    250: 0x30,
    400: 0x7,
    500: 0x8,
    800: 0x9,
    1000: 0xA,
    1250: 0x21,
    2000: 0xB,
    2500: 0x25,
    4000: 0xC,
    5000: 0xD,
    8000: 0xE,
    10000: 0xF,
    16000: 0x12,
    20000: 0x10,
    40000: 0x11,
}
# Triggers: AlazarCmd.h, ALAZAR_TRIGGER_OPERATIONS / _ENGINES / _SOURCES / _SLOPES and
# ALAZAR_EXTERNAL_TRIGGER_RANGES.
TRIG_ENGINE_OP_J = 0x0
TRIG_ENGINE_J = 0x0
TRIG_ENGINE_K = 0x1
TRIG_EXTERNAL = 0x2
TRIG_DISABLE = 0x3
TRIGGER_SLOPES = {"positive": 0x1, "negative": 0x2}  # TRIGGER_SLOPE_POSITIVE / _NEGATIVE
TRIGGER_RANGES = {"TTL": 0x2, "2V5": 0x3}  # ETR_TTL, ETR_2V5
TRIGGER_LEVEL_ZERO = 128  # the level code of 0 V (AlazarSetTriggerOperation's remarks)
# AutoDMA: AlazarApi.h, enum ALAZAR_ADMA_MODES / ALAZAR_ADMA_FLAGS.
ADMA_NPT = 0x200  # one record per trigger, post-trigger samples only
ADMA_EXTERNAL_STARTCAPTURE = 0x1  # the acquisition starts at AlazarStartCapture
RECORDS_UNLIMITED = 0x7FFFFFFF  # recordsPerAcquisition: "acquire indefinitely until aborted"
# Board models: AlazarApi.h, enum BoardTypes (the names, for messages).
BOARD_NAMES = {
    13: "ATS9870",
    14: "ATS9350",
    18: "ATS9351",
    25: "ATS9360",
    27: "ATS9370",
    29: "ATS9373",
    33: "ATS9371",
    35: "ATS9352",
    44: "ATS9353",
}
# Record-length rule (minimum, multiple) of the boards this driver is for (QCoDeS ATS9360 and
# ATS9373 drivers: samples_divisor = 128, min_value = 256); others are left to the board to refuse
RECORD_RULES = {25: (256, 128), 29: (256, 128), 33: (256, 128)}

# The functions called, as AlazarApi.h declares them (HANDLE = void *, U32 = uint32, U8 = uint8,
# RETURN_CODE and enums = int, `long` transferOffset = C long).
_U32, _U8, _H = ctypes.c_uint32, ctypes.c_uint8, ctypes.c_void_p
PROTOTYPES: dict[str, tuple[Any, tuple[Any, ...]]] = {
    "AlazarGetBoardBySystemID": (_H, (_U32, _U32)),
    "AlazarGetBoardKind": (ctypes.c_int, (_H,)),
    "AlazarGetChannelInfo": (ctypes.c_int, (_H, ctypes.POINTER(_U32), ctypes.POINTER(_U8))),
    "AlazarSetCaptureClock": (ctypes.c_int, (_H, _U32, _U32, _U32, _U32)),
    "AlazarInputControlEx": (ctypes.c_int, (_H, _U32, _U32, _U32, _U32)),
    "AlazarSetTriggerOperation": (ctypes.c_int, (_H,) + (_U32,) * 9),
    "AlazarSetExternalTrigger": (ctypes.c_int, (_H, _U32, _U32)),
    "AlazarSetTriggerDelay": (ctypes.c_int, (_H, _U32)),
    "AlazarSetTriggerTimeOut": (ctypes.c_int, (_H, _U32)),
    "AlazarOCTIgnoreBadClock": (
        ctypes.c_int,
        (
            _H,
            _U32,
            ctypes.c_double,
            ctypes.c_double,
            ctypes.POINTER(ctypes.c_double),
            ctypes.POINTER(ctypes.c_double),
        ),
    ),
    "AlazarSetRecordSize": (ctypes.c_int, (_H, _U32, _U32)),
    "AlazarBeforeAsyncRead": (ctypes.c_int, (_H, _U32, ctypes.c_long, _U32, _U32, _U32, _U32)),
    "AlazarPostAsyncBuffer": (ctypes.c_int, (_H, ctypes.c_void_p, _U32)),
    "AlazarStartCapture": (ctypes.c_int, (_H,)),
    "AlazarWaitAsyncBufferComplete": (ctypes.c_int, (_H, ctypes.c_void_p, _U32)),
    "AlazarAbortAsyncRead": (ctypes.c_int, (_H,)),
    "AlazarErrorToText": (ctypes.c_char_p, (ctypes.c_int,)),
}

PAGE_BYTES = mmap.PAGESIZE
# buffers whose abort failed: the board may still write into them, so they are never freed
_UNRELEASED: list[list[NDArray[np.uint16]]] = []


def _page_aligned(records: int, samples: int) -> NDArray[np.uint16]:
    """A zeroed (records, samples) uint16 array starting on a page boundary (DMA buffers)."""
    nbytes = records * samples * 2
    raw = np.zeros(nbytes + PAGE_BYTES, dtype=np.uint8)
    start = (-raw.ctypes.data) % PAGE_BYTES
    return raw[start : start + nbytes].view(np.uint16).reshape(records, samples)


def load_library(path: str) -> ctypes.CDLL:
    try:
        return ctypes.CDLL(path)
    except OSError as exc:
        raise DeviceFault(
            f"alazar: cannot load {path} (install AlazarTech's ATS-SDK and its driver; it is not "
            f"on PyPI): {exc}"
        ) from None


class AlazarDigitizer:
    """One AlazarTech board in NPT AutoDMA on an external k-clock and trigger (module docstring).

    `library`: the loaded ATS-SDK (None: load `backend.library` with ctypes), or any object with
    the same functions (tests pass a fake C boundary)."""

    def __init__(
        self, backend: AlazarBackend, clock: Clock, *, library: ctypes.CDLL | object | None = None
    ) -> None:
        if not clock.thread_safe:
            raise ValueError(
                "the digitizer runs in the OCT engine's thread: it needs a clock "
                "readable from any thread (PreciseClock)"
            )
        if backend.input_range_mv not in INPUT_RANGES_MV:
            allowed = ", ".join(str(mv) for mv in INPUT_RANGES_MV)
            raise DeviceFault(
                f"alazar: input_range_mv = {backend.input_range_mv} is no ATS-SDK "
                f"input range (±mV: {allowed})"
            )
        self.backend = backend
        self.clock = clock
        self.name = f"alazar {backend.system_id}/{backend.board_id}"
        self.samples_per_record = backend.samples_per_record
        self.records_per_buffer = backend.records_per_buffer
        self.lost_records = 0
        self.board_kind = 0
        self.bits_per_sample = 0
        self.trigger_cycle_s: float | None = None  # measured by AlazarOCTIgnoreBadClock
        self._lib: Any = load_library(backend.library) if library is None else library
        self._fns: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._handle: int | None = None
        self._ring: list[NDArray[np.uint16]] = []
        self._armed = False  # BeforeAsyncRead done, not yet aborted
        self._generation = 0  # counts stops: a read that outlives one must not touch the ring
        self._next = 0  # ring index of the oldest posted buffer
        self._seq = 0
        self._records = 0  # records delivered since the acquisition started
        self._shift = 0
        self._clock_map = ClockMap(min_delay_s=0.0)
        self._offset_s: float | None = None  # host − board time line, from the clock map
        self._t_start_s = 0.0

    # ------------------------------------------------------------------------------ the C calls
    def _fn(self, name: str) -> Any:
        fn = self._fns.get(name)
        if fn is None:
            try:
                fn = getattr(self._lib, name)
            except AttributeError:
                raise DeviceFault(
                    f"alazar: {self.backend.library} has no {name} (an older ATS-SDK?)"
                ) from None
            restype, argtypes = PROTOTYPES[name]
            fn.restype = restype
            fn.argtypes = list(argtypes)
            self._fns[name] = fn
        return fn

    def _raw(self, name: str, *args: Any) -> Any:
        try:
            return self._fn(name)(*args)
        except DeviceFault:
            raise
        except Exception as exc:  # ctypes.ArgumentError, a library raising: one clear line
            raise DeviceFault(f"alazar: {name} raised {type(exc).__name__}: {exc}") from None

    def error_text(self, code: int) -> str:
        try:
            text = self._fn("AlazarErrorToText")(code)
        except Exception:  # the message must not hide the error it explains
            text = None
        return text.decode(errors="replace") if text else f"return code {code}"

    def _call(self, name: str, *args: Any) -> None:
        rc = self._raw(name, *args)
        if rc != API_SUCCESS:
            raise DeviceFault(f"alazar: {name} failed: {self.error_text(rc)} ({rc})")

    # ---------------------------------------------------------------------------- acquisition
    def start(self) -> None:
        """Open the board, configure it, post the ring and start the capture (blocking)."""
        with self._lock:
            if self._armed:
                return
            try:
                self._start()
            except BaseException:
                self._stop_locked()
                raise

    def _start(self) -> None:
        b = self.backend
        handle = self._raw("AlazarGetBoardBySystemID", b.system_id, b.board_id)
        if not handle:
            raise DeviceFault(
                f"alazar: no board {b.board_id} in system {b.system_id} (AlazarGetBoardBySystemID "
                "returned NULL): is the card seen (lspci) and AlazarTech's driver loaded?"
            )
        self._handle = handle
        self.board_kind = int(self._raw("AlazarGetBoardKind", handle))
        if self.board_kind == 0:
            raise DeviceFault("alazar: AlazarGetBoardKind failed (an invalid board handle)")
        memory = ctypes.c_uint32()
        bits = ctypes.c_uint8()
        self._call("AlazarGetChannelInfo", handle, ctypes.byref(memory), ctypes.byref(bits))
        self.bits_per_sample = int(bits.value)
        if not 8 < self.bits_per_sample <= 16:
            raise DeviceFault(
                f"alazar: {self.model} has {self.bits_per_sample}-bit samples; "
                "this driver takes 16-bit sample words (9–16-bit boards)"
            )
        self._shift = 16 - self.bits_per_sample
        rule = RECORD_RULES.get(self.board_kind)
        n = b.samples_per_record
        if rule is not None and (n < rule[0] or n % rule[1]):
            raise DeviceFault(
                f"alazar: samples_per_record = {n}: the {self.model} records a "
                f"multiple of {rule[1]} samples, at least {rule[0]}"
            )
        self._call(
            "AlazarSetCaptureClock",
            handle,
            FAST_EXTERNAL_CLOCK,
            SAMPLE_RATE_USER_DEF,
            CLOCK_EDGE_RISING,
            0,
        )
        self._call(
            "AlazarInputControlEx",
            handle,
            CHANNELS[b.channel],
            DC_COUPLING,
            INPUT_RANGES_MV[b.input_range_mv],
            IMPEDANCE_50_OHM,
        )
        self._call(
            "AlazarSetTriggerOperation",
            handle,
            TRIG_ENGINE_OP_J,
            TRIG_ENGINE_J,
            TRIG_EXTERNAL,
            TRIGGER_SLOPES[b.trigger_slope],
            b.trigger_level_code,
            TRIG_ENGINE_K,
            TRIG_DISABLE,
            TRIGGER_SLOPES["positive"],
            TRIGGER_LEVEL_ZERO,
        )
        self._call("AlazarSetExternalTrigger", handle, DC_COUPLING, TRIGGER_RANGES[b.trigger_range])
        self._call("AlazarSetTriggerDelay", handle, b.trigger_delay_samples)
        self._call("AlazarSetTriggerTimeOut", handle, 0)
        if b.ignore_bad_clock_good_s > 0:
            cycle, width = ctypes.c_double(), ctypes.c_double()
            self._call(
                "AlazarOCTIgnoreBadClock",
                handle,
                1,
                b.ignore_bad_clock_good_s,
                b.ignore_bad_clock_bad_s,
                ctypes.byref(cycle),
                ctypes.byref(width),
            )
            self.trigger_cycle_s = float(cycle.value)
        self._call("AlazarSetRecordSize", handle, 0, n)
        channel = CHANNELS[b.channel]
        self._call(
            "AlazarBeforeAsyncRead",
            handle,
            channel,
            0,
            n,
            b.records_per_buffer,
            RECORDS_UNLIMITED,
            ADMA_NPT | ADMA_EXTERNAL_STARTCAPTURE,
        )
        self._armed = True
        self._ring = [_page_aligned(b.records_per_buffer, n) for _ in range(b.buffers)]
        for buf in self._ring:
            self._call("AlazarPostAsyncBuffer", handle, buf.ctypes.data, buf.nbytes)
        self._next = self._seq = self._records = 0
        self._clock_map = ClockMap(min_delay_s=0.0)
        self._offset_s = None
        self._t_start_s = self.clock.now()
        self._call("AlazarStartCapture", handle)

    @property
    def model(self) -> str:
        return BOARD_NAMES.get(self.board_kind, f"board kind {self.board_kind}")

    def read(self, timeout_s: float) -> SpectraBuffer:
        """The oldest posted buffer once it is full (blocking, up to `timeout_s`), copied out;
        the buffer is posted again. `DeviceFault` on an overflow, a timeout or an SDK error."""
        with self._lock:
            if not self._armed or self._handle is None:
                raise DeviceFault("alazar: not acquiring (start() first, or again after a fault)")
            handle, generation = self._handle, self._generation
            buf = self._ring[self._next]
        timeout_ms = max(1, round(timeout_s * 1000))
        rc = self._raw("AlazarWaitAsyncBufferComplete", handle, buf.ctypes.data, timeout_ms)
        t_host = self.clock.now()
        with self._lock:
            if generation != self._generation or not self._armed:
                raise DeviceFault("alazar: the acquisition was stopped during the wait")
            if rc == API_BUFFER_OVERFLOW:
                lost = self._missed_records(t_host)
                self.lost_records += lost
                self._stop_locked()
                raise DeviceFault(
                    f"alazar: DMA overflow: ≈{lost} records lost (the host did not post buffers "
                    f"back in time; {self.lost_records} in all); the acquisition stopped"
                )
            if rc == API_WAIT_TIMEOUT:  # still armed: the sweeps may yet come
                raise DeviceFault(
                    f"alazar: no buffer within {timeout_s:g} s: no sweep trigger on TRIG IN or no "
                    "k-clock on the external clock input (is the swept source on and sweeping?)"
                )
            if rc != API_SUCCESS:
                text = self.error_text(rc)
                self._stop_locked()
                raise DeviceFault(
                    f"alazar: AlazarWaitAsyncBufferComplete failed: {text} ({rc}); "
                    "the acquisition stopped"
                )
            data = buf >> self._shift if self._shift else buf.copy()
            first = self._records
            r = self.records_per_buffer
            rate = self.backend.ascan_rate_hz
            t_last_board = (first + r - 1) / rate  # the buffer's last trigger
            self._offset_s = self._clock_map.to_host(t_last_board, t_host) - t_last_board
            out = SpectraBuffer(self._seq, first, self._offset_s + first / rate, t_host, data)
            try:
                self._call("AlazarPostAsyncBuffer", handle, buf.ctypes.data, buf.nbytes)
            except DeviceFault:
                self._stop_locked()  # a hole in the ring: the order of the buffers is lost
                raise
            self._seq += 1
            self._records += r
            self._next = (self._next + 1) % len(self._ring)
            return out

    def _missed_records(self, t_host: float) -> int:
        """Triggers between the last record delivered and `t_host` (module docstring)."""
        rate = self.backend.ascan_rate_hz
        # before any buffer: the first trigger follows the start by at most a sweep
        offset = self._t_start_s if self._offset_s is None else self._offset_s
        board_now_s = t_host - offset
        return max(0, int(board_now_s * rate) + 1 - self._records)

    def stop(self) -> None:
        """Abort the acquisition and release the buffers; idempotent, safe after any error."""
        with self._lock:
            self._stop_locked()

    def _stop_locked(self) -> None:
        self._generation += 1
        ring, self._ring = self._ring, []
        if self._armed and self._handle is not None:
            self._armed = False
            try:
                self._call("AlazarAbortAsyncRead", self._handle)
            except DeviceFault as exc:
                log.error("%s; its DMA buffers are kept (the board may still write them)", exc)
                _UNRELEASED.append(ring)
        self._armed = False
        self._handle = None

    def __enter__(self) -> AlazarDigitizer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _check_sync(
    backend: AlazarBackend, clock: Clock, library: object | None, buffers: int
) -> list[str]:
    dig = AlazarDigitizer(backend, clock, library=library)
    try:
        dig.start()
        got = [dig.read(backend.timeout_s) for _ in range(buffers)]
    finally:
        dig.stop()
    records = got[-1].first_record + dig.records_per_buffer
    span_s = got[-1].t_host_s - got[0].t_host_s
    rate = ""
    if span_s > 0 and len(got) > 1:
        rate_hz = (got[-1].first_record - got[0].first_record) / span_s
        rate = f", trigger rate ≈{rate_hz / 1e3:.1f} kHz (host times)"
    levels = np.concatenate([g.data.ravel() for g in got])
    return [
        f"digitizer {dig.model} (system {backend.system_id}, board {backend.board_id}): "
        f"{dig.bits_per_sample}-bit, channel {backend.channel} ±{backend.input_range_mv} mV, "
        f"external k-clock and trigger; {len(got)} buffers of {dig.records_per_buffer} × "
        f"{dig.samples_per_record} samples ({records} records){rate}, "
        f"{dig.lost_records} lost; counts {int(levels.min())}–{int(levels.max())}"
    ]


async def check(
    backend: AlazarBackend,
    clock: Clock,
    *,
    library: object | None = None,
    buffers: int | None = None,
) -> list[str]:
    """Open the board alone, read a few buffers (more than the ring holds, so every buffer is
    posted twice) and describe them; `DeviceFault` (one line) when something is wrong."""
    n = backend.buffers + 2 if buffers is None else buffers
    return await asyncio.to_thread(_check_sync, backend, clock, library, n)


__all__ = ["AlazarDigitizer", "check", "load_library"]
