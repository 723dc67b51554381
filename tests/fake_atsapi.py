"""A fake ATS-SDK at the C boundary: an object standing in for `ctypes.CDLL("libATSApi.so")`.

Each `Alazar*` attribute is a bare foreign function (restype int, no argtypes: what a CDLL hands
out before its user declares anything) pointing at a ctypes callback with AlazarApi.h's
prototype, which runs the simulated board. So a call from the driver goes through libffi as a
call into the real library would: the driver's argtypes/restype decide how its arguments are
marshalled, the callback unpacks them as the header says they arrive. A missing `restype =
c_void_p` truncates the board handle (the fake's lies above 2³²), a float passed without
argtypes is refused, a wrong width shows up as a wrong value; `undeclared()` lists the functions
called whose declarations differ from the header.

The board (`FakeAtsApi`'s state): NPT AutoDMA on a virtual clock (`clock`, which the driver reads
too). After `AlazarStartCapture` the swept source triggers at `ascan_rate_hz` (the first trigger
`first_trigger_s` later); each trigger is one record of `spectrum(first, count, samples)` codes,
written — like the DMA engine — through the posted buffer's pointer (ctypes.memmove), codes in
the upper bits of each 16-bit word as the ATS9360 packs its 12-bit samples. Records fill the
posted buffers in order; with none posted they wait in the on-board FIFO (`fifo_records`), and
beyond it the board overflows and stops (AlazarWaitAsyncBufferComplete then returns
ApiBufferOverflow once the buffers already full are taken). `AlazarWaitAsyncBufferComplete`
moves the virtual clock to the moment the oldest buffer is full (or by its timeout: no trigger,
`set_sweeping(False)`, or not started), the way `VirtualTimeLoop` jumps to its next timer; a test
drives the rest with `advance(dt_s)` (a host that does not read for a while).

No compiler is needed: the callbacks are ctypes' own thunks.
"""

from __future__ import annotations

import ctypes
import math
import threading
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from octbot.config import AlazarBackend

# AlazarError.h (enum RETURN_CODE), the codes this board returns
SUCCESS = 512
ERRORS = {
    512: "ApiSuccess",
    513: "ApiFailed",
    518: "ApiDmaInProgress",
    536: "ApiInvalidSize",
    556: "ApiNotInitialized",
    572: "ApiInvalidHandle",
    573: "ApiBufferNotReady",
    574: "ApiInvalidData",
    579: "ApiWaitTimeout",
    582: "ApiBufferOverflow",
    616: "ApiInvalidInputRange",
}
CODE = {name: code for code, name in ERRORS.items()}

# AlazarApi.h's prototypes of the functions the board implements (HANDLE = void *, U32 =
# uint32, U8 = uint8, RETURN_CODE and enums = int, transferOffset = long)
_H, _U32, _U8, _D = ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint8, ctypes.c_double
HEADER: dict[str, tuple[Any, tuple[Any, ...]]] = {
    "AlazarGetBoardBySystemID": (_H, (_U32, _U32)),
    "AlazarGetBoardKind": (ctypes.c_int, (_H,)),
    "AlazarGetChannelInfo": (ctypes.c_int, (_H, ctypes.POINTER(_U32), ctypes.POINTER(_U8))),
    "AlazarSetCaptureClock": (ctypes.c_int, (_H, _U32, _U32, _U32, _U32)),
    "AlazarInputControlEx": (ctypes.c_int, (_H, _U32, _U32, _U32, _U32)),
    "AlazarSetTriggerOperation": (
        ctypes.c_int,
        (_H, _U32, _U32, _U32, _U32, _U32, _U32, _U32, _U32, _U32),
    ),
    "AlazarSetExternalTrigger": (ctypes.c_int, (_H, _U32, _U32)),
    "AlazarSetTriggerDelay": (ctypes.c_int, (_H, _U32)),
    "AlazarSetTriggerTimeOut": (ctypes.c_int, (_H, _U32)),
    "AlazarOCTIgnoreBadClock": (
        ctypes.c_int,
        (_H, _U32, _D, _D, ctypes.POINTER(_D), ctypes.POINTER(_D)),
    ),
    "AlazarSetRecordSize": (ctypes.c_int, (_H, _U32, _U32)),
    "AlazarBeforeAsyncRead": (ctypes.c_int, (_H, _U32, ctypes.c_long, _U32, _U32, _U32, _U32)),
    "AlazarPostAsyncBuffer": (ctypes.c_int, (_H, ctypes.c_void_p, _U32)),
    "AlazarStartCapture": (ctypes.c_int, (_H,)),
    "AlazarWaitAsyncBufferComplete": (ctypes.c_int, (_H, ctypes.c_void_p, _U32)),
    "AlazarAbortAsyncRead": (ctypes.c_int, (_H,)),
    "AlazarErrorToText": (ctypes.c_char_p, (ctypes.c_int,)),
}
ATS9360 = 25  # AlazarApi.h, enum BoardTypes
ADMA_NPT = 0x200  # AlazarApi.h
HANDLE = 0x7F3A_5C00_1000  # above 2³²: a handle taken back as a C int comes out wrong


