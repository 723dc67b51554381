"""Image metrics from processed B-scans and volumes alone (no ground truth): where the corneal apex
is (depth in the window, lateral position), where the pupil is in the en-face MIP, how bright.

Coordinates: lateral positions in mm relative to the scan centre, along the robot frame's y (the
raster's fast axis / columns of the MIP) and z (slow axis / rows); depth in mm (air-equivalent) from
the top of the window (the zero delay). So the SPEC §4 lateral error (pupil − scan centre) is the
pupil centre found here, and the axial error is apex depth − target depth.

Method. Surface: along each A-scan, the first pixel (after a 3-px depth smoothing) above the noise
floor by `margin_db` — the anterior cornea is the first surface the beam meets. The apex is the
vertex of a paraboloid (B-scan: a parabola) fitted to the surface points within 0.4 mm of the
shallowest. Pupil: Otsu's threshold splits the smoothed MIP into iris (bright, pigmented scatterer)
and the rest; the pupil is the largest hole in the iris mask (holes inside it — the bright specular
reflexes on the axis — filled).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.ndimage as ndi
from numpy.typing import NDArray

from octbot.oct.config import OctConfig

SKIP_PX = 6  # residual DC at the top of the window


@dataclass(frozen=True)
class ApexEstimate:
    found: bool
    depth_mm: float
    lateral_mm: tuple[float, float]  # (y, z) from the scan centre; z = 0 for a y B-scan
    peak_u8: int  # brightness of the surface at the apex


@dataclass(frozen=True)
class PupilEstimate:
    found: bool
    centre_mm: tuple[float, float]  # (y, z) from the scan centre
    diameter_mm: float


@dataclass(frozen=True)
class VolumeMetrics:
    apex: ApexEstimate
    pupil: PupilEstimate
    brightness_u8: float  # mean of the MIP
    noise_u8: float


def _db_to_u8(db: float, cfg: OctConfig) -> float:
    return db * 255.0 / (cfg.display_max_db - cfg.display_min_db)


def noise_floor_u8(image: NDArray[np.uint8]) -> float:
    """The median pixel: most of a B-scan is empty depth."""
    return float(np.median(image[..., SKIP_PX:]))


def surface_px(image: NDArray[np.uint8], threshold_u8: float) -> NDArray[np.float64]:
    """Depth (pixels, sub-pixel) of the first surface along the last axis: the first pixel above
    the threshold, moved to the peak of that reflection (within 4 px, parabolic interpolation) so
    that bright and faint surfaces are placed alike; nan where none."""
    if image.dtype != np.uint8:
        raise TypeError(f"metrics take uint8 processed images, got {image.dtype}")
    smooth = ndi.uniform_filter1d(image[..., SKIP_PX:].astype(np.float32), 3, axis=-1)
    above = smooth > threshold_u8
    found = above.any(axis=-1)
    first = np.argmax(above, axis=-1)
    raw = image[..., SKIP_PX:].astype(np.float32)
    n = raw.shape[-1]
    win = np.clip(first[..., None] + np.arange(5), 0, n - 1)
    vals = np.take_along_axis(raw, win, axis=-1)
    peak = np.clip(first + np.argmax(vals, axis=-1), 1, n - 2)
    a = np.take_along_axis(raw, (peak - 1)[..., None], axis=-1)[..., 0]
    b = np.take_along_axis(raw, peak[..., None], axis=-1)[..., 0]
    c = np.take_along_axis(raw, (peak + 1)[..., None], axis=-1)[..., 0]
    den = a - 2 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(den < 0, 0.5 * (a - c) / den, 0.0)
    depth = peak + np.clip(frac, -0.5, 0.5) + SKIP_PX
    depth = depth.astype(np.float64)
    depth[~found] = np.nan
    return depth


def _positions(n: int, length_mm: float) -> NDArray[np.float64]:
    return (np.arange(n) + 0.5) / n * length_mm - length_mm / 2


def bscan_apex(image: NDArray[np.uint8], cfg: OctConfig, pixel_mm: float,
               length_mm: float | None = None, margin_db: float = 15.0) -> ApexEstimate:
    """The corneal apex in one B-scan `image[a, d]` scanned over `length_mm` (default: the raster
    width). Lateral position along the B-scan's own axis."""
    length = cfg.scan_width_mm if length_mm is None else length_mm
    noise = noise_floor_u8(image)
    surf = surface_px(image, noise + _db_to_u8(margin_db, cfg))
    x = _positions(image.shape[0], length)
    ok = np.isfinite(surf)
    if ok.sum() < 5:
        return ApexEstimate(False, math.nan, (math.nan, math.nan), 0)
    zmin = np.nanmin(surf)
    near = ok & (surf <= zmin + 0.4 / pixel_mm)
    if near.sum() >= 5:
        c2, c1, c0 = np.polyfit(x[near], surf[near], 2)
        if c2 > 0:
            xv = -c1 / (2 * c2)
            zv = c0 - c1**2 / (4 * c2)
            if x[0] <= xv <= x[-1]:
                ia = int(np.argmin(np.abs(x - xv)))
                peak = int(image[ia, round(np.clip(zv, 0, image.shape[1] - 1))])
                return ApexEstimate(True, float(zv * pixel_mm), (float(xv), 0.0), peak)
    ia = int(np.nanargmin(surf))
    return ApexEstimate(True, float(zmin * pixel_mm), (float(x[ia]), 0.0),
                        int(image[ia, int(zmin)]))


