"""The fixed-base eye tracker (paper §III-B1): per RGB-D camera, find the face and the designated
eye's landmarks in the IR image, take the mean 3D position of the depth pixels bounded by those
landmarks (deprojected with the camera's intrinsics; the D415 computes depth from its left IR
imager's viewpoint, so IR pixels and depth pixels coincide), and carry it into the robot frame
with the camera's calibrated pose.

Detector choice. The paper used OpenFace 2.0, whose landmark models are not shipped by any wheel
we can install. The detector must ship its model inside a package (nothing is downloaded at run
time), which leaves:
  * mediapipe 0.10.21 — ships face-mesh models, but pulls jax and a non-headless OpenCV that
    clashes with opencv-python-headless (two cv2 builds in one environment);
  * OpenCV 5.x headless — ships no Haar cascades any more;
  * `opencv-python-headless<5` — ships the Viola–Jones Haar cascades in `cv2.data.haarcascades`
    (frontal face, eye), no extra dependency, and the same wheel gives us cv2.aruco for the
    calibration and the image operations of the pupil tracker.
We take the last: Haar frontal-face, then the Haar eye cascade inside the designated half of the
face, then a sub-pixel iris centre (the minimum of the eye region smoothed at the iris's scale);
the landmarks are the eye-opening ellipse around it, scaled from the eye's detected size. Haar is
slow on a full 848 × 480 frame (30–45 ms on one core: `octbot bench eye`'s baseline), so it runs
on a 4× reduced image and, in video tracking mode (as OpenFace's), only in a window around the
last face at ±25 % of its size (a tight window at ±10 % first), and the eye in a window around the
last eye at ±25 % of its size (the whole of the face's eye region when that finds nothing). When
the face detector fails because the scanner covers part of the face, the eye is still searched
where the last face put it (for `occlusion_hold_frames` frames, and for as long as the eye is
found there, the held face box following the eye): partial occlusion is tolerated, a face that is
gone is "lost".

One face, two eyes. The daemon tracks both eyes in each camera (the controller's stand-off uses
the nearest cornea of both): the designated eye's tracker detects the face (`track`), the other
eye's tracker searches its eye in that face box (`track_in_face`), so a frame costs one face
detection. Measured (`octbot bench eye`, one core): both eyes of both cameras at ≈ 90–105 frame
pairs/s, where two trackers each with its own face detection and the whole-region eye search
gave ≈ 38.

The scanner in front of the eye. The depth statistic's median-based outlier rejection keeps the
eye only while the eye holds most of the landmark polygon: when the scanner covers more than half
of it, the median lands on the scanner and the estimate with it (≈ 75–105 mm too near on the
rendered rig, which clamps the stand-off). So, given the robot's measured tool position and the
scanner's body (a box in the tool frame, `ScannerVolume`, from the rig's CAD via `[tracking]`), the
polygon's depth pixels are deprojected into the robot frame and those inside the box (grown by a
margin) are dropped before the statistic: an exact test in 3D, where a mask by the box's projected
outline would also drop the eye's pixels that merely lie behind the scanner's silhouette edge.
When the scanner leaves too little of the polygon (`min_visible_fraction`), the eye is reported
lost rather than guessed from a sliver; a lost eye withdraws, which is safe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from octbot.camera import Array, Camera
from octbot.config import TrackingConfig

Box = tuple[int, int, int, int]  # x, y, width, height (pixels)
Status = Literal["found", "lost"]


def _cascade(name: str) -> cv2.CascadeClassifier:
    path = cv2.data.haarcascades + name
    c = cv2.CascadeClassifier(path)
    if c.empty():  # pragma: no cover - a broken OpenCV install
        raise RuntimeError(f"cannot load the Haar cascade {path}")
    return c


@dataclass(frozen=True)
class EyeTrackerParams:
    face_scale: int = 4  # the face is searched on a 4× reduced image (speed)
    eye_scale: int = 2  # the eye on a 2× reduced face window
    min_face_px: int = 96  # smallest face searched at full resolution (≈ 1.0 m away for a D415)
    track_size_tolerance: float = 0.25  # video mode: face (and eye) size within ±25 % of the last
    occlusion_hold_frames: int = 10  # frames the last face box is trusted when the face is hidden
    # video mode: the eye is searched first within this many eye-box widths around the last eye
    # box, its size within ±`track_size_tolerance` of the last. Between two frames of the D415's
    # 19 fps ([sim.eye_camera] fps) the rig's fastest head motion (the stage's 150 mm/s steps,
    # [sim.motion] step_speed_mm_s) moves the eye ≈ 8 mm, 0.22 of the ≈ 35 mm box, so 0.4 would
    # do for the motion; but in so tight a window the Haar detector settles on other boxes, and
    # Table I's lateral precision came out 25 % worse (seeds 1–3: 68–77 µm against 57–62 for the
    # full search); 0.8 measured 57–62 again, at 82–84 frame pairs/s of `bench eye` against
    # 97–98 for 0.4 (2026-12-15). The other eye (63 mm away) lies beyond the window's edge; a
    # box found outside the designated eye's half of the face is refused anyway
    eye_track_pad: float = 0.8
    # video mode: the face is searched first in a tight window (this many face widths around the
    # last face, its size within ±`tight_size_tolerance`): the same 8 mm are 0.05 of the
    # ≈ 150 mm face, and its size changes by 2 % at 0.4 m. Measured: a third of the cost of the
    # wider search (±0.4 widths, ±`track_size_tolerance`), which runs when this finds nothing
    tight_pad: float = 0.1
    tight_size_tolerance: float = 0.1
    min_iris_contrast_dn: float = 12.0  # iris darker than the eye's surroundings by this much
    opening_half_width: float = 0.42  # eye-opening ellipse, in units of the eye box width
    opening_half_height: float = 0.16
    depth_outlier_mm: float = 12.0  # depth pixels this far from the median are not the eye
    min_valid_fraction: float = 0.4  # fewer valid depth pixels than this (of those not on the
    # scanner): lost
    # the scanner leaves less of the landmark polygon than this: lost. A fifth of the ≈ 28 × 10 mm
    # opening is still ≈ 100 depth pixels at 0.4 m (its depth good to ≈ 0.1 mm), but its centroid
    # lies ≈ 9 mm beside the eye's: less is a sliver, not an eye. (In `track` the polygon is
    # centred on the iris, so a box's convex silhouette over more than half of it covers the
    # iris, which is lost already: the lateral bias there stays that of a half, ≤ 6 mm.)
    min_visible_fraction: float = 0.2


@dataclass(frozen=True)
class EyeTrack:
    """One camera's answer for one eye. `position_mm` (robot frame) is None when lost."""

    status: Status
    position_mm: Array | None = None
    reason: str = ""
    face_px: Box | None = None
    eye_px: Box | None = None
    centre_px: tuple[float, float] | None = None
    landmarks_px: NDArray[np.float64] | None = None  # the eye-opening polygon (N, 2)
    depth_pixels: int = 0


