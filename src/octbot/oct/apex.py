"""The corneal apex's depth from one processed B-scan, as an axial measurement (issue 14, item 2).

Pure: an image in, a depth out; no clock, no geometry. `metrics.bscan_apex` finds the apex of a
whole B-scan for the image metrics; this one measures only near the scan centre (the beam is aimed
at the pupil, the apex lies within a fraction of a mm of it), and says when it cannot:

- surface: `metrics.surface_px` per A-scan (first pixel above the noise floor + `margin_db`, moved
  to the reflection's peak by a parabola through three pixels: sub-pixel);
- apex: a parabola fitted to the surface depths of the A-scans within `half_width_mm` of the
  centre; its vertex (or, where the fit's vertex falls outside that span, the fit's depth at the
  centre) is the apex. Over ±1 mm the cornea (R ≈ 7.8 mm) sags 64 µm (12 px): the fit is well
  conditioned, and it averages the A-scans' independent errors;
- not found: a first surface dimmer than `min_peak_db` (scatter, not an interface), fewer than
  `min_ascans` A-scans with a surface, a surface in the top `SKIP_PX` (the residual DC: the apex
  is leaving the window at the top) or in the last `edge_px` pixels (leaving at the bottom), or a
  fit whose residual exceeds `max_rms_px` (not one smooth surface: an eyelid, a lash, a blink).

Noise (the argument; tests/test_oct_apex.py measures it). One A-scan places a reflection of
FWHM 11.6 µm (2.2 px of 5.38 µm) at an SNR of ≈40 dB with a parabolic peak to a small fraction of
a pixel (σ ≈ FWHM/(2.35·√SNR) ≈ 0.05 µm); what limits it is speckle and the uint8 quantization
of the log image (0.34 dB a level over the 86 dB display range: the three-point peak moves by
≈0.05 px a level), ≈0.1–0.3 px per A-scan. N A-scans averaged by the fit: σ ≈ 0.2 px·5.38 µm
·√(2/N) ≈ 0.3 µm at N = 32 — a small fraction of a pixel, and far under the robot's 10 µm
repeatability: what the controller fuses is limited by that, the stage's read-back and the
timing, not by the image (measured: ≤ 0.6 µm bias, ≤ 0.2 µm sd, tests/test_oct_apex.py).
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import OctConfig
from octbot.oct.metrics import SKIP_PX, _db_to_u8, noise_floor_u8, surface_px
from octbot.state import ApexMeasurement, SharedState, StageState, Stamped


@dataclass(frozen=True)
class ApexDepth:
    found: bool
    depth_mm: float  # from the top of the window (zero delay), air-equivalent; nan if not found
    ascans: int  # A-scans that entered the fit
    rms_px: float  # the fit's residual


NOT_FOUND = ApexDepth(False, math.nan, 0, math.nan)


def apex_depth(image: NDArray[np.uint8], cfg: OctConfig, pixel_mm: float, length_mm: float, *,
               half_width_mm: float = 1.0, margin_db: float = 15.0, min_ascans: int = 12,
               edge_px: int = 8, max_rms_px: float = 3.0,
               min_peak_db: float | None = None) -> ApexDepth:
    """The apex depth in `image[a, d]` (A-scans × depth, as the Processor writes it), a B-scan
    scanned over `length_mm` centred on the beam."""
    n_a, n_d = image.shape
    pos = (np.arange(n_a) + 0.5) / n_a * length_mm - length_mm / 2
    near = np.abs(pos) <= half_width_mm
    if near.sum() < min_ascans:
        return NOT_FOUND
    sub = image[near]
    # the noise floor from the whole B-scan (most of it is empty depth; every 4th pixel is
    # plenty for a median, at a quarter of the cost)
    surf = surface_px(sub, noise_floor_u8(image[:, ::4]) + _db_to_u8(margin_db, cfg))
    ok = np.isfinite(surf)
    if ok.sum() < min_ascans:
        return NOT_FOUND
    s, x = surf[ok], pos[near][ok]
    # a surface within the residual DC or at the bottom: the apex is leaving the window
    if s.min() <= SKIP_PX + 1 or s.max() >= n_d - edge_px:
        return NOT_FOUND
    if min_peak_db is not None:
        # a reflecting interface, not scatter or noise (the apex's specular reflex itself is
        # only there within ≈0.1 mm of the beam: 53 dB on axis, 22 dB 0.1 mm off, measured)
        rows = np.flatnonzero(ok)
        peaks = sub[rows, np.clip(np.round(s).astype(int), 0, n_d - 1)]
        floor_u8 = (min_peak_db - cfg.display_min_db) * 255.0 / (
            cfg.display_max_db - cfg.display_min_db)
        if float(peaks.max()) < floor_u8:
            return ApexDepth(False, math.nan, int(ok.sum()), math.nan)
    c2, c1, c0 = np.polyfit(x, s, 2)
    rms = float(np.sqrt(np.mean((np.polyval((c2, c1, c0), x) - s) ** 2)))
    if not rms <= max_rms_px:
        return ApexDepth(False, math.nan, int(ok.sum()), rms)
    xv = -c1 / (2 * c2) if c2 > 0 else math.inf
    depth_px = c0 - c1 * c1 / (4 * c2) if abs(xv) <= half_width_mm else c0
    return ApexDepth(True, float(depth_px * pixel_mm), int(ok.sum()), rms)


def scanner_to_apex_mm(depth_mm: float, stage_mm: float, working_distance_mm: float,
                       focus_depth_mm: float, stage_neutral_mm: float) -> float:
    """The axial distance from the scanner (the robot's tool point) to the apex, from its depth in
    the window and the reference arm's read-back at the B-scan.

    The zero-delay plane lies where the reference arm's path is matched: with the stage at
    neutral, `focus_depth_mm` above the focal plane (so an apex at the focal point shows at that
    depth); a stage longer by d moves it d deeper into the eye (the eye shows d shallower). So a
    reflection at window depth z lies at scanner + WD − focus_depth + (stage − neutral) + z along
    the axis (sim/digitizer.py's convention, which the simulator images by)."""
    return working_distance_mm - focus_depth_mm + (stage_mm - stage_neutral_mm) + depth_mm


def stage_at(samples: list[tuple[float, float]], t_s: float) -> float:
    """The reference arm's position at `t_s` from its read-backs (time, mm; oldest first):
    interpolated between the two around it, or beyond the newest extrapolated along the last two
    (the stage is polled at ≈50 Hz: a B-scan is newer than its last poll by up to 20 ms, over which
    a stage tracking an eye at 30 mm/s moves 0.6 mm; its velocity over that span is what it is
    doing). nan when there is no read-back."""
    if not samples:
        return math.nan
    if len(samples) == 1 or t_s <= samples[0][0]:
        return samples[0][1] if t_s <= samples[0][0] else samples[-1][1]
    for (t0, p0), (t1, p1) in pairwise(samples):
        if t0 <= t_s <= t1:
            return p0 if t1 <= t0 else p0 + (p1 - p0) * (t_s - t0) / (t1 - t0)
    (t0, p0), (t1, p1) = samples[-2], samples[-1]
    return p1 if t1 <= t0 else p1 + (p1 - p0) * (t_s - t1) / (t1 - t0)


def stage_span(samples: list[tuple[float, float]], t_s: float) -> float:
    """How far the stage moved between the two read-backs `stage_at` uses at `t_s` (mm)."""
    if len(samples) < 2:
        return 0.0
    for (t0, p0), (t1, p1) in pairwise(samples):
        if t0 <= t_s <= t1:
            return abs(p1 - p0)
    return abs(samples[-1][1] - samples[-2][1])


def stage_covers(samples: list[tuple[float, float]], t_s: float) -> bool:
    """Whether a read-back at or after `t_s` is there (the position is interpolated, not
    extrapolated)."""
    return bool(samples) and samples[-1][0] >= t_s


def stage_samples(history: list[Stamped[StageState]]) -> list[tuple[float, float]]:
    """A stage slot's recent history as (time, mm), oldest first."""
    return [(h.sample.t_s, h.sample.position_mm) for h in history]


def image_depth(image: NDArray[np.uint8], cfg: OctConfig, pixel_mm: float,
                length_mm: float) -> ApexDepth:
    """`apex_depth` with the [oct] settings (apex_half_width_mm, apex_margin_db)."""
    return apex_depth(image, cfg, pixel_mm, length_mm, half_width_mm=cfg.apex_half_width_mm,
                      margin_db=cfg.apex_margin_db, min_peak_db=cfg.apex_min_peak_db)


def measurement(depth: ApexDepth, t_s: float, stage: list[tuple[float, float]],
                cfg: OctConfig, working_distance_mm: float,
                stage_neutral_mm: float) -> ApexMeasurement:
    """The axial measurement of a B-scan whose acquisition mid-time is `t_s` and whose apex lies
    at `depth`, with the reference arm's read-backs around it (taken when it is published, so
    that the poll after the B-scan is there to interpolate to). Not found without a surface or a
    read-back."""
    pos = stage_at(stage, t_s)
    if not (depth.found and math.isfinite(pos)):
        return ApexMeasurement(t_s, False, math.nan, depth.depth_mm, pos)
    d = scanner_to_apex_mm(depth.depth_mm, pos, working_distance_mm, cfg.apex_focus_depth_mm,
                           stage_neutral_mm)
    return ApexMeasurement(t_s, True, d, depth.depth_mm, pos, stage_span(stage, t_s))


class ApexPublisher:
    """The live cross's apex measurement into SharedState (`state.apex`), for the OCT engine in
    the daemon (oct/service.py, oct/process.py; real time only). The depth is found on the
    engine's side (a worker or the pipe's receiving thread: ≈1–2 ms, never on the event loop);
    the measurement is made on the event loop's thread, once the stage's read-back after the
    B-scan's mid-time has arrived (at most [oct] apex_stage_wait_ms later), and put there."""

    RETRY_S = 0.002  # how often a measurement waiting for the stage's poll looks again

    def __init__(self, cfg: OctConfig, state: SharedState, working_distance_mm: float,
                 stage_neutral_mm: float) -> None:
        self.cfg = cfg
        self.state = state
        self.working_distance_mm = working_distance_mm
        self.stage_neutral_mm = stage_neutral_mm
        self.published = 0

    def depth(self, pattern: str, index: int, image_ad: NDArray[np.uint8],
              pixel_mm: float) -> ApexDepth | None:
        """The apex depth of a live B-scan `image[a, d]`: the cross's horizontal arm only (None
        for any other B-scan)."""
        if pattern != "cross" or index != 0:
            return None
        return image_depth(image_ad, self.cfg, pixel_mm, self.cfg.cross_length_mm)

    def mid_time_s(self, t_first_s: float) -> float:
        """A cross B-scan's acquisition mid-time from its first A-scan's."""
        return t_first_s + 0.5 * self.cfg.ascans_per_bscan / self.cfg.ascan_rate_hz

    def publish(self, loop: asyncio.AbstractEventLoop, depth: ApexDepth, t_mid_s: float,
                waited_s: float = 0.0) -> None:
        """On the event loop's thread."""
        stage = stage_samples(self.state.stage.recent())
        if not stage_covers(stage, t_mid_s) and waited_s < self.cfg.apex_stage_wait_ms * 1e-3:
            loop.call_later(self.RETRY_S, self.publish, loop, depth, t_mid_s,
                            waited_s + self.RETRY_S)
            return
        m = measurement(depth, t_mid_s, stage, self.cfg, self.working_distance_mm,
                        self.stage_neutral_mm)
        self.state.apex.put(m, loop.time())
        self.published += 1
