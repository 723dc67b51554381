"""Eye tracker: the Haar detector on the real photograph and on renders, landmarks → 3D, lost."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from octbot import config
from octbot.sim import image_config
from octbot.sim.calibration_sim import eye_camera
from octbot.sim.render_eye import (
    ASTRONAUT_LEFT_EYE_PX,
    ASTRONAUT_RIGHT_EYE_PX,
    EyeCameraRenderer,
)
from octbot.tracking.eye import (
    EyeTracker,
    EyeTrackerParams,
    ScannerVolume,
    iris_centre_px,
    landmark_mean_mm,
)

CFG = config.load()
HEAD = np.array(CFG.sim.head.position_mm)
HALF_IPD = CFG.sim.head.ipd_mm / 2
SCANNER = ScannerVolume.from_config(CFG.tracking)  # the tracker's copy of the scanner's body


def _setup(side: str, seed: int = 1, **image: float):
    import dataclasses

    cam = eye_camera(CFG, side)
    icfg = dataclasses.replace(image_config.default(), **image)
    renderer = EyeCameraRenderer(cam, icfg, np.random.default_rng(seed))
    return cam, renderer, EyeTracker(cam, side)


def _apex(side: str, head: np.ndarray = HEAD) -> np.ndarray:
    return head + np.array([0.0, -HALF_IPD if side == "left" else HALF_IPD, 0.0])


def test_detector_finds_face_and_eyes_on_the_real_photograph() -> None:
    from skimage import data

    grey = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)
    cam = eye_camera(CFG, "left")
    # the photo's face is ≈ 95 px: search it at 2× and its eyes (≈ 30 px) at full resolution
    params = EyeTrackerParams(face_scale=2, eye_scale=1, min_face_px=48)
    for eye, truth in (("left", ASTRONAUT_LEFT_EYE_PX), ("right", ASTRONAUT_RIGHT_EYE_PX)):
        tracker = EyeTracker(cam, eye, params)  # type: ignore[arg-type]
        face = tracker.find_face(grey)
        assert face is not None
        x, y, w, h = face
        assert x < truth[0] < x + w and y < truth[1] < y + h
        box = tracker.find_eye(grey, face)
        assert box is not None
        bx, by, bw, bh = box
        assert bx < truth[0] < bx + bw and by < truth[1] < by + bh
        iris = iris_centre_px(grey, box)
        assert iris is not None
        assert np.hypot(iris[0] - truth[0], iris[1] - truth[1]) < 1.5  # texels


def test_no_face_in_a_face_free_image() -> None:
    rng = np.random.default_rng(3)
    noise = cv2.GaussianBlur(rng.integers(0, 255, (480, 848), dtype=np.uint8), (0, 0), 3)
    tracker = EyeTracker(eye_camera(CFG, "left"), "left")
    res = tracker.track(noise, np.full((480, 848), 400, np.uint16))
    assert res.status == "lost" and res.position_mm is None


@pytest.mark.parametrize("side", ["left", "right"])
def test_landmarks_to_3d_on_a_render_with_known_truth(side: str) -> None:
    """The depth pixels inside the true eye's outline, deprojected, average to the apex."""
    cam, renderer, _ = _setup(side)
    frame = renderer.render(HEAD)
    apex = _apex(side)
    t = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    ring = apex + np.column_stack([np.zeros_like(t), 14 * np.cos(t), 5 * np.sin(t)])
    poly, _ = cam.project(ring)
    pos, n, on_scanner, _ = landmark_mean_mm(cam, frame.depth_mm, poly)
    assert pos is not None and n > 200 and on_scanner == 0
    assert np.linalg.norm(pos - apex) <= 1.0
    # and a wrong pose puts it elsewhere: the test can fail
    moved = eye_camera(CFG, side)
    moved = type(moved)(moved.intrinsics, moved.pose.translated(np.array([5.0, 0, 0])))
    wrong = landmark_mean_mm(moved, frame.depth_mm, poly).position_mm
    assert wrong is not None and np.linalg.norm(wrong - apex) > 3.0


@pytest.mark.parametrize("side", ["left", "right"])
def test_tracker_on_renders(side: str) -> None:
    _, renderer, tracker = _setup(side)
    for d in ([0.0, 0.0, 0.0], [25.0, -20.0, 10.0]):
        head = HEAD + np.array(d)
        f = renderer.render(head)
        res = tracker.track(f.ir, f.depth_mm)
        assert res.status == "found", res.reason
        assert np.linalg.norm(res.position_mm - _apex(side, head)) <= 1.5


