"""What cameras and digitizers deliver, and the protocols they implement.

Every camera, a real one (RealSense D415 over librealsense, a FLIR pupil camera over GenICam) or a
rendered one (`sim/`), is a producer of `Frame`s; every tracker (`tracking/`) is a consumer of them
and never knows which it has. The same holds for the OCT digitizer and its `SpectraBuffer`s.

Time. A frame carries three times:
- `t_hw_s`: the camera's own timestamp of the frame, on the camera's clock (the D415's hardware
  timestamp, a GenICam buffer's timestamp), in seconds;
- `t_host_s`: when the host had the frame, on the daemon's clock;
- `t_s`: mid-exposure on the daemon's clock, the hardware timestamp mapped onto it (`ClockMap`):
  what the estimates made from the frame are stamped with, so that a late delivery does not make
  a frame look younger than it is.

Drivers block in vendor libraries; their `read()` awaits the next frame without blocking the event
loop (a worker thread or the library's own callback thread) and raises `DeviceFault` when the
camera is gone. A frame that is bad (frozen, late, malformed) is still returned: the consumer
decides what it means (`tracking/frame_checks.py`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from octbot.camera import Intrinsics


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera frame. `pixels`: (rows, cols) uint8 — the D415's left IR image, a pupil camera's
    mono image. `depth`: raw depth units (uint16, 0 = no depth) in `pixels`' geometry (the D415
    computes depth from its left IR imager's viewpoint), or None for a camera without depth."""

    camera: str  # the camera's name (the device it came from)
    seq: int  # the camera's frame counter: a gap is frames the host never got
    t_s: float  # mid-exposure, daemon clock (s)
    t_hw_s: float  # the camera's own timestamp, camera clock (s)
    t_host_s: float  # when the host had it, daemon clock (s)
    pixels: NDArray[np.uint8]
    intrinsics: Intrinsics
    depth: NDArray[np.uint16] | None = None
    depth_unit_mm: float = 1.0  # mm per depth unit (the D415's default depth scale: 1 mm)

    @property
    def age_s(self) -> float:
        """How old the frame was when the host had it (exposure's middle to delivery)."""
        return self.t_host_s - self.t_s


@runtime_checkable
class Camera(Protocol):
    """A source of frames. `intrinsics` is known before `connect()` (from the config; a driver
    checks the device's own against it on connect and refuses a mismatch). `dropped_frames` counts
    frames the camera produced that never reached `read()` (sequence gaps, overwritten buffers)."""

    name: str
    intrinsics: Intrinsics
    dropped_frames: int

    async def connect(self) -> None: ...

    async def close(self) -> None: ...

    async def read(self) -> Frame:
        """The next frame (waits for it); `DeviceFault` when the camera is gone or stops
        delivering for longer than its timeout."""
        ...


@dataclass(frozen=True, eq=False)
class SpectraBuffer:
    """One DMA buffer of raw spectra: `data` is (records, samples) uint16, one record per A-scan
    (one trigger of the swept source), sampled on the k-clock."""

    seq: int  # the buffer's index since the acquisition started
    first_record: int  # index of its first record since the acquisition started
    t_s: float  # the first record's trigger time, daemon clock (s)
    t_host_s: float  # when the host had it, daemon clock (s)
    data: NDArray[np.uint16]


@runtime_checkable
class Digitizer(Protocol):
    """A source of spectra, in the camera's style. It runs in the OCT engine's thread (blocking
    calls, no event loop). `lost_records` counts records the card acquired that were overwritten
    before the host took them (a DMA overflow); the driver raises `DeviceFault` with that count."""

    name: str
    samples_per_record: int
    records_per_buffer: int
    lost_records: int

    def start(self) -> None:
        """Arm the acquisition: post the ring of buffers, wait for triggers."""
        ...

    def read(self, timeout_s: float) -> SpectraBuffer:
        """The next full buffer; `DeviceFault` on an overflow or a timeout."""
        ...

    def stop(self) -> None: ...


class ClockMap:
    """Maps a device's timestamps onto the daemon's clock.

    A frame reaches the host some time after its timestamp: a fixed part (readout, transfer) and a
    variable one (USB scheduling, the host's wake-up). The offset host − device is estimated as the
    smallest `t_host − t_hw` over the last `window` frames — the least-delayed delivery, which
    carries the fixed part alone — less `min_delay_s`, the fixed part known from the device's mode
    (the frame's readout and transfer after mid-exposure). A later frame then maps to when it was
    exposed, not to when it arrived. Device clocks drift by ppm: a window of seconds follows that.
    A device reset (its clock going backwards) restarts the estimate."""

    def __init__(self, min_delay_s: float, window: int = 256) -> None:
        if min_delay_s < 0 or window < 1:
            raise ValueError("min_delay_s ≥ 0 and window ≥ 1")
        self.min_delay_s = min_delay_s
        self._offsets: deque[float] = deque(maxlen=window)
        self._last_hw_s: float | None = None

    def to_host(self, t_hw_s: float, t_host_s: float) -> float:
        """Mid-exposure on the daemon's clock for a frame stamped `t_hw_s` that arrived at
        `t_host_s`."""
        if self._last_hw_s is not None and t_hw_s < self._last_hw_s:
            self._offsets.clear()
        self._last_hw_s = t_hw_s
        self._offsets.append(t_host_s - t_hw_s)
        return t_hw_s + min(self._offsets) - self.min_delay_s


class SequenceCounter:
    """Dropped frames from a device's frame counter: every gap in the sequence is frames lost
    between the sensor and the host. A counter going backwards (a restarted stream) is no loss."""

    def __init__(self) -> None:
        self.dropped = 0
        self._last: int | None = None

    def update(self, seq: int) -> int:
        """Count `seq`; return how many frames were lost just before it."""
        lost = 0
        if self._last is not None and seq > self._last + 1:
            lost = seq - self._last - 1
            self.dropped += lost
        self._last = seq
        return lost
