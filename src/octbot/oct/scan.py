"""Scan patterns, their galvo waveforms, and the raw B-scans acquired along them.

Frames: lateral positions are (y, z) in mm at the focal plane, relative to the scan centre (the
scanner's optical axis), in the robot frame's directions (SPEC §1: y horizontal, z up). The fast
axis of the raster is y; B-scan k of the raster lies at z_k. The galvo aiming offset from the
controller (SPEC §2, pupil+aiming) is added to a whole B-scan: it is sampled once per B-scan, at
its start, the way the paper's summing circuit adds the NI-9263 output to the engine's waveform
(§III-A).

Timing (SPEC §1): one A-scan per 10 µs (100 kHz); a B-scan is 512 active A-scans plus 128 periods of
flyback = 6.4 ms. The waveform has one sample per A-scan period (the DAC runs on the A-scan clock).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import OctConfig


@dataclass(frozen=True)
class ScanPattern:
    """A repeating sequence of B-scans. `positions_mm[b, a]` is the lateral (y, z) position of
    A-scan a of B-scan b during its active part; flyback moves smoothly to the next B-scan's start.
    `repeat`: the pattern is cycled (live cross) rather than acquired once (volume)."""

    name: str
    positions_mm: NDArray[np.float64]  # (bscans, ascans, 2)
    ascan_period_s: float
    flyback_ascans: int
    repeat: bool
    extent_mm: tuple[float, float] = (0.0, 0.0)  # (width along y, height along z)
    galvo_range_mm: float = 15.0

    def __post_init__(self) -> None:
        p = self.positions_mm
        if p.ndim != 3 or p.shape[2] != 2 or p.shape[0] < 1 or p.shape[1] < 2:
            raise ValueError(f"scan positions must have shape (bscans, ascans, 2), got {p.shape}")
        reach = float(np.max(np.abs(p)))
        if reach > self.galvo_range_mm:
            raise ValueError(
                f"scan '{self.name}' reaches {reach:.2f} mm from the axis, outside the galvo range "
                f"of ±{self.galvo_range_mm:g} mm"
            )

    @property
    def bscans(self) -> int:
        return self.positions_mm.shape[0]

    @property
    def ascans(self) -> int:
        return self.positions_mm.shape[1]

    @property
    def bscan_period_s(self) -> float:
        return (self.ascans + self.flyback_ascans) * self.ascan_period_s

    @property
    def active_s(self) -> float:
        """From the first to the last A-scan of a B-scan."""
        return (self.ascans - 1) * self.ascan_period_s

    def ascan_times_s(self) -> NDArray[np.float64]:
        """A-scan times relative to the B-scan's first A-scan."""
        return np.arange(self.ascans) * self.ascan_period_s

    def index_of(self, k: int) -> int:
        """The pattern B-scan of the k-th acquired B-scan (cycling if `repeat`)."""
        if self.repeat:
            return k % self.bscans
        if not 0 <= k < self.bscans:
            raise IndexError(f"B-scan {k} outside the {self.bscans} of '{self.name}'")
        return k

    def fits(self, offset_mm: tuple[float, float]) -> bool:
        """Whether the pattern plus this aiming offset stays inside the galvo range."""
        off = np.asarray(offset_mm, dtype=float)
        return bool(np.max(np.abs(self.positions_mm + off)) <= self.galvo_range_mm)

    # --------------------------------------------------------------------------- waveforms
    def trajectory_mm(self, index: int) -> NDArray[np.float64]:
        """Lateral position (y, z) at every A-scan period of B-scan `index`: the active A-scans,
        then a flyback to the next B-scan's first position that starts and ends at rest
        (a raised-cosine blend, so the galvos see no step)."""
        active = self.positions_mm[index]
        nxt = self.positions_mm[(index + 1) % self.bscans][0]
        n = self.flyback_ascans
        if n == 0:
            return active.copy()
        s = (1 - np.cos(np.pi * np.arange(1, n + 1) / (n + 1))) / 2  # 0 → 1, exclusive ends
        fly = active[-1] + s[:, None] * (nxt - active[-1])
        return np.vstack([active, fly])

    def waveform_v(
        self,
        index: int,
        offset_mm: tuple[float, float] = (0.0, 0.0),
        *,
        v_per_mm: float,
        limit_v: float = 10.0,
    ) -> NDArray[np.float64]:
        """Galvo drive voltages (A-scan periods, 2: y, z channels) for B-scan `index` with the
        aiming offset added, clamped to ±limit_v (the NI-9263's range)."""
        mm = self.trajectory_mm(index) + np.asarray(offset_mm, dtype=float)
        return np.clip(mm * v_per_mm, -limit_v, limit_v)

    def volume_waveform_v(
        self, offsets_mm: NDArray | None = None, *, v_per_mm: float, limit_v: float = 10.0
    ) -> NDArray[np.float64]:
        """The whole pattern's waveform, one aiming offset per B-scan ((bscans, 2) or None)."""
        offs = np.zeros((self.bscans, 2)) if offsets_mm is None else np.asarray(offsets_mm)
        if offs.shape != (self.bscans, 2):
            raise ValueError(f"offsets must have shape ({self.bscans}, 2), got {offs.shape}")
        return np.vstack(
            [self.waveform_v(b, offs[b], v_per_mm=v_per_mm, limit_v=limit_v)
             for b in range(self.bscans)]
        )