def test_tolerates_the_scanner_in_front_of_the_other_eye() -> None:
    """Aligned on the right eye, the scanner hides part of the face from the left camera."""
    _, renderer, tracker = _setup("left")
    scanner = _apex("right") + np.array([-90.0, 0.0, 0.0])
    for _ in range(3):
        f = renderer.render(HEAD, scanner)
        res = tracker.track(f.ir, f.depth_mm)
    assert res.status == "found", res.reason
    assert np.linalg.norm(res.position_mm - _apex("left")) <= 1.5


# --------------------------------------------------------------- the scanner in the eye region
# The left camera sees the right eye past the scanner's side: with the tool near the left eye the
# scanner hides part or all of the right eye's opening (the renderer draws [sim.image]'s box, the
# tracker masks [tracking]'s copy: equal by default, as on a rig built to its CAD).


def _opening_px(cam, apex: np.ndarray) -> np.ndarray:
    """The true eye opening (≈ 28 × 10 mm around the apex) as an image polygon."""
    t = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    ring = apex + np.column_stack([np.zeros_like(t), 14 * np.cos(t), 5 * np.sin(t)])
    return cam.project(ring)[0]


def _covered_fraction(cam, renderer, poly: np.ndarray, tool_mm: np.ndarray) -> float:
    """The part of the polygon whose depth the scanner changes (by more than 20 mm)."""
    mask = np.zeros(cam.intrinsics.shape, np.uint8)
    cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
    inside = mask.astype(bool)
    bare = renderer.render(HEAD).depth_mm[inside].astype(float)
    hidden = renderer.render(HEAD, tool_mm).depth_mm[inside].astype(float)
    return float(np.mean(np.abs(hidden - bare) > 20))


def test_scanner_over_half_the_eye_region_is_masked_from_the_depth() -> None:
    """More than half of the opening is scanner: its median, hence the unmasked estimate, lands
    on the scanner (measured: 98 mm too near); the scanner's pixels masked by the tool position,
    the rest measure the eye's depth (measured: x within 0.1 mm; the visible part's centroid lies
    ≈ 7.5 mm beside the eye's, inside the opening)."""
    cam, renderer, _ = _setup("left")
    apex = _apex("right")
    tool = np.array([347.0, -20.5, 400.0])
    poly = _opening_px(cam, apex)
    assert 0.5 < _covered_fraction(cam, renderer, poly, tool) < 0.8
    depth = renderer.render(HEAD, tool).depth_mm
    bare = landmark_mean_mm(cam, depth, poly).position_mm
    assert bare is not None and bare[0] - apex[0] <= -10.0  # the defect: pulled to the scanner
    masked = landmark_mean_mm(cam, depth, poly, scanner_mm=SCANNER.bounds_mm(tool))
    assert masked.position_mm is not None and masked.scanner_pixels > 100
    err = masked.position_mm - apex
    assert abs(err[0]) <= 1.0  # the stand-off's axis
    assert abs(err[1]) <= 14.0 and abs(err[2]) <= 5.0  # on the opening, not beside it


def test_scanner_over_all_the_eye_region_is_not_measured() -> None:
    """Aligned on the left eye, the scanner hides all of the right eye's opening from the left
    camera: unmasked, its depth is taken for the eye's (measured: 107 mm too near); masked, the
    eye is not measured, and the tracker reports it lost, never a depth."""
    cam, renderer, _ = _setup("left")
    apex = _apex("right")
    tool = np.array([347.0, -32.5, 400.0])
    poly = _opening_px(cam, apex)
    assert _covered_fraction(cam, renderer, poly, tool) == 1.0
    depth = renderer.render(HEAD, tool).depth_mm
    bare = landmark_mean_mm(cam, depth, poly).position_mm
    assert bare is not None and bare[0] - apex[0] <= -10.0
    masked = landmark_mean_mm(cam, depth, poly, scanner_mm=SCANNER.bounds_mm(tool))
    assert masked.position_mm is None and masked.reason == "the scanner covers the eye"
    tracker = EyeTracker(cam, "right", scanner=SCANNER)
    for f in (renderer.render(HEAD), *(renderer.render(HEAD, tool) for _ in range(3))):
        res = tracker.track(f.ir, f.depth_mm, tool)
    assert res.status == "lost" and res.position_mm is None


