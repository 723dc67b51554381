"""The stereo pupil tracker (paper §III-B2, after its ref. [15]).

Inline camera: adaptive threshold, then the largest connected component of roughly square
aspect; the pupil's pixel position is that component's bounding-box centre — the paper's choice,
because the component often misses part of the pupil's interior (the ring light's corneal glints
lie inside the pupil, and an adaptive threshold loses a large dark interior), which would pull a
centroid off centre. We run it coarse to fine for speed: the threshold and the component search
on an 8× reduced frame, then the same threshold at full resolution inside the component's window,
where the box edges are located to sub-pixel precision (threshold crossings of the row and column
minimum profiles, i.e. the box of the thresholded region without its pixel rounding).

Offset camera: the ray from the inline camera through that centre is projected into the offset
image (its epipolar line, one segment for the depth range searched) and the pupil is searched
along it: the longest dark run of the band's median profile; the run's midpoint is the pupil's
image (a chord through an ellipse's centre is bisected by it), and its position along the line is
the pupil's depth on the inline ray. The 3D pupil position is that point of the inline ray, in the
scanner frame (robot axes, origin at the focal point) — `PupilEstimate.position_mm`.

The inline camera runs at 230 fps and the offset camera at 140 fps; each inline frame uses the
latest offset depth (zero-order hold), each offset frame the latest inline ray.

"lost": no square dark component, the offset search fails, or the depth is outside the range.
"far": a pupil is found but more than `far_mm` (laterally) from where the target eye is expected —
the paper's wrong-eye guard (the scanner passing over the other eye).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from octbot.camera import Array, Camera

Status = Literal["found", "lost", "far"]
_KERNEL_3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class PupilParams:
    coarse_scale: int = 8  # the coarse pass on an 8× reduced frame (90 × 67 for the inline camera)
    block_px: int = 25  # adaptive-threshold window there: ≈ 200 px ≈ 1.7 diameters of a 4 mm pupil
    offset_dn: float = 25.0  # darker than the local mean by this much (8-bit counts)
    min_aspect: float = 0.7  # "roughly square": short side / long side of the bounding box
    min_fill: float = 0.3  # component area / box area (a disc fills 0.79; glints punch holes)
    min_diameter_mm: float = 1.0  # physiologic pupils: ≈ 2–8 mm
    max_diameter_mm: float = 9.0
    axial_range_mm: float = 10.0  # depth reported on each side of the focal point
    search_margin_mm: float = 8.0  # searched beyond it: the pupil's extent along the epipolar line
    far_mm: float = 10.0
    max_depth_age_s: float = 0.05  # a held offset depth older than this is stale (7 frames)


@dataclass(frozen=True)
class PupilDetection:
    centre_px: tuple[float, float]
    box_px: tuple[int, int, int, int]  # x, y, w, h at full resolution
    diameter_px: float


@dataclass(frozen=True)
class PupilResult:
    t_s: float
    status: Status
    position_mm: Array | None = None  # scanner frame, relative to the focal point
    centre_px: tuple[float, float] | None = None
    reason: str = ""


def _bad_frame(img: object, shape: tuple[int, int]) -> str | None:
    if not isinstance(img, np.ndarray):
        return "no frame"
    if img.shape != shape or img.dtype != np.uint8:
        return f"frame {img.shape} {img.dtype}, expected {shape} uint8"
    if int(img.max()) < 16:
        return "black frame"
    return None


def _crossing(profile: NDArray[np.float32], thr: float, rising: bool) -> float | None:
    """Sub-pixel index where `profile` first goes below `thr` (scanning forward), interpolated."""
    below = np.nonzero(profile < thr)[0]
    if below.size == 0:
        return None
    i = int(below[0]) if rising else int(below[-1])
    j = i - 1 if rising else i + 1
    if not 0 <= j < profile.size:
        return float(i)
    a, b = float(profile[j]), float(profile[i])  # a ≥ thr > b
    frac = (a - thr) / (a - b) if a != b else 0.5
    return j + frac * (i - j)


def detect_pupil(img: NDArray[np.uint8], px_per_mm: float, p: PupilParams = PupilParams()
                 ) -> PupilDetection | None:
    """The paper's inline detector (see the module's docstring); None when no pupil."""
    s = p.coarse_scale
    # nearest-neighbour reduction: the coarse pass only has to find the pupil (≈ 15 px across
    # here), and it is 20× cheaper than area averaging
    small = cv2.resize(img, (img.shape[1] // s, img.shape[0] // s),
                       interpolation=cv2.INTER_NEAREST)
    binary = cv2.adaptiveThreshold(small, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY_INV,
                                   p.block_px, p.offset_dn)
    # the ring light's glints punch a ring of holes into the dark pupil that can split it into
    # an inner disc and an outer annulus: close holes up to about a glint's size
    binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, _KERNEL_3)
    n, _, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    dmin, dmax = p.min_diameter_mm * px_per_mm / s, p.max_diameter_mm * px_per_mm / s
    best = None
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if min(w, h) < max(dmin, 2) or max(w, h) > dmax:
            continue
        if min(w, h) < p.min_aspect * max(w, h) or area < p.min_fill * w * h:
            continue
        if best is None or area > best[4]:
            best = (x, y, w, h, area)
    if best is None:
        return None
    # full resolution in the component's window: the threshold there is the coarse local mean
    # around the pupil minus the offset (the adaptive threshold's own value)
    x, y, w, h, _ = best
    cy, cx = min(y + h // 2, small.shape[0] - 1), min(x + w // 2, small.shape[1] - 1)
    r = p.block_px // 2
    thr = float(small[max(cy - r, 0): cy + r + 1, max(cx - r, 0): cx + r + 1].mean()) - p.offset_dn
    m = max(2 * s, int(0.3 * max(w, h) * s))
    rows, cols = img.shape
    x0, y0 = max(x * s - m, 0), max(y * s - m, 0)
    x1, y1 = min((x + w) * s + m, cols), min((y + h) * s + m, rows)
    roi = img[y0:y1, x0:x1]
    # the box of the thresholded pupil, to sub-pixel: threshold crossings of the column and row
    # minima (the window holds the pupil and iris only; a minimum ignores the bright glints)
    col_min = cv2.reduce(roi, 0, cv2.REDUCE_MIN).ravel().astype(np.float32)
    row_min = cv2.reduce(roi, 1, cv2.REDUCE_MIN).ravel().astype(np.float32)
    left, right = _crossing(col_min, thr, True), _crossing(col_min, thr, False)
    top, bottom = _crossing(row_min, thr, True), _crossing(row_min, thr, False)
    if left is None or right is None or top is None or bottom is None:
        return None
    bw, bh = right - left, bottom - top
    if min(bw, bh) < p.min_aspect * max(bw, bh) or min(bw, bh) <= 0:
        return None
    if left <= 0 or top <= 0 or right >= roi.shape[1] - 1 or bottom >= roi.shape[0] - 1:
        return None  # the dark region runs out of the window: not a pupil
    cu, cv = x0 + (left + right) / 2, y0 + (top + bottom) / 2
    box = (int(x0 + left), int(y0 + top), round(bw), round(bh))
    return PupilDetection((float(cu), float(cv)), box, float(0.5 * (bw + bh)))


def triangulate(cam_a: Camera, uv_a: tuple[float, float], cam_b: Camera,
                uv_b: tuple[float, float]) -> Array:
    """The 3D point (parent frame) nearest both pixel rays: the midpoint of their common
    perpendicular (exact for consistent pixels)."""
    oa, ob = cam_a.pose.position_mm, cam_b.pose.position_mm
    da = cam_a.rays(np.array([uv_a]))[0]
    db = cam_b.rays(np.array([uv_b]))[0]
    w = oa - ob
    a, b, c = da @ da, da @ db, db @ db
    d, e = da @ w, db @ w
    den = a * c - b * b
    if abs(den) < 1e-12:
        raise ValueError("the rays are parallel")
    sa = (b * e - c * d) / den
    sb = (a * e - b * d) / den
    return 0.5 * ((oa + sa * da) + (ob + sb * db))


def line_search_depth(
    img: NDArray[np.uint8], inline: Camera, offset: Camera, centre_px: tuple[float, float],
    z_range_mm: tuple[float, float], band_px: int = 12, step_px: float = 0.5,
) -> tuple[float, tuple[float, float]] | None:
    """Search the offset image along the inline ray's epipolar segment; returns the pupil's
    depth along the inline camera's axis (mm) and its offset-image position, or None."""
    ray = inline.rays(np.array([centre_px]))[0]
    zs = np.linspace(z_range_mm[0], z_range_mm[1], 64)
    uv, zo = offset.project(inline.pose.position_mm + zs[:, None] * ray)
    if np.any(zo <= 0) or not np.all(np.isfinite(uv)):
        return None
    p0, p1 = uv[0], uv[-1]
    length = float(np.linalg.norm(p1 - p0))
    if length < 4:
        return None
    d = (p1 - p0) / length
    n = np.array([-d[1], d[0]])
    s = np.arange(0.0, length, step_px, dtype=np.float32)
    t = np.arange(-band_px, band_px + 1, dtype=np.float32)
    mx = (p0[0] + s[None, :] * d[0] + t[:, None] * n[0]).astype(np.float32)
    my = (p0[1] + s[None, :] * d[1] + t[:, None] * n[1]).astype(np.float32)
    band = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=255)
    # the darkest sample across the band: a glint (smaller than the band) cannot break the run,
    # and the band's bias at the pupil's two ends is the same, so the midpoint keeps no bias
    prof = cv2.blur(band, (5, 1)).min(axis=0).astype(np.float32)
    lo, mid = float(np.percentile(prof, 3)), float(np.median(prof))
    if mid - lo < 30:
        return None  # no dark pupil on the line
    # close to the pupil's level: the iris's dark crypts and limbus must not join the run
    thr = lo + 0.3 * (mid - lo)
    dark = prof < thr
    # the longest dark run
    edges = np.diff(np.concatenate([[0], dark.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    k = int(np.argmax(ends - starts))
    i0, i1 = int(starts[k]), int(ends[k])
    if i1 - i0 < 8:
        return None
    if i0 == 0 or i1 == prof.size - 1:
        return None  # the run is cut by the search range: depth out of range

    def edge(i_out: int, i_in: int) -> float:
        a, b = float(prof[i_out]), float(prof[i_in])
        return i_out + (a - thr) / (a - b) * (i_in - i_out) if a != b else float(i_in)

    mid_idx = 0.5 * (edge(i0 - 1, i0) + edge(i1 + 1, i1))
    s_mid = mid_idx * step_px
    # depth along the inline ray at that point of the segment (monotonic in s)
    s_of_z = (uv - p0) @ d
    z = float(np.interp(s_mid, s_of_z, zs))
    pt = p0 + s_mid * d
    return z, (float(pt[0]), float(pt[1]))


@dataclass
class PupilTracker:
    """The two cameras' tracker with its zero-order hold (cameras in the scanner frame)."""

    inline: Camera
    offset: Camera
    params: PupilParams = field(default_factory=PupilParams)
    _ray_centre: tuple[float, float] | None = field(default=None, init=False, repr=False)
    _depth: tuple[float, float] | None = field(default=None, init=False, repr=False)  # (t, z)

    @property
    def focal_distance_mm(self) -> float:
        """The inline camera's distance to the focal point (the scanner frame's origin)."""
        return float(np.linalg.norm(self.inline.pose.position_mm))

    @property
    def px_per_mm(self) -> float:
        return self.inline.intrinsics.fx_px / self.focal_distance_mm

    def update_offset(self, t_s: float, img: NDArray[np.uint8]) -> float | None:
        """An offset frame: the depth (inline camera axis, mm) held until the next one."""
        if _bad_frame(img, self.offset.intrinsics.shape) is not None or self._ray_centre is None:
            self._depth = None
            return None
        # The search runs past the depth range by the depth extent of the pupil's own image along
        # the epipolar line (a 4 mm disc seen 28° off-axis spans ≈ 4 / tan 28° ≈ 7.5 mm of depth),
        # so a pupil near the end of the range is not cut off by the search's end.
        wd, r = self.focal_distance_mm, self.params.axial_range_mm + self.params.search_margin_mm
        found = line_search_depth(img, self.inline, self.offset, self._ray_centre, (wd - r, wd + r))
        if found is not None and abs(found[0] - wd) > self.params.axial_range_mm:
            found = None  # beyond the tracker's depth range
        self._depth = None if found is None else (t_s, found[0])
        return None if found is None else found[0]

    def update_inline(self, t_s: float, img: NDArray[np.uint8],
                      expected_mm: Array | None = None) -> PupilResult:
        """An inline frame → the pupil (scanner frame) with the held depth, or lost / far.
        `expected_mm`: where the eye trackers put the target pupil (scanner frame), if known."""
        problem = _bad_frame(img, self.inline.intrinsics.shape)
        if problem is not None:
            self._ray_centre = None
            return PupilResult(t_s, "lost", reason=problem)
        det = detect_pupil(img, self.px_per_mm, self.params)
        if det is None:
            self._ray_centre = None
            return PupilResult(t_s, "lost", reason="no pupil")
        self._ray_centre = det.centre_px
        if self._depth is None or t_s - self._depth[0] > self.params.max_depth_age_s:
            return PupilResult(t_s, "lost", centre_px=det.centre_px, reason="no depth")
        z = self._depth[1]
        ray = self.inline.rays(np.array([det.centre_px]))[0]
        pos = self.inline.pose.position_mm + z * ray
        ref = np.zeros(3) if expected_mm is None else np.asarray(expected_mm, float)
        if float(np.hypot(*(pos[1:] - ref[1:]))) > self.params.far_mm:
            return PupilResult(t_s, "far", pos, det.centre_px, "another eye")
        return PupilResult(t_s, "found", pos, det.centre_px)