def raster(
    cfg: OctConfig,
    *,
    width_mm: float | None = None,
    height_mm: float | None = None,
    ascans: int | None = None,
    bscans: int | None = None,
) -> ScanPattern:
    """The volume raster (SPEC §1: 512 × 512 A-scans over 12 × 12 mm), fast axis y, slow axis z,
    centred on the axis. A-scans are spaced width/ascans apart, centred in their cells."""
    w = cfg.scan_width_mm if width_mm is None else width_mm
    h = cfg.scan_height_mm if height_mm is None else height_mm
    na = cfg.ascans_per_bscan if ascans is None else ascans
    nb = cfg.bscans_per_volume if bscans is None else bscans
    if w <= 0 or h < 0 or na < 2 or nb < 1:
        raise ValueError(f"raster needs a positive size and ≥2 A-scans, got {w}×{h} mm, {na}×{nb}")
    y = (np.arange(na) + 0.5) / na * w - w / 2
    z = (np.arange(nb) + 0.5) / nb * h - h / 2
    pos = np.empty((nb, na, 2))
    pos[:, :, 0] = y[None, :]
    pos[:, :, 1] = z[:, None]
    return ScanPattern("raster", pos, cfg.ascan_period_s, cfg.flyback_ascans, repeat=False,
                       extent_mm=(w, h), galvo_range_mm=cfg.galvo_range_mm)


def cross(
    cfg: OctConfig, *, length_mm: float | None = None, ascans: int | None = None
) -> ScanPattern:
    """The live aiming pattern: a horizontal B-scan (along y through the axis) then a vertical one
    (along z), repeated."""
    length = cfg.cross_length_mm if length_mm is None else length_mm
    na = cfg.ascans_per_bscan if ascans is None else ascans
    if length <= 0 or na < 2:
        raise ValueError(f"cross needs a positive length and ≥2 A-scans, got {length} mm, {na}")
    s = (np.arange(na) + 0.5) / na * length - length / 2
    pos = np.zeros((2, na, 2))
    pos[0, :, 0] = s
    pos[1, :, 1] = s
    return ScanPattern("cross", pos, cfg.ascan_period_s, cfg.flyback_ascans, repeat=True,
                       extent_mm=(length, length), galvo_range_mm=cfg.galvo_range_mm)


def line(cfg: OctConfig, *, length_mm: float | None = None, ascans: int | None = None,
         axis: str = "y") -> ScanPattern:
    """One repeated B-scan along y (or z) through the axis."""
    length = cfg.scan_width_mm if length_mm is None else length_mm
    na = cfg.ascans_per_bscan if ascans is None else ascans
    s = (np.arange(na) + 0.5) / na * length - length / 2
    pos = np.zeros((1, na, 2))
    pos[0, :, 0 if axis == "y" else 1] = s
    return ScanPattern(f"line-{axis}", pos, cfg.ascan_period_s, cfg.flyback_ascans, repeat=True,
                       extent_mm=(length, 0.0), galvo_range_mm=cfg.galvo_range_mm)


@dataclass(frozen=True)
class RawBscan:
    """One B-scan as the digitizer delivers it: (A-scans, samples) uint16, plus where and when.
    `t_s` is the time of its first A-scan (the daemon's clock); `offset_mm` the galvo aiming offset
    (y, z) applied during it; `volume_id` ties the B-scans of one volume acquisition together."""

    data: NDArray[np.uint16]
    t_s: float
    pattern: str
    index: int
    offset_mm: tuple[float, float] = (0.0, 0.0)
    volume_id: int | None = None
    volume_bscans: int = 0
    meta: dict = field(default_factory=dict)