def test_tracker_with_the_robot_feedback_never_takes_the_scanner_for_the_eye() -> None:
    """The tool between the eyes (a pose passed on the way across): on some frames the iris
    search settles on the scanner's dark edge and the landmarks around it are mostly scanner.
    Without the tool position those frames' estimates are the scanner's (measured: 95 mm too
    near, which clamps the stand-off); with it such frames report the eye lost, and the frames
    where the eye is found measure it within 1.5 mm. The emitter is off here: its dots brighten
    the housing's dark edge, and the defect then needs other poses to show."""
    cam, renderer, _ = _setup("left", ir_projector_contrast=0.0)
    apex = _apex("right")
    tool = np.array([350.0, -8.0, 400.0])
    bare_frame = renderer.render(HEAD)
    frames = [renderer.render(HEAD, tool) for _ in range(8)]
    runs = {}
    for name, tool_mm in (("no feedback", None), ("feedback", tool)):
        tracker = EyeTracker(cam, "right", scanner=SCANNER)
        tracker.track(bare_frame.ir, bare_frame.depth_mm, tool_mm)  # the face, before the scanner
        runs[name] = [tracker.track(f.ir, f.depth_mm, tool_mm) for f in frames]
    near = [
        r
        for r in runs["no feedback"]
        if r.position_mm is not None and r.position_mm[0] - apex[0] <= -10.0
    ]
    assert near  # the defect
    masked = runs["feedback"]
    assert any(r.reason == "the iris lies on the scanner" for r in masked)
    for r in masked:
        assert r.position_mm is None or np.linalg.norm(r.position_mm - apex) <= 1.5, r


@pytest.mark.parametrize("side", ["left", "right"])
def test_tracker_without_robot_feedback_works_as_before_with_the_scanner_far(side: str) -> None:
    """The scanner withdrawn (the recovery pose): with its geometry but no robot feedback yet, the
    tracker gives what it gave without a scanner model, and the feedback changes nothing."""
    cam, renderer, _ = _setup(side)
    tool = np.array(CFG.control.recovery_mm)
    frames = [renderer.render(HEAD + np.array([0.0, 2.0 * k, 1.0 * k]), tool) for k in range(3)]
    runs = {}
    for name, scanner, tool_mm in (
        ("plain", None, None),
        ("no feedback", SCANNER, None),
        ("feedback", SCANNER, tool),
    ):
        tracker = EyeTracker(cam, side, scanner=scanner)  # type: ignore[arg-type]
        runs[name] = [tracker.track(f.ir, f.depth_mm, tool_mm) for f in frames]
    for k, res in enumerate(runs["plain"]):
        head = HEAD + np.array([0.0, 2.0 * k, 1.0 * k])
        assert res.status == "found", res.reason
        assert np.linalg.norm(res.position_mm - _apex(side, head)) <= 1.5
        for name in ("no feedback", "feedback"):
            other = runs[name][k]
            assert other.status == "found" and np.array_equal(other.position_mm, res.position_mm)
            assert other.depth_pixels == res.depth_pixels


def test_scanner_volume_follows_the_tool() -> None:
    lo, hi = SCANNER.bounds_mm(np.array([300.0, 10.0, 400.0]))
    m = CFG.tracking.scanner_margin_mm
    assert np.allclose(lo, np.array([300.0, 10.0, 400.0]) + CFG.tracking.scanner_box_min_mm - m)
    assert np.allclose(hi, np.array([300.0, 10.0, 400.0]) + CFG.tracking.scanner_box_max_mm + m)
    tracker = EyeTracker(eye_camera(CFG, "left"), "left", scanner=SCANNER)
    assert tracker.scanner_bounds_mm(None) is None
    assert tracker.scanner_bounds_mm(np.array([np.nan, 0.0, 0.0])) is None
    assert EyeTracker(eye_camera(CFG, "left"), "left").scanner_bounds_mm(np.zeros(3)) is None


def test_lost_without_a_head() -> None:
    _, renderer, tracker = _setup("left")
    f = renderer.render(None)
    assert tracker.track(f.ir, f.depth_mm).status == "lost"