@dataclass(frozen=True)
class ScannerVolume:
    """The scanner's body as the tracker knows it: an axis-aligned box relative to the tool point
    (the objective's front face), in the tool frame — the robot frame translated, as the robot
    holds the scanner's orientation fixed (see `octbot.state`) — grown by `margin_mm` on every
    side. A rig that rotated the tool would need the feedback's orientation here."""

    box_min_mm: tuple[float, float, float]
    box_max_mm: tuple[float, float, float]
    margin_mm: float

    @classmethod
    def from_config(cls, cfg: TrackingConfig) -> ScannerVolume:
        return cls(cfg.scanner_box_min_mm, cfg.scanner_box_max_mm, cfg.scanner_margin_mm)

    def bounds_mm(self, tool_mm: Array) -> tuple[Array, Array]:
        """The grown box (lower, upper corner) in the robot frame with the tool at `tool_mm`."""
        t = np.asarray(tool_mm, dtype=np.float64)
        m = self.margin_mm
        return t + np.asarray(self.box_min_mm) - m, t + np.asarray(self.box_max_mm) + m


class LandmarkDepth(NamedTuple):
    """The landmark polygon's mean 3D position (None when not measured), the depth pixels it
    used, those dropped as the scanner's, and why it is None."""

    position_mm: Array | None
    pixels: int
    scanner_pixels: int = 0
    reason: str = ""