def backend(**changes: Any) -> AlazarBackend:
    """A small `[rig.digitizer]` for the fake board: 4 buffers of 64 records × 256 samples."""
    fields: dict[str, Any] = {
        "kind": "alazar",
        "library": "libATSApi.so",
        "system_id": 1,
        "board_id": 1,
        "channel": "A",
        "input_range_mv": 400,
        "samples_per_record": 256,
        "records_per_buffer": 64,
        "buffers": 4,
        "trigger_range": "TTL",
        "trigger_slope": "positive",
        "trigger_level_code": 150,
        "trigger_delay_samples": 16,
        "ascan_rate_hz": 100e3,
        "ignore_bad_clock_good_s": 0.0,
        "ignore_bad_clock_bad_s": 0.0,
        "timeout_s": 0.5,
    }
    return AlazarBackend(**{**fields, **changes})


class VirtualClock:
    """The time both the fake board and the driver read (`octbot.clock.Clock`)."""

    thread_safe = True

    def __init__(self, t0_s: float = 100.0) -> None:
        self.t_s = t0_s

    @property
    def virtual(self) -> bool:
        return True

    def now(self) -> float:
        return self.t_s

    async def sleep_until(self, deadline_s: float, precise: bool = False) -> None:
        self.t_s = max(self.t_s, deadline_s)


def ramp(first: int, count: int, samples: int) -> NDArray[np.uint16]:
    """Default record contents: 12-bit codes that name their record and sample."""
    r = np.arange(first, first + count, dtype=np.int64)[:, None]
    s = np.arange(samples, dtype=np.int64)[None, :]
    return ((r * 7 + s * 3) % 4096).astype(np.uint16)


@dataclass
class _Buf:
    addr: int
    nbytes: int


@dataclass
class _Acq:
    samples: int
    records_per_buffer: int
    flags: int
    started: bool = False
    written: int = 0  # records DMA'd into host buffers
    arrived: int = 0  # records the board took (into buffers or its FIFO)
    seg: tuple[int, float] | None = None  # record r0 arrives at t0, then one per sweep period
    overflowed: bool = False

    def __post_init__(self) -> None:
        self.pending: deque[_Buf] = deque()  # posted, not yet full, in order
        self.done: deque[_Buf] = deque()  # full, not yet waited for