@pytest.mark.parametrize(
    "ir, depth",
    [
        (np.zeros((240, 424), np.uint8), np.zeros((240, 424), np.uint16)),  # wrong size
        (np.zeros((0, 0), np.uint8), np.zeros((0, 0), np.uint16)),  # empty
        (np.zeros((480, 848), np.uint8), np.zeros((480, 848), np.uint16)),  # black
        (np.zeros((480, 848), np.float32), np.zeros((480, 848), np.uint16)),  # wrong type
        (None, None),
    ],
)
def test_bad_frames_are_lost(ir: object, depth: object) -> None:
    _, _, tracker = _setup("left")
    res = tracker.track(ir, depth)  # type: ignore[arg-type]
    assert res.status == "lost" and res.position_mm is None and res.reason


def test_depth_noise_follows_intels_model() -> None:
    """On the flat wall the per-pixel depth RMS is subpixel · z² / (f · baseline)."""
    cam, renderer, _ = _setup("left", seed=5)
    cfg = image_config.default()
    a = renderer.render(None).depth_mm.astype(float)
    b = renderer.render(None).depth_mm.astype(float)
    sl = (slice(200, 280), slice(380, 470))
    z = float(np.median(a[sl]))
    rms = float(np.std(a[sl] - b[sl])) / np.sqrt(2)  # two independent frames
    model = cfg.depth_subpixel * z * z / (cam.intrinsics.fx_px * cfg.depth_baseline_mm)
    quant = 1 / np.sqrt(12)  # the 1 mm z16 step adds its own RMS
    assert rms == pytest.approx(np.hypot(model, quant), rel=0.2)


@pytest.mark.parametrize("z_mm", [400.0, 1000.0])
def test_a_flat_wall_has_the_configured_depth_noise_and_disparity_offset(z_mm: float) -> None:
    """A camera facing a flat wall at z: every pixel's depth has the RMS of Intel's model,
    subpixel · z² / (f · baseline) (§5 of rig-figures: 0.55 mm at 0.5 m), about the depth the
    unit's disparity offset δd gives, f·B·z / (f·B + z·δd). The z16 unit is set fine (0.05 mm)
    so that the 1 mm step does not hide the noise at 0.4 m."""
    import dataclasses

    from octbot.camera import Camera, Pose

    base = image_config.default()
    cfg = dataclasses.replace(base, wall_x_mm=200.0 + z_mm, depth_unit_mm=0.05)
    cam = eye_camera(CFG, "left")
    facing = Camera(cam.intrinsics, Pose.look_at((200.0, 0.0, 400.0), (300.0, 0.0, 400.0)))
    offset_px = 0.2
    r = EyeCameraRenderer(facing, cfg, np.random.default_rng(4), disparity_offset_px=offset_px)
    a = r.render(None).depth_mm.astype(float) * cfg.depth_unit_mm
    b = r.render(None).depth_mm.astype(float) * cfg.depth_unit_mm
    sl = (slice(100, 380), slice(150, 700))
    rms = float(np.std(a[sl] - b[sl])) / np.sqrt(2)  # two independent frames
    model = cfg.depth_subpixel * z_mm**2 / (cam.intrinsics.fx_px * cfg.depth_baseline_mm)
    assert rms == pytest.approx(model, rel=0.1)
    fb = cam.intrinsics.fx_px * cfg.depth_baseline_mm
    biased = fb * z_mm / (fb + z_mm * offset_px)
    assert float(np.mean(a[sl])) == pytest.approx(biased, abs=0.05 + 0.01 * model)
    assert z_mm - biased > 0.5 * z_mm**2 * offset_px / fb  # the offset is there, and a bias


