"""Raw B-scans from a real digitizer: `octbot.oct.engine.RawSource` over
`octbot.hw.frames.Digitizer` (the AlazarTech card, `hw/alazar.py`). It runs in the engine's
acquisition thread, as the digitizer's blocking calls want.

Records and B-scans. The swept source triggers every A-scan period, through the flyback too, so a
B-scan period is P = ascans + flyback_ascans records of the pattern (640 on the rig: SPEC §1).
Each read takes the next P records of the stream: the first `ascans` are the B-scan's active
A-scans, the flyback records are dropped. Records are gathered across DMA buffers, so a buffer
need not hold a whole B-scan; one B-scan period a buffer (`records_per_buffer` = 640) is the
cheapest (one buffer a read). Record 0, the first trigger after the digitizer starts, is taken
to be the first A-scan of a B-scan: the galvo waveform has to start on that same trigger (not
wired yet: `hw/daqmx.py` shares no trigger with the digitizer), else the B-scans are cut at the
wrong place, and which pattern B-scan ran is the engine's belief (`index`), not a measurement.

Which B-scan. `read(pattern, index, t_s)` returns the first B-scan of the stream whose first
A-scan is no earlier than `t_s` − half a B-scan period; older ones are read and dropped
(`skipped_bscans`). The engine's live mode asks for fewer B-scans than the card delivers (at most
`live_max_rate_hz`): this keeps them fresh instead of letting the DMA ring overflow. A volume
asks for consecutive B-scans a period apart, so none is skipped unless the engine fell behind.

Time: a B-scan's `t_s` is its first record's (the buffer's `t_s`, the first record's trigger
estimated by the driver, plus one A-scan period a record). Samples: the first
`samples_per_ascan` of each record (the ATS9360 records a multiple of 128 samples; the rig's
2752 is not one). A `DeviceFault` from the digitizer (overflow, no trigger) propagates — the
engine counts it and reads again — and the digitizer is stopped; the next read starts it again,
a new stream from record 0.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from octbot.config import Config
from octbot.hw.frames import Digitizer, SpectraBuffer
from octbot.hw.protocols import DeviceFault
from octbot.oct.scan import RawBscan, ScanPattern


class DigitizerSource:
    """`RawSource` over a `Digitizer` (module docstring). `close()` stops the digitizer."""

    def __init__(
        self, digitizer: Digitizer, timeout_s: float, *, samples_per_ascan: int | None = None
    ) -> None:
        n = digitizer.samples_per_record if samples_per_ascan is None else samples_per_ascan
        if not 0 < n <= digitizer.samples_per_record:
            raise ValueError(
                f"samples_per_ascan = {n}: the digitizer records "
                f"{digitizer.samples_per_record} samples"
            )
        if timeout_s <= 0:
            raise ValueError("timeout_s must be positive")
        self.digitizer = digitizer
        self.timeout_s = timeout_s
        self.samples_per_ascan = n
        self.skipped_bscans = 0
        self.bscans = 0
        self._started = False
        self._chunks: deque[SpectraBuffer] = deque()  # buffers with records not yet taken
        self._next = 0  # index of the next record to take (since the digitizer started)

    # ------------------------------------------------------------------------------- stream
    def _buffer_of(self, record: int) -> SpectraBuffer:
        """The buffer holding `record`, reading buffers (blocking) until it is in."""
        while True:
            for buf in self._chunks:
                if buf.first_record <= record < buf.first_record + buf.data.shape[0]:
                    return buf
            self._chunks.append(self._read())

    def _ensure_started(self) -> None:
        if not self._started:
            self._chunks.clear()
            self._next = 0
            try:
                self.digitizer.start()
            except DeviceFault:
                self.close()
                raise
            self._started = True

    def _read(self) -> SpectraBuffer:
        try:
            buf = self.digitizer.read(self.timeout_s)
        except DeviceFault:
            self.close()
            raise
        end = (
            self._chunks[-1].first_record + self._chunks[-1].data.shape[0]
            if self._chunks
            else self._next
        )
        if buf.first_record != end:  # a digitizer that lost records without saying so
            self.close()
            raise DeviceFault(
                f"{self.digitizer.name}: buffer {buf.seq} starts at record "
                f"{buf.first_record}, not {end}"
            )
        return buf

    def _take(self, count: int, out: NDArray[np.uint16] | None) -> None:
        """Consume `count` records from the stream, copying them into `out` if given."""
        done = 0
        while done < count:
            buf = self._buffer_of(self._next)
            i = self._next - buf.first_record
            k = min(count - done, buf.data.shape[0] - i)
            if out is not None:
                out[done : done + k] = buf.data[i : i + k, : self.samples_per_ascan]
            done += k
            self._next += k
            while self._chunks and self._next >= (
                self._chunks[0].first_record + self._chunks[0].data.shape[0]
            ):
                self._chunks.popleft()

    def _time_of(self, record: int, period_s: float) -> float:
        buf = self._buffer_of(record)
        return buf.t_s + (record - buf.first_record) * period_s

    # ------------------------------------------------------------------------------ RawSource
    def read(
        self, pattern: ScanPattern, index: int, t_s: float, *, volume_id: int | None = None
    ) -> RawBscan:
        period = pattern.ascan_period_s
        per_bscan = pattern.ascans + pattern.flyback_ascans
        self._ensure_started()
        while True:
            t_first = self._time_of(self._next, period)
            if t_first >= t_s - per_bscan * period / 2:
                break
            self._take(per_bscan, None)  # an old B-scan: the engine wants a newer one
            self.skipped_bscans += 1
        first = self._next
        data = np.empty((pattern.ascans, self.samples_per_ascan), dtype=np.uint16)
        self._take(pattern.ascans, data)
        self._take(pattern.flyback_ascans, None)
        self.bscans += 1
        return RawBscan(
            data,
            t_first,
            pattern.name,
            index,
            (0.0, 0.0),
            volume_id,
            pattern.bscans if volume_id is not None else 0,
            {"first_record": first, "lost_records": self.digitizer.lost_records},
        )

    def close(self) -> None:
        """Stop the digitizer (idempotent); a later read starts it again."""
        self._started = False
        self._chunks.clear()
        self.digitizer.stop()


__all__ = ["DigitizerSource"]


def alazar_process_digitizer(cfg: Config) -> tuple[DigitizerSource, None]:
    """The AlazarTech card for the OCT engine's own process (`oct.process.OctProcess`; a module-
    level function, so the spawned child finds it by name). No geometry feed: the spectra are the
    card's (None where the simulated digitizer takes beam-geometry samples)."""
    from octbot.clock import PreciseClock
    from octbot.config import AlazarBackend
    from octbot.hw.alazar import AlazarDigitizer

    backend = cfg.rig.digitizer
    if not isinstance(backend, AlazarBackend):
        raise TypeError(f"[rig.digitizer] is {backend.kind!r}, not 'alazar'")
    # the engine reads time.monotonic (its default `now`), as PreciseClock does on any thread
    card = AlazarDigitizer(backend, PreciseClock())
    return DigitizerSource(card, backend.timeout_s,
                           samples_per_ascan=cfg.oct.samples_per_ascan), None