def volume_apex(volume: NDArray[np.uint8], cfg: OctConfig, pixel_mm: float,
                extent_mm: tuple[float, float] | None = None,
                margin_db: float = 15.0) -> ApexEstimate:
    """The corneal apex of a volume `volume[b, a, d]` (paraboloid fit to the anterior surface)."""
    if volume.ndim != 3:
        raise ValueError(f"a volume must be (B-scans, A-scans, depth), got {volume.shape}")
    w, h = extent_mm or (cfg.scan_width_mm, cfg.scan_height_mm)
    sub = volume[:, :, ::1]
    noise = noise_floor_u8(sub[:: max(1, sub.shape[0] // 16)])
    surf = surface_px(sub, noise + _db_to_u8(margin_db, cfg))
    y = _positions(volume.shape[1], w)[None, :].repeat(volume.shape[0], 0)
    z = _positions(volume.shape[0], h)[:, None].repeat(volume.shape[1], 1)
    ok = np.isfinite(surf)
    if ok.sum() < 10:
        return ApexEstimate(False, math.nan, (math.nan, math.nan), 0)
    zmin = np.nanmin(surf)
    near = ok & (surf <= zmin + 0.4 / pixel_mm)
    if near.sum() >= 10:
        yy, zz, ss = y[near], z[near], surf[near]
        a = np.column_stack([np.ones_like(yy), yy, zz, yy**2 + zz**2])
        c, *_ = np.linalg.lstsq(a, ss, rcond=None)
        if c[3] > 0:
            y0, z0 = -c[1] / (2 * c[3]), -c[2] / (2 * c[3])
            d0 = c[0] - (c[1] ** 2 + c[2] ** 2) / (4 * c[3])
            if abs(y0) <= w / 2 and abs(z0) <= h / 2:
                ib = int(np.argmin(np.abs(z[:, 0] - z0)))
                ia = int(np.argmin(np.abs(y[0] - y0)))
                peak = int(volume[ib, ia, int(np.clip(round(d0), 0, volume.shape[2] - 1))])
                return ApexEstimate(True, float(d0 * pixel_mm), (float(y0), float(z0)), peak)
    ib, ia = np.unravel_index(int(np.nanargmin(surf)), surf.shape)
    return ApexEstimate(True, float(zmin * pixel_mm), (float(y[ib, ia]), float(z[ib, ia])),
                        int(volume[ib, ia, int(zmin)]))


def otsu_threshold(values: NDArray) -> float:
    hist, edges = np.histogram(values, bins=256, range=(0, 256))
    p = hist.astype(float) / max(1, hist.sum())
    omega = np.cumsum(p)
    mu = np.cumsum(p * np.arange(256))
    mu_t = mu[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mu_t * omega - mu) ** 2 / (omega * (1 - omega))
    between = np.nan_to_num(between)
    return float(edges[int(np.argmax(between)) + 1])


def pupil_centre(mip: NDArray[np.uint8], extent_mm: tuple[float, float]) -> PupilEstimate:
    """The pupil in an en-face MIP `mip[b, a]` (rows z, columns y) covering `extent_mm` (w, h)."""
    if mip.ndim != 2:
        raise ValueError(f"a MIP must be 2-D (B-scans, A-scans), got shape {mip.shape}")
    smooth = ndi.uniform_filter(mip.astype(np.float32), 3)
    iris = smooth > otsu_threshold(smooth)
    iris = ndi.binary_opening(iris, iterations=1)
    holes = ndi.binary_fill_holes(iris) & ~iris
    labels, n = ndi.label(holes)
    if n == 0:
        return PupilEstimate(False, (math.nan, math.nan), math.nan)
    sizes = ndi.sum(holes, labels, index=np.arange(1, n + 1))
    pupil = labels == (int(np.argmax(sizes)) + 1)
    pupil = ndi.binary_fill_holes(pupil)
    rows, cols = np.nonzero(pupil)
    w, h = extent_mm
    nb, na = mip.shape
    yc = (cols.mean() + 0.5) / na * w - w / 2
    zc = (rows.mean() + 0.5) / nb * h - h / 2
    area_mm2 = pupil.sum() * (w / na) * (h / nb)
    return PupilEstimate(True, (float(yc), float(zc)), float(2 * math.sqrt(area_mm2 / math.pi)))


def volume_metrics(volume: NDArray[np.uint8], mip: NDArray[np.uint8] | None, cfg: OctConfig,
                   pixel_mm: float, extent_mm: tuple[float, float] | None = None) -> VolumeMetrics:
    ext = extent_mm or (cfg.scan_width_mm, cfg.scan_height_mm)
    m = volume.max(axis=2) if mip is None else mip
    return VolumeMetrics(
        apex=volume_apex(volume, cfg, pixel_mm, ext),
        pupil=pupil_centre(m, ext),
        brightness_u8=float(m.mean()),
        noise_u8=noise_floor_u8(volume[:: max(1, volume.shape[0] // 16)]),
    )
