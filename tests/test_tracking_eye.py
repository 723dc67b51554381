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
from octbot.tracking.eye import EyeTracker, EyeTrackerParams, iris_centre_px, landmark_mean_mm

CFG = config.load()
HEAD = np.array(CFG.sim.head.position_mm)
HALF_IPD = CFG.sim.head.ipd_mm / 2


def _setup(side: str, seed: int = 1):
    cam = eye_camera(CFG, side)
    renderer = EyeCameraRenderer(cam, image_config.default(), np.random.default_rng(seed))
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
    pos, n = landmark_mean_mm(cam, frame.depth_mm, poly)
    assert pos is not None and n > 200
    assert np.linalg.norm(pos - apex) <= 1.0
    # and a wrong pose puts it elsewhere: the test can fail
    moved = eye_camera(CFG, side)
    moved = type(moved)(moved.intrinsics, moved.pose.translated(np.array([5.0, 0, 0])))
    wrong, _ = landmark_mean_mm(moved, frame.depth_mm, poly)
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