def test_the_eye_camera_blurs_a_moving_head_over_its_exposure() -> None:
    """A head crossing the field at 200 mm/s through a 10 ms exposure (2 mm, ≈ 3.5 px at 0.38 m)
    smears the IR image along its motion; its depth stays the head's; a still head, or no
    exposure, is the instant's render. (The emitter is off: its dots stay where the projector
    puts them while the face slides under them, so they keep their own sharp detail.)"""
    import dataclasses

    cam, _, _ = _setup("left")
    # no sensor noise and no dots: the face's own texture's detail
    cfg = dataclasses.replace(image_config.default(), ir_noise_dn=0.0, ir_projector_contrast=0.0)
    seed = 8

    def renderer() -> EyeCameraRenderer:
        return EyeCameraRenderer(cam, cfg, np.random.default_rng(seed))

    def moving(tau: float) -> np.ndarray:
        return HEAD + np.array([0.0, 200.0, 0.0]) * tau

    still = renderer().render(HEAD)
    for frame in (
        renderer().render_exposure(lambda tau: HEAD, 0.0, 0.01),
        renderer().render_exposure(moving, 0.0, 0.0),
    ):
        assert np.array_equal(frame.ir, still.ir) and np.array_equal(frame.depth_mm, still.depth_mm)
    blurred = renderer().render_exposure(moving, 0.0, 0.01)
    apex = _apex("left")
    u, v = cam.project(apex[None])[0][0]
    win = (slice(int(v) - 20, int(v) + 20), slice(int(u) - 40, int(u) + 40))

    def sharpness(img: np.ndarray) -> float:  # the texture's fine detail along the rows
        return float(np.mean(np.diff(img[win].astype(float), 2, axis=1) ** 2))

    assert sharpness(blurred.ir) < 0.75 * sharpness(still.ir)  # (measured: 0.59)
    d_still = still.depth_mm[win].astype(float)
    d_blur = blurred.depth_mm[win].astype(float)
    assert abs(np.median(d_blur) - np.median(d_still)) <= 1.0


def test_the_projector_dots_sit_where_the_parallax_puts_them() -> None:
    """The emitter's dot pattern on a flat wall: moved from 0.4 to 0.5 m it shifts along the
    rows by f·b·(1/z₁ − 1/z₂) (the emitter b beside the left imager) and dims as 1/z²; with the
    emitter off there are no dots."""
    import dataclasses

    import cv2

    from octbot.camera import Camera, Pose

    cam = eye_camera(CFG, "left")
    facing = Camera(cam.intrinsics, Pose.look_at((200.0, 0.0, 400.0), (300.0, 0.0, 400.0)))
    base = dataclasses.replace(image_config.default(), ir_noise_dn=0.0)

    def dots(z_mm: float, contrast: float) -> tuple[np.ndarray, float]:
        cfg = dataclasses.replace(base, wall_x_mm=200.0 + z_mm, ir_projector_contrast=contrast)
        ir = EyeCameraRenderer(facing, cfg, np.random.default_rng(0)).render(None).ir
        img = ir[60:420, 200:700].astype(np.float32)
        high = img - cv2.GaussianBlur(img, (0, 0), 3.0)
        return high, float(np.std(high) / np.mean(img))

    near, c_near = dots(400.0, base.ir_projector_contrast)
    far, c_far = dots(500.0, base.ir_projector_contrast)
    (du, dv), _ = cv2.phaseCorrelate(near.astype(np.float64), far.astype(np.float64))
    # a dot sent along the projector's column u_p lands at u_p + f·b/z (the emitter at +b along
    # the image's x): farther, it moves back toward −u
    want = cam.intrinsics.fx_px * base.ir_projector_offset_mm * (1 / 500.0 - 1 / 400.0)
    assert abs(du - want) < 0.5 and abs(dv) < 0.5, (du, dv, want)  # ≈ −9.2 px
    # the dots' contrast falls as 1/z² (their irradiance), the wall's own light does not
    assert c_far / c_near == pytest.approx((400.0 / 500.0) ** 2, rel=0.15)
    _, c_off = dots(400.0, 0.0)
    assert c_off < 0.2 * c_near  # (measured: 0.12, the wall's own fine texture)


# ------------------------------------------------------------------ one face, both eyes; video mode
def _other(side: str) -> str:
    return "right" if side == "left" else "left"


@pytest.mark.parametrize("side", ["left", "right"])
def test_the_other_eye_is_found_in_the_designated_trackers_face(side: str) -> None:
    """The daemon tracks both eyes per camera with one face detection: the other eye's tracker
    searches the face the designated tracker used. On a first frame (no video-mode history) that
    is the face the other tracker would detect itself, so the estimate is the same; it is the
    other eye, not the designated one; no face given, no eye."""
    cam, renderer, tracker = _setup(side)
    other = EyeTracker(cam, _other(side))  # type: ignore[arg-type]
    alone = EyeTracker(cam, _other(side))  # type: ignore[arg-type]
    f = renderer.render(HEAD)
    res = tracker.track(f.ir, f.depth_mm)
    assert res.status == "found" and res.face_px is not None
    shared = other.track_in_face(f.ir, f.depth_mm, res.face_px)
    own = alone.track(f.ir, f.depth_mm)
    assert shared.status == "found" and own.status == "found", (shared.reason, own.reason)
    assert shared.face_px == own.face_px == res.face_px and shared.eye_px == own.eye_px
    assert np.array_equal(shared.position_mm, own.position_mm)
    # the other eye seen across the face: its iris is found less well (measured ≤ 1.3 mm here)
    assert np.linalg.norm(shared.position_mm - _apex(_other(side))) <= 2.0
    assert np.linalg.norm(shared.position_mm - _apex(side)) >= 50.0
    lost = other.track_in_face(f.ir, f.depth_mm, None)
    assert lost.status == "lost" and lost.reason == "no face" and lost.position_mm is None