def _lost(reason: str, **kw: object) -> EyeTrack:
    return EyeTrack("lost", reason=reason, **kw)  # type: ignore[arg-type]


def frame_problem(ir: object, depth: object, shape: tuple[int, int]) -> str | None:
    """Why a frame cannot be tracked (wrong size or type, empty, black), or None."""
    if not isinstance(ir, np.ndarray) or not isinstance(depth, np.ndarray):
        return "no frame"
    if ir.shape != shape or depth.shape != shape:
        return f"frame of shape {ir.shape}/{depth.shape}, expected {shape}"
    if ir.dtype != np.uint8 or depth.dtype != np.uint16:
        return f"frame of type {ir.dtype}/{depth.dtype}, expected uint8/uint16"
    if int(ir.max()) < 16:
        return "black frame"
    return None


def landmark_mean_mm(
    camera: Camera,
    depth_mm: NDArray[np.uint16],
    polygon_px: NDArray[np.float64],
    depth_unit_mm: float = 1.0,
    outlier_mm: float = 12.0,
    min_valid_fraction: float = 0.4,
    scanner_mm: tuple[Array, Array] | None = None,
    min_visible_fraction: float = 0.2,
) -> LandmarkDepth:
    """The mean 3D position (parent frame of `camera`) of the valid depth pixels inside the
    landmark polygon, and how many pixels it used. Pixels without depth (0), pixels inside the box
    `scanner_mm` (lower and upper corner, parent frame: the scanner's body where the robot put it)
    and pixels more than `outlier_mm` from the median of the rest (an unmodelled object in front,
    the wall behind) are left out. None when the scanner leaves less than `min_visible_fraction`
    of the polygon, or fewer than `min_valid_fraction` of what it leaves are valid."""
    rows, cols = depth_mm.shape
    x0, y0 = np.floor(polygon_px.min(axis=0)).astype(int)
    x1, y1 = np.ceil(polygon_px.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cols), min(y1, rows)
    if x1 <= x0 or y1 <= y0:
        return LandmarkDepth(None, 0, 0, "landmarks outside the image")
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    # fillPoly with 4 bits of sub-pixel precision: the mask follows the polygon, not its rounding
    pts = np.round((polygon_px - (x0, y0)) * 16).astype(np.int32)
    cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
    vv, uu = np.nonzero(mask)
    z = depth_mm[y0:y1, x0:x1][vv, uu].astype(np.float64) * depth_unit_mm
    total = z.size
    ok = z > 0
    if total == 0 or not ok.any():
        return LandmarkDepth(None, 0, 0, "no depth on the eye")
    # every valid pixel into the parent frame once: the scanner test needs it, the mean reuses it
    uv = np.column_stack([uu[ok] + x0, vv[ok] + y0]).astype(np.float64)
    pts3 = camera.deproject(uv, z[ok])
    z = z[ok]
    on_scanner = 0
    if scanner_mm is not None:
        lo, hi = scanner_mm
        inside = np.all((pts3 >= lo) & (pts3 <= hi), axis=1)
        on_scanner = int(inside.sum())
        if on_scanner:
            pts3, z = pts3[~inside], z[~inside]
    visible = total - on_scanner
    if visible < min_visible_fraction * total or z.size == 0:
        return LandmarkDepth(None, 0, on_scanner, "the scanner covers the eye")
    med = float(np.median(z))
    keep = np.abs(z - med) <= outlier_mm
    n = int(keep.sum())
    if n < min_valid_fraction * visible:
        return LandmarkDepth(None, n, on_scanner, "too few depth pixels on the eye")
    return LandmarkDepth(pts3[keep].mean(axis=0), n, on_scanner)


