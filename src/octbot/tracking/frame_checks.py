"""What a tracker task checks in every frame before it tracks it, whatever camera it came from.

A camera's failures that are not an exception (which ends the camera's task: a disconnect, a
timeout) show in its frames:
- frozen: the same frame again and again — the same sequence number (a driver re-delivering its
  last buffer) or the same pixels (a sensor or a USB bridge stuck on one image: real sensors have
  noise, so two exposures never agree to the bit). A repeated frame is "lost"; after
  `frozen_after_frames` in a row the camera is frozen, a fault while it lasts;
- late: the frame reached its tracker later than `max_age_s` after its exposure: what it shows of
  an eye is history. It is skipped (counted, not tracked), which also lets a tracker that fell
  behind catch up with the newest frame;
- malformed: not the shape or type the camera's intrinsics promise, not finite — "lost".
Dropped frames (never delivered) are the camera's own count (`Camera.dropped_frames`: its driver
sees the device's frame counter and its own buffers).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from octbot.hw.frames import Frame


@dataclass(frozen=True)
class Verdict:
    problem: str | None  # None: track it
    late: bool = False
    frozen: bool = False  # the camera has repeated itself `frozen_after_frames` times


def _digest(frame: Frame) -> bytes:
    # every 7th pixel of every 5th row is enough to tell two exposures apart (sensor noise) and
    # costs ~10 µs on an 848 × 480 frame
    h = hashlib.blake2b(np.ascontiguousarray(frame.pixels[::5, ::7]).tobytes(), digest_size=16)
    if frame.depth is not None:
        h.update(np.ascontiguousarray(frame.depth[::5, ::7]).tobytes())
    return h.digest()


class FrameChecks:
    """The checks of one camera's stream. Counters: `repeated`, `late`, `malformed` frames."""

    def __init__(self, shape: tuple[int, int], max_age_s: float, frozen_after_frames: int,
                 with_depth: bool = False) -> None:
        self.shape = shape
        self.max_age_s = max_age_s
        self.frozen_after_frames = frozen_after_frames
        self.with_depth = with_depth
        self.repeated = 0
        self.late = 0
        self.malformed = 0
        self._run = 0  # frames in a row that repeated the one before
        self._last_seq: int | None = None
        self._last_digest: bytes | None = None

    def check(self, frame: Frame) -> Verdict:
        problem = self._malformed(frame)
        if problem is not None:
            self.malformed += 1
            return Verdict(problem)
        digest = _digest(frame)
        same = frame.seq == self._last_seq or digest == self._last_digest
        self._last_seq, self._last_digest = frame.seq, digest
        if same:
            self.repeated += 1
            self._run += 1
            frozen = self._run + 1 >= self.frozen_after_frames
            return Verdict(f"the same frame {self._run + 1} times", frozen=frozen)
        self._run = 0
        if frame.age_s > self.max_age_s:
            self.late += 1
            return Verdict(f"late: {frame.age_s * 1e3:.0f} ms old", late=True)
        return Verdict(None)

    def _malformed(self, frame: Frame) -> str | None:
        px = frame.pixels
        if not isinstance(px, np.ndarray) or px.dtype != np.uint8 or px.shape != self.shape:
            got = getattr(px, "shape", None), getattr(px, "dtype", None)
            return f"malformed frame: pixels {got[0]} {got[1]}, want {self.shape} uint8"
        if self.with_depth:
            d = frame.depth
            if not isinstance(d, np.ndarray) or d.dtype != np.uint16 or d.shape != self.shape:
                return "malformed frame: no depth of the image's shape (uint16)"
        if not (np.isfinite(frame.t_s) and np.isfinite(frame.t_host_s)):
            return "malformed frame: no timestamp"
        return None