class FakeAtsApi:
    """The CDLL stand-in and the board behind it (module docstring)."""

    def __init__(
        self,
        *,
        system_id: int = 1,
        board_id: int = 1,
        kind: int = ATS9360,
        bits: int = 12,
        ascan_rate_hz: float = 100e3,
        kclock_hz: float = 800e6,
        first_trigger_s: float = 3.3e-6,
        fifo_records: int = 256,
        spectrum: Callable[[int, int, int], NDArray[np.uint16]] = ramp,
    ) -> None:
        self.clock = VirtualClock()
        self.system_id, self.board_id, self.kind, self.bits = system_id, board_id, kind, bits
        self.ascan_rate_hz = ascan_rate_hz
        self.kclock_hz = kclock_hz
        self.first_trigger_s = first_trigger_s
        self.fifo_records = fifo_records
        self.spectrum = spectrum
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.errors: list[str] = []  # exceptions inside the fake (a test fails on any)
        self.fail: dict[str, int] = {}  # function name → return code to give instead
        self.posted_addresses: list[int] = []
        self.records_delivered = 0  # records in buffers waited for, since the start
        self.sweeping = True  # the swept source's trigger and k-clock reach the board
        self.t_start_s: float | None = None
        self._record_size: tuple[int, int] | None = None
        self._acq: _Acq | None = None
        self._lock = threading.RLock()
        self._texts = {
            code: ctypes.create_string_buffer(name.encode()) for code, name in ERRORS.items()
        }
        self._thunks: list[Any] = []  # the callbacks must outlive their function pointers
        for name, (restype, argtypes) in HEADER.items():
            # a callback cannot hand out a char * it owns: it returns the address of a string
            # the board keeps (the header's `const char *`)
            cb_restype = ctypes.c_void_p if restype is ctypes.c_char_p else restype
            thunk = ctypes.CFUNCTYPE(cb_restype, *argtypes)(self._entry(name))
            self._thunks.append(thunk)
            address = ctypes.cast(thunk, ctypes.c_void_p).value
            setattr(self, name, ctypes.CFUNCTYPE(ctypes.c_int)(address))

    # -------------------------------------------------------------------------- the boundary
    def _entry(self, name: str) -> Callable[..., Any]:
        impl = getattr(self, "_" + name)

        def call(*args: Any) -> Any:
            shown = tuple(
                a if isinstance(a, int | float | type(None)) else "<pointer>" for a in args
            )
            self.calls.append((name, shown))
            try:
                with self._lock:
                    if name in self.fail:
                        code = self.fail[name]
                        return None if name == "AlazarGetBoardBySystemID" else code
                    return impl(*args)
            except Exception:  # a ctypes callback must not raise: it would return garbage
                self.errors.append(f"{name}: {traceback.format_exc()}")
                return None if name in ("AlazarGetBoardBySystemID", "AlazarErrorToText") else 513

        return call

    def called(self, name: str) -> list[tuple[Any, ...]]:
        """The arguments of each call of `name`, in order."""
        return [args for n, args in self.calls if n == name]

    def undeclared(self) -> list[str]:
        """Functions called whose argtypes/restype, as the caller declared them, are not the
        header's."""
        out = []
        for name in dict.fromkeys(n for n, _ in self.calls):
            fn = getattr(self, name)
            restype, argtypes = HEADER[name]
            if fn.restype is not restype or tuple(fn.argtypes or ()) != argtypes:
                out.append(name)
        return out

    # ------------------------------------------------------------------------ the test's side
    def advance(self, dt_s: float) -> None:
        """Let `dt_s` of virtual time pass (the host busy elsewhere)."""
        with self._lock:
            self.clock.t_s += dt_s
            self._run_until(self.clock.t_s)

    def set_sweeping(self, on: bool) -> None:
        """The swept source's trigger and k-clock reach the board, or stop (`on` False)."""
        with self._lock:
            acq = self._acq
            if acq is not None:
                self._run_until(self.clock.t_s)
                acq.seg = None
            self.sweeping = on
            if on and acq is not None and acq.started and not acq.overflowed:
                acq.seg = (acq.arrived, self._next_trigger_at(self.clock.t_s))

    def trigger_time(self, k: int) -> float:
        """When the k-th sweep since the start triggered (the truth the driver estimates)."""
        assert self.t_start_s is not None
        return self.t_start_s + self.first_trigger_s + k / self.ascan_rate_hz

    def triggers_by(self, t_s: float) -> int:
        """Sweeps that triggered since the start, up to `t_s`."""
        assert self.t_start_s is not None
        t0 = self.t_start_s + self.first_trigger_s
        return 0 if t_s < t0 else math.floor((t_s - t0) * self.ascan_rate_hz + 1e-9) + 1

    @property
    def buffers_posted(self) -> int:
        with self._lock:
            return 0 if self._acq is None else len(self._acq.pending) + len(self._acq.done)

    @property
    def acquiring(self) -> bool:
        return self._acq is not None

    # ------------------------------------------------------------------------- the simulation
    def _next_trigger_at(self, t_s: float) -> float:
        assert self.t_start_s is not None
        t0 = self.t_start_s + self.first_trigger_s
        k = max(0, math.ceil((t_s - t0) * self.ascan_rate_hz - 1e-9))
        return t0 + k / self.ascan_rate_hz

    def _arrival(self, acq: _Acq, r: int) -> float:
        assert acq.seg is not None
        r0, t0 = acq.seg
        return t0 + (r - r0) / self.ascan_rate_hz

    def _run_until(self, t_s: float) -> None:
        acq = self._acq
        if acq is None:
            return
        if acq.seg is not None:
            r0, t0 = acq.seg
            arrived = (
                r0 if t_s < t0 else r0 + math.floor((t_s - t0) * self.ascan_rate_hz + 1e-9) + 1
            )
            # the first record with no room: all posted buffers full and the FIFO too
            room = acq.written + len(acq.pending) * acq.records_per_buffer + self.fifo_records
            if arrived > room:
                arrived, acq.overflowed, acq.seg = room, True, None
            acq.arrived = max(acq.arrived, arrived)
        self._fill(acq)

    def _fill(self, acq: _Acq) -> None:
        rpb, n = acq.records_per_buffer, acq.samples
        while acq.pending and acq.arrived - acq.written >= rpb:
            buf = acq.pending.popleft()
            codes = np.ascontiguousarray(self.spectrum(acq.written, rpb, n), dtype=np.uint16)
            if codes.shape != (rpb, n):
                raise ValueError(f"spectrum gave {codes.shape}, not {(rpb, n)}")
            words = (codes << (16 - self.bits)).astype(np.uint16)
            ctypes.memmove(buf.addr, words.ctypes.data, buf.nbytes)
            acq.done.append(buf)
            acq.written += rpb

    def _ok(self, h: int | None) -> bool:
        return h == HANDLE

    # ------------------------------------------------------------------ the functions (C side)
    def _AlazarGetBoardBySystemID(self, system_id: int, board_id: int) -> int | None:
        return HANDLE if (system_id, board_id) == (self.system_id, self.board_id) else None

    def _AlazarGetBoardKind(self, h: int | None) -> int:
        return self.kind if self._ok(h) else 0

    def _AlazarGetChannelInfo(self, h: int | None, memory: Any, bits: Any) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        memory[0] = 0  # the ATS9360 streams through its FIFO (no on-board memory option here)
        bits[0] = self.bits
        return SUCCESS

    def _configure(self, h: int | None) -> int:
        return SUCCESS if self._ok(h) else CODE["ApiInvalidHandle"]

    def _AlazarSetCaptureClock(
        self, h: int | None, source: int, rate: int, edge: int, decimation: int
    ) -> int:
        return self._configure(h)

    def _AlazarInputControlEx(
        self, h: int | None, channel: int, coupling: int, range_id: int, impedance: int
    ) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        if self.kind == ATS9360 and (range_id != 0x7 or impedance != 0x2):
            return CODE["ApiInvalidInputRange"]  # the ATS9360: ±400 mV, 50 Ω only
        return SUCCESS

    def _AlazarSetTriggerOperation(self, h: int | None, *args: int) -> int:
        return self._configure(h)

    def _AlazarSetExternalTrigger(self, h: int | None, coupling: int, range_id: int) -> int:
        return self._configure(h)

    def _AlazarSetTriggerDelay(self, h: int | None, delay: int) -> int:
        return self._configure(h)

    def _AlazarSetTriggerTimeOut(self, h: int | None, ticks: int) -> int:
        return self._configure(h)

    def _AlazarOCTIgnoreBadClock(
        self, h: int | None, enable: int, good_s: float, bad_s: float, cycle: Any, width: Any
    ) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        cycle[0] = 1.0 / self.ascan_rate_hz
        width[0] = 0.1 / self.ascan_rate_hz
        return SUCCESS

    def _AlazarSetRecordSize(self, h: int | None, pre: int, post: int) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        self._record_size = (pre, post)
        return SUCCESS

    def _AlazarBeforeAsyncRead(
        self, h: int | None, channel: int, offset: int, samples: int, rpb: int, rpa: int, flags: int
    ) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        if self._acq is not None:
            return CODE["ApiDmaInProgress"]
        if not flags & ADMA_NPT or self._record_size != (0, samples) or samples % 128:
            return CODE["ApiInvalidData"]
        self._acq = _Acq(samples, rpb, flags)
        return SUCCESS

    def _AlazarPostAsyncBuffer(self, h: int | None, addr: int | None, nbytes: int) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        acq = self._acq
        if acq is None:
            return CODE["ApiNotInitialized"]
        if addr is None or nbytes != acq.samples * acq.records_per_buffer * 2:
            return CODE["ApiInvalidSize"]
        self._run_until(self.clock.t_s)
        acq.pending.append(_Buf(addr, nbytes))
        self.posted_addresses.append(addr)
        self._fill(acq)
        return SUCCESS

    def _AlazarStartCapture(self, h: int | None) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        acq = self._acq
        if acq is None:
            return CODE["ApiNotInitialized"]
        acq.started = True
        self.t_start_s = self.clock.t_s
        self.records_delivered = 0
        if self.sweeping:
            acq.seg = (0, self.t_start_s + self.first_trigger_s)
        return SUCCESS

    def _AlazarWaitAsyncBufferComplete(
        self, h: int | None, addr: int | None, timeout_ms: int
    ) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        acq = self._acq
        if acq is None:
            return CODE["ApiBufferNotReady"]
        now = self.clock.t_s
        self._run_until(now)
        order = [*acq.done, *acq.pending]
        if all(b.addr != addr for b in order):
            return CODE["ApiBufferNotReady"]
        if order[0].addr != addr:
            return CODE["ApiDmaInProgress"]
        if not acq.done:
            if acq.overflowed:
                return CODE["ApiBufferOverflow"]
            deadline = now + timeout_ms / 1000
            t_full = None
            if acq.seg is not None:
                last = acq.written + acq.records_per_buffer - 1
                t_full = max(now, self._arrival(acq, last) + self.samples_s(acq))
            if t_full is None or t_full > deadline:
                self.clock.t_s = deadline
                self._run_until(deadline)
                return CODE["ApiWaitTimeout"]
            self.clock.t_s = t_full
            self._run_until(t_full)
        acq.done.popleft()
        self.records_delivered += acq.records_per_buffer
        return SUCCESS

    def samples_s(self, acq: _Acq) -> float:
        """How long a record's samples take on the k-clock (its DMA follows)."""
        return acq.samples / self.kclock_hz

    def _AlazarAbortAsyncRead(self, h: int | None) -> int:
        if not self._ok(h):
            return CODE["ApiInvalidHandle"]
        self._acq = None
        return SUCCESS

    def _AlazarErrorToText(self, code: int) -> int | None:
        text = self._texts.get(code)
        return None if text is None else ctypes.addressof(text)