def iris_centre_px(grey: NDArray[np.uint8], box: Box) -> tuple[float, float, float] | None:
    """Sub-pixel centre of the darkest iris-sized blob in the eye box: the minimum of the image
    smoothed with a Gaussian of about the iris's radius (a blob detector at that scale), refined
    by a quadratic fit of its 3 × 3 neighbourhood. Returns (u, v, contrast in counts)."""
    x, y, w, h = box
    rows, cols = grey.shape
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, cols), min(y + h, rows)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    roi = grey[y0:y1, x0:x1].astype(np.float32)
    sigma = 0.05 * w  # ≈ 1.5 mm: the pupil's scale in an eye box ≈ 30 mm wide (at the iris's scale
    # the dark lash line above it pulls the minimum up)
    sm = cv2.GaussianBlur(roi, (0, 0), sigma)
    # the eyebrow and lashes sit at the box's top; the iris in its middle
    my0, my1 = int(0.25 * sm.shape[0]), int(0.8 * sm.shape[0])
    mx0, mx1 = int(0.15 * sm.shape[1]), int(0.85 * sm.shape[1])
    core = sm[my0:my1, mx0:mx1]
    if core.size == 0:
        return None
    j, i = np.unravel_index(int(np.argmin(core)), core.shape)
    j, i = j + my0, i + mx0
    if not (0 < j < sm.shape[0] - 1 and 0 < i < sm.shape[1] - 1):
        return None
    du = _parabola_vertex(sm[j, i - 1], sm[j, i], sm[j, i + 1])
    dv = _parabola_vertex(sm[j - 1, i], sm[j, i], sm[j + 1, i])
    contrast = float(np.median(sm) - sm[j, i])
    return x0 + i + du, y0 + j + dv, contrast


def _parabola_vertex(a: float, b: float, c: float) -> float:
    den = a - 2 * b + c
    return 0.0 if den <= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