def test_video_mode_searches_the_eye_near_the_last_and_falls_back_after_a_jump() -> None:
    """Along a slow drift the eye is found near the last eye box, its size within ±25 % of the
    last; a jump of the head beyond that window (70 mm, ≈ 2 eye boxes, beyond the
    `eye_track_pad` of 0.8 box widths) finds nothing there, and the search of the face's whole
    eye region finds the eye again."""
    _, renderer, tracker = _setup("left")
    tol = tracker.params.track_size_tolerance
    last = None
    for k in range(4):
        head = HEAD + np.array([0.0, 2.0 * k, 1.0 * k])
        f = renderer.render(head)
        res = tracker.track(f.ir, f.depth_mm)
        assert res.status == "found", res.reason
        assert np.linalg.norm(res.position_mm - _apex("left", head)) <= 1.5
        if last is not None:
            near = tracker.find_eye_near(f.ir, res.face_px, last)
            assert near == res.eye_px  # what the tracker took: the near search's eye
            assert (1 - tol) * last[2] <= res.eye_px[2] <= (1 + tol) * last[2] + 2
        last = res.eye_px
    head = HEAD + np.array([0.0, 6.0 + 70.0, 3.0])
    f = renderer.render(head)
    res = tracker.track(f.ir, f.depth_mm)
    assert res.status == "found", res.reason
    assert tracker.find_eye_near(f.ir, res.face_px, last) is None  # gone from the window
    assert np.linalg.norm(res.position_mm - _apex("left", head)) <= 1.5


def test_the_search_near_the_last_eye_never_takes_the_other_eye() -> None:
    """Were the last eye box the other eye's (a jump of an IPD between two frames), the search
    near it finds that eye, outside the designated eye's half of the face: it is refused."""
    cam, renderer, tracker = _setup("left")
    other = EyeTracker(cam, "right")
    f = renderer.render(HEAD)
    res = tracker.track(f.ir, f.depth_mm)
    wrong = other.track_in_face(f.ir, f.depth_mm, res.face_px)
    assert res.status == "found" and wrong.status == "found"

    def centre(box: tuple[int, int, int, int]) -> np.ndarray:
        return np.array([box[0] + box[2] / 2, box[1] + box[3] / 2])

    # the cascade does find that eye there (for the tracker whose eye it is)
    there = other.find_eye_near(f.ir, res.face_px, wrong.eye_px)
    assert there is not None and np.linalg.norm(centre(there) - centre(wrong.eye_px)) < 6
    assert tracker.find_eye_near(f.ir, res.face_px, wrong.eye_px) is None
    mine = tracker.find_eye_near(f.ir, res.face_px, res.eye_px)
    assert mine is not None and np.linalg.norm(centre(mine) - centre(res.eye_px)) < 6


def test_a_head_that_leaves_is_lost_on_its_first_frame_and_its_face_after_the_hold() -> None:
    """Tracked, then gone: no frame without the head reports an eye (the video-mode searches
    near the last face and eye find nothing); once the held face is spent it is "no face"."""
    _, renderer, tracker = _setup("left")
    f = renderer.render(HEAD)
    assert tracker.track(f.ir, f.depth_mm).status == "found"
    gone = renderer.render(None)
    reasons = [tracker.track(gone.ir, gone.depth_mm) for _ in range(12)]
    assert all(r.status == "lost" and r.position_mm is None for r in reasons)
    hold = tracker.params.occlusion_hold_frames
    assert [r.reason for r in reasons[:hold]] == ["eye not found"] * hold
    assert reasons[hold].reason == "no face"
