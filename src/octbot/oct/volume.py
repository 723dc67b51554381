"""Volumes from processed B-scans, and the en-face maximum-intensity projection (paper Fig. 6c).

Layout: `data[b, a, d]` uint8 — B-scan b (slow axis z), A-scan a (fast axis y), depth pixel d
(air-equivalent, from the zero delay). The MIP is `max over d`, shape (B-scans, A-scans): rows are
z, columns are y, as the raster is laid out in `oct.scan.raster`.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


def mip(volume: NDArray[np.uint8], depth_px: tuple[int, int] | None = None) -> NDArray[np.uint8]:
    """En-face maximum-intensity projection over depth (optionally over a depth range)."""
    if volume.ndim != 3:
        raise ValueError(f"a volume must be (B-scans, A-scans, depth), got shape {volume.shape}")
    v = volume if depth_px is None else volume[:, :, depth_px[0] : depth_px[1]]
    return v.max(axis=2)


@dataclass(frozen=True)
class Volume:
    volume_id: int
    data: NDArray[np.uint8]  # (B-scans, A-scans, depth)
    mip: NDArray[np.uint8]  # (B-scans, A-scans)
    t_start_s: float
    t_end_s: float
    offsets_mm: NDArray[np.float64]  # (B-scans, 2) galvo aiming offset during each B-scan
    received: NDArray[np.bool_]  # (B-scans,) False where the B-scan was dropped
    pixel_mm: float
    extent_mm: tuple[float, float]  # (width along y, height along z)
    # the B-scans acquired again (oct/spoil.py), in the order made (an index may repeat: a re-scan
    # spoiled too); their rows hold the last re-scan's data, `offsets_mm` its aiming
    reacquired: tuple[int, ...] = ()
    # why the volume was given up (the controller withdrew; re-scans past the limit): its rows
    # then hold what was acquired, spoiled ones included, and it is not `complete`
    abandoned: str | None = None

    @property
    def missing(self) -> int:
        return int((~self.received).sum())

    @property
    def complete(self) -> bool:
        return bool(self.received.all()) and self.abandoned is None


class VolumeAssembler:
    """Collects the B-scans of one volume (in any order, from several worker threads). Unless
    `sealed`, it is finished only once `seal()` says no more B-scans will come (the engine's
    re-scans) and every one is accounted for."""

    def __init__(self, volume_id: int, bscans: int, ascans: int, pixels: int, pixel_mm: float,
                 extent_mm: tuple[float, float], *, sealed: bool = True) -> None:
        self.volume_id = volume_id
        self.data = np.zeros((bscans, ascans, pixels), dtype=np.uint8)
        self.mip = np.zeros((bscans, ascans), dtype=np.uint8)
        self.offsets = np.zeros((bscans, 2))
        self.received = np.zeros(bscans, dtype=bool)
        self.accounted = np.zeros(bscans, dtype=bool)  # received or dropped
        self.t_start = np.inf
        self.t_end = -np.inf
        self.pixel_mm = pixel_mm
        self.extent_mm = extent_mm
        self.sealed = sealed
        self.reacquired: list[int] = []
        self.abandoned: str | None = None
        self._lock = threading.Lock()

    def _done(self) -> bool:
        return self.sealed and bool(self.accounted.all())

    def accounted_for(self, index: int | None = None) -> bool:
        """Whether B-scan `index` (None: every one) has been processed or dropped."""
        with self._lock:
            return bool(self.accounted.all() if index is None else self.accounted[index])

    def reopen(self, index: int) -> None:
        """B-scan `index` is acquired again: pending until the re-scan is processed or dropped
        (its rows are overwritten in place, so the caller waits for `accounted_for(index)`)."""
        with self._lock:
            self.accounted[index] = False
            self.reacquired.append(index)

    def seal(self, abandoned: str | None = None) -> bool:
        """No more B-scans will come; True if the volume is now finished."""
        with self._lock:
            self.sealed = True
            self.abandoned = abandoned
            return self._done()

    def abandon(self, reason: str, never_coming: Iterable[int]) -> bool:
        """The acquisition failed: the B-scans `never_coming` will not arrive (counted as dropped
        where never received), no more will come. True if the volume is now finished (the ones
        in flight still finish it as they are processed)."""
        with self._lock:
            for i in never_coming:
                self.accounted[i] = True
            self.sealed = True
            self.abandoned = reason
            return self._done()

    def slot(self, index: int) -> NDArray[np.uint8]:
        """The preallocated rows that B-scan `index` is processed into (no copy)."""
        return self.data[index]

    def add(self, index: int, t_s: float, offset_mm: tuple[float, float]) -> bool:
        """Mark B-scan `index` (already written into `slot(index)`) as received; True when all
        B-scans are accounted for."""
        row_mip = self.data[index].max(axis=1)
        with self._lock:
            self.mip[index] = row_mip
            self.offsets[index] = offset_mm
            self.received[index] = True
            self.accounted[index] = True
            self.t_start = min(self.t_start, t_s)
            self.t_end = max(self.t_end, t_s)
            return self._done()

    def drop(self, index: int) -> bool:
        with self._lock:
            self.accounted[index] = True
            self.received[index] = False  # a dropped re-scan: its rows hold a spoiled B-scan
            return self._done()

    def result(self) -> Volume:
        with self._lock:
            return Volume(
                self.volume_id, self.data, self.mip.copy(), float(self.t_start),
                float(self.t_end), self.offsets.copy(), self.received.copy(), self.pixel_mm,
                self.extent_mm, tuple(self.reacquired), self.abandoned,
            )