@dataclass
class EyeTracker:
    """The tracker of one eye camera (`camera`: intrinsics and pose in the robot frame).

    One camera's two eyes share one face detection: the designated eye's tracker runs the face
    stage (`track`: video-mode detection, the held face through occlusion), the other eye's
    tracker searches its eye in the face box that gave (`track_in_face`), so a frame costs one
    face detection, not two. Each tracker keeps its own eye's video mode."""

    camera: Camera
    eye: Literal["left", "right"]  # the designated eye (paper: left camera → left eye)
    params: EyeTrackerParams = field(default_factory=EyeTrackerParams)
    depth_unit_mm: float = 1.0
    # the scanner's body (the rig's CAD, `[tracking]`); None: no scanner pixels are dropped
    scanner: ScannerVolume | None = None
    _face: Box | None = field(default=None, init=False, repr=False)
    _face_age: int = field(default=0, init=False, repr=False)
    _eye_centre: tuple[float, float] | None = field(default=None, init=False, repr=False)
    _eye: Box | None = field(default=None, init=False, repr=False)  # last frame's eye (video mode)

    def __post_init__(self) -> None:
        self._face_cascade = _cascade("haarcascade_frontalface_default.xml")
        self._eye_cascade = _cascade("haarcascade_eye.xml")

    def reset(self) -> None:
        self._face = None
        self._face_age = 0
        self._eye_centre = None
        self._eye = None

    # ---------------------------------------------------------------------------- detection
    def find_face(self, grey: NDArray[np.uint8]) -> Box | None:
        """The largest face (full-resolution box), searched near the last one first (in a tight
        window, then a wider one), else in the whole frame."""
        p = self.params
        s = p.face_scale
        small = cv2.resize(grey, None, fx=1 / s, fy=1 / s, interpolation=cv2.INTER_AREA)
        if self._face is not None:
            last = tuple(v / s for v in self._face)
            for pad, tol in ((p.tight_pad, p.tight_size_tolerance), (0.4, p.track_size_tolerance)):
                found = self._face_near(small, last, pad, tol)  # type: ignore[arg-type]
                if found is not None:
                    return found
        lo = max(p.min_face_px // s, 20)
        found = self._face_cascade.detectMultiScale(small, 1.1, 4, minSize=(lo, lo))
        if len(found):
            return self._largest(found, s, (0, 0))
        return None

    def _face_near(
        self,
        small: NDArray[np.uint8],
        last: tuple[float, float, float, float],
        pad: float,
        tol: float,
    ) -> Box | None:
        """The face in a window `pad` face widths around `last` (reduced image's pixels), its
        size within ±`tol` of the last; full-resolution box or None."""
        x, y, w, h = last
        x0, y0 = int(max(x - pad * w, 0)), int(max(y - pad * w, 0))
        x1 = int(min(x + w + pad * w, small.shape[1]))
        y1 = int(min(y + h + pad * w, small.shape[0]))
        lo = max(int(w * (1 - tol)), 20)
        hi = int(w * (1 + tol)) + 1
        if min(x1 - x0, y1 - y0) < lo:
            return None
        found = self._face_cascade.detectMultiScale(
            small[y0:y1, x0:x1], 1.12, 3, minSize=(lo, lo), maxSize=(hi, hi)
        )
        return self._largest(found, self.params.face_scale, (x0, y0)) if len(found) else None

    @staticmethod
    def _largest(found: NDArray[np.int32], s: int, off: tuple[int, int]) -> Box:
        x, y, w, h = max(found.tolist(), key=lambda b: b[2] * b[3])
        return ((x + off[0]) * s, (y + off[1]) * s, w * s, h * s)

    def _eye_region(self, grey: NDArray[np.uint8], face: Box) -> Box | None:
        """Where in `face` the designated eye may lie (full-resolution box, clipped to the
        image): the face's upper half, on the side where that eye appears (the patient's left
        eye is on the image's right: the cameras face the patient). None: too small."""
        x, y, w, h = face
        left_half = self.eye == "right"
        ex0 = x if left_half else x + w // 2
        ex1 = x + w // 2 if left_half else x + w
        ey0, ey1 = y + int(0.12 * h), y + int(0.62 * h)
        rows, cols = grey.shape
        ex0, ey0, ex1, ey1 = max(ex0, 0), max(ey0, 0), min(ex1, cols), min(ey1, rows)
        if ex1 - ex0 < 16 or ey1 - ey0 < 16:
            return None
        return ex0, ey0, ex1 - ex0, ey1 - ey0

    def _detect_eyes(
        self,
        grey: NDArray[np.uint8],
        region: Box,
        lo_px: float,
        hi_px: float,
        want_px: tuple[float, float],
    ) -> Box | None:
        """The eye cascade in `region` (full resolution) on the `eye_scale` reduced image, boxes
        from `lo_px` to `hi_px` wide (full resolution); of several, the one nearest `want_px`."""
        ex0, ey0, ew, eh = region
        s = self.params.eye_scale
        roi = cv2.resize(
            grey[ey0 : ey0 + eh, ex0 : ex0 + ew],
            None,
            fx=1 / s,
            fy=1 / s,
            interpolation=cv2.INTER_AREA,
        )
        lo = max(int(lo_px / s), 12)
        hi = int(hi_px / s) + 1
        if lo > hi or min(roi.shape) < lo:
            return None
        found = self._eye_cascade.detectMultiScale(roi, 1.08, 3, minSize=(lo, lo), maxSize=(hi, hi))
        if not len(found):
            return None
        best = min(
            found.tolist(),
            key=lambda b: math.hypot(
                ex0 + (b[0] + b[2] / 2) * s - want_px[0], ey0 + (b[1] + b[3] / 2) * s - want_px[1]
            ),
        )
        bx, by, bw, bh = best
        return (ex0 + bx * s, ey0 + by * s, bw * s, bh * s)

    def find_eye(self, grey: NDArray[np.uint8], face: Box) -> Box | None:
        """The designated eye's box in the face's upper half, on the side where that eye appears
        (the patient's left eye is on the image's right: the cameras face the patient)."""
        region = self._eye_region(grey, face)
        if region is None:
            return None
        x, y, w, h = face
        # the candidate nearest where a face's eye sits (≈ 40 % down, 30 % in from its side)
        want = (x + (0.3 if self.eye == "right" else 0.7) * w, y + 0.4 * h)
        return self._detect_eyes(grey, region, 0.14 * w, 0.4 * w, want)

    def find_eye_near(self, grey: NDArray[np.uint8], face: Box, last: Box) -> Box | None:
        """Video mode: the eye in a window around the last eye box (`eye_track_pad` box widths
        around it), its size within ±`track_size_tolerance` of the last, the candidate nearest
        the last; None when none is there or the one found has left the face's eye region (the
        caller then searches the whole region, `find_eye`)."""
        region = self._eye_region(grey, face)
        if region is None:
            return None
        p = self.params
        x, y, w, h = last
        pad = p.eye_track_pad * w
        rows, cols = grey.shape
        x0, y0 = int(max(x - pad, 0)), int(max(y - pad, 0))
        x1, y1 = int(min(x + w + pad, cols)), int(min(y + h + pad, rows))
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        tol = p.track_size_tolerance
        eye = self._detect_eyes(
            grey, (x0, y0, x1 - x0, y1 - y0), w * (1 - tol), w * (1 + tol), (x + w / 2, y + h / 2)
        )
        if eye is None:
            return None
        rx, ry, rw, rh = region
        u, v = eye[0] + eye[2] / 2, eye[1] + eye[3] / 2
        if not (rx <= u < rx + rw and ry <= v < ry + rh):
            return None  # wandered off the designated eye's part of the face
        return eye

    def landmarks(self, centre: tuple[float, float], eye_box: Box, n: int = 24) -> Array:
        """The eye-opening outline around the iris centre: an ellipse sized from the eye box (the
        Haar eye box spans the eye and some brow: ≈ 35 mm for a ≈ 28 × 10 mm opening)."""
        w = eye_box[2]
        a, b = self.params.opening_half_width * w, self.params.opening_half_height * w
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        return np.column_stack([centre[0] + a * np.cos(t), centre[1] + b * np.sin(t)])

    # --------------------------------------------------------------------------------- track
    def track(
        self, ir: NDArray[np.uint8], depth_mm: NDArray[np.uint16], tool_mm: Array | None = None
    ) -> EyeTrack:
        """One frame → the designated eye's position (robot frame) or "lost" with a reason.
        `tool_mm`: the robot's measured tool position (robot frame) when the frame was taken;
        with `scanner` it places the scanner's body, whose depth pixels are then dropped. Without
        it (no robot feedback yet) the tracker works as it would with no scanner in view.
        The result's `face_px` is the face box this frame used (detected or held), the one to
        give the other eye's tracker (`track_in_face`). Never raises on a bad frame.

        Video mode (as OpenFace's): the face is searched near the last face first, the eye near
        the last eye; the eye found there must still lie in the face's part for that eye."""
        problem = frame_problem(ir, depth_mm, self.camera.intrinsics.shape)
        if problem is not None:
            self.reset()
            return _lost(problem)
        face, held = self._face_stage(ir)
        if face is None:
            self.reset()
            return _lost("no face")
        eye = self._find_eye(ir, face)
        res = self._measure(ir, depth_mm, face, eye, tool_mm)
        if held and self._eye is not None:
            # the eye is still there: the held face follows it, and stays trusted while it does
            fx, fy, fw, fh = face
            ex, ey = self._eye[0] + self._eye[2] / 2, self._eye[1] + self._eye[3] / 2
            if self._eye_centre is not None:
                dx, dy = round(ex - self._eye_centre[0]), round(ey - self._eye_centre[1])
                self._face = (fx + dx, fy + dy, fw, fh)
            self._face_age = 0
        if self._eye is not None:
            self._eye_centre = (self._eye[0] + self._eye[2] / 2, self._eye[1] + self._eye[3] / 2)
        return res

    def track_in_face(
        self,
        ir: NDArray[np.uint8],
        depth_mm: NDArray[np.uint16],
        face_px: Box | None,
        tool_mm: Array | None = None,
    ) -> EyeTrack:
        """As `track`, with the face box another tracker of this camera used on this very frame
        (the designated eye's `EyeTrack.face_px`; None: it has no face) instead of a face
        detection of this tracker's own. This tracker keeps only its eye's video mode."""
        problem = frame_problem(ir, depth_mm, self.camera.intrinsics.shape)
        if problem is not None:
            self.reset()
            return _lost(problem)
        if face_px is None:
            self.reset()
            return _lost("no face")
        return self._measure(ir, depth_mm, face_px, self._find_eye(ir, face_px), tool_mm)

    def _face_stage(self, ir: NDArray[np.uint8]) -> tuple[Box | None, bool]:
        """This frame's face box and whether it is held: detected (near the last one first), or
        the last one while the face is hidden (scanner) for up to `occlusion_hold_frames`."""
        face = self.find_face(ir)
        if face is not None:
            self._face, self._face_age = face, 0
            return face, False
        if self._face is not None and self._face_age < self.params.occlusion_hold_frames:
            self._face_age += 1  # face partly hidden (scanner): look for the eye where it was
            return self._face, True
        return None, False

    def _find_eye(self, ir: NDArray[np.uint8], face: Box) -> Box | None:
        """The eye in `face`: near the last eye first (video mode), else in all its region."""
        eye = None if self._eye is None else self.find_eye_near(ir, face, self._eye)
        return self.find_eye(ir, face) if eye is None else eye

    def _measure(
        self,
        ir: NDArray[np.uint8],
        depth_mm: NDArray[np.uint16],
        face: Box,
        eye: Box | None,
        tool_mm: Array | None,
    ) -> EyeTrack:
        """The eye box found in `face` (None: none) → its position or lost. Sets `_eye` (the
        video mode's last eye) to it when its iris is found, else None."""
        p = self.params
        self._eye = None
        if eye is None:
            return _lost("eye not found", face_px=face)
        iris = iris_centre_px(ir, eye)
        if iris is None or iris[2] < p.min_iris_contrast_dn:
            return _lost("no iris in the eye box", face_px=face, eye_px=eye)
        self._eye = eye
        centre = (iris[0], iris[1])
        poly = self.landmarks(centre, eye)
        scanner = self.scanner_bounds_mm(tool_mm)
        if scanner is not None and self._on_scanner(depth_mm, centre, scanner):
            # the darkest blob in the eye box is the scanner's matte housing at its edge, not an
            # iris: the landmarks around it would measure the face beside the scanner, mm off
            return _lost(
                "the iris lies on the scanner",
                face_px=face,
                eye_px=eye,
                centre_px=centre,
                landmarks_px=poly,
            )
        d = landmark_mean_mm(
            self.camera,
            depth_mm,
            poly,
            self.depth_unit_mm,
            p.depth_outlier_mm,
            p.min_valid_fraction,
            scanner,
            p.min_visible_fraction,
        )
        if d.position_mm is None:
            return _lost(
                d.reason,
                face_px=face,
                eye_px=eye,
                centre_px=centre,
                landmarks_px=poly,
                depth_pixels=d.pixels,
            )
        return EyeTrack("found", d.position_mm, "", face, eye, centre, poly, d.pixels)

    def _on_scanner(
        self,
        depth_mm: NDArray[np.uint16],
        centre_px: tuple[float, float],
        scanner_mm: tuple[Array, Array],
    ) -> bool:
        """Whether the depth pixel under the iris centre lies inside the scanner's box."""
        u, v = round(centre_px[0]), round(centre_px[1])
        rows, cols = depth_mm.shape
        if not (0 <= u < cols and 0 <= v < rows) or depth_mm[v, u] == 0:
            return False  # no depth there: the polygon's statistic decides
        z = np.array([float(depth_mm[v, u]) * self.depth_unit_mm])
        p = self.camera.deproject(np.array([[u, v]], np.float64), z)[0]
        lo, hi = scanner_mm
        return bool(np.all((p >= lo) & (p <= hi)))

    def scanner_bounds_mm(self, tool_mm: Array | None) -> tuple[Array, Array] | None:
        """The scanner's grown box in the robot frame, or None (no geometry or no feedback)."""
        if self.scanner is None or tool_mm is None:
            return None
        t = np.asarray(tool_mm, dtype=np.float64)
        if t.shape != (3,) or not all(map(math.isfinite, t.tolist())):
            return None
        return self.scanner.bounds_mm(t)
