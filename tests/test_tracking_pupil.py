"""Pupil tracker: the paper's inline detector, the offset line search, triangulation, lost/far."""

from __future__ import annotations

import numpy as np
import pytest

from octbot.camera import Camera, Pose
from octbot.sim import image_config
from octbot.sim.render_pupil import EyeAppearance, PupilCameraRenderer, eye_geometry, pupil_cameras
from octbot.tracking.pupil import PupilTracker, detect_pupil, triangulate

ICFG = image_config.default()
INLINE, OFFSET = pupil_cameras(93.0, 12.0, ICFG)
APEX0 = np.array([-3.0, 0.0, 0.0])  # the pupil at the focal point


def _renderers(seed: int = 0):
    rng = np.random.default_rng(seed)
    r_in = PupilCameraRenderer(INLINE, ICFG, rng, ICFG.inline_aperture_mm, 93.0)
    r_off = PupilCameraRenderer(OFFSET, ICFG, rng, ICFG.offset_aperture_mm,
                                float(np.linalg.norm(OFFSET.pose.position_mm)))
    return r_in, r_off


def _track(apex: np.ndarray, look: EyeAppearance | None = None, seed: int = 0,
           expected: np.ndarray | None = None):
    look = look or EyeAppearance()
    r_in, r_off = _renderers(seed)
    tr = PupilTracker(INLINE, OFFSET)
    tr.update_inline(0.0, r_in.render([apex], [look]))
    tr.update_offset(0.001, r_off.render([apex], [look]))
    return tr.update_inline(0.004, r_in.render([apex], [look]), expected)


@pytest.mark.parametrize("apex", [[-3.0, 0.0, 0.0], [-1.0, 3.0, 2.0], [-5.0, -4.0, -1.5],
                                  [0.0, 6.0, -3.0]])
def test_pupil_centre_on_renders(apex: list[float]) -> None:
    r_in, _ = _renderers(seed=int(abs(apex[1]) * 10))
    a = np.array(apex)
    truth = INLINE.project(eye_geometry(a, EyeAppearance(), ICFG, 3.0, 93.0).pupil_mm[None])[0][0]
    det = detect_pupil(r_in.render([a]), 2790.0 / 93.0)
    assert det is not None
    assert np.hypot(*(np.array(det.centre_px) - truth)) <= 0.5


def test_triangulation_is_exact_on_synthetic_points() -> None:
    rng = np.random.default_rng(4)
    pts = rng.uniform([-8, -10, -8], [8, 10, 8], size=(50, 3))
    uv_a, _ = INLINE.project(pts)
    uv_b, _ = OFFSET.project(pts)
    for p, a, b in zip(pts, uv_a, uv_b, strict=True):
        assert np.linalg.norm(triangulate(INLINE, tuple(a), OFFSET, tuple(b)) - p) < 1e-6
    # a pixel off in the offset camera moves the point along the inline ray: the test can fail
    q = triangulate(INLINE, tuple(uv_a[0]), OFFSET, (uv_b[0][0], uv_b[0][1] + 1.0))
    assert np.linalg.norm(q - pts[0]) > 0.02


def test_parallel_rays_are_refused() -> None:
    twin = Camera(INLINE.intrinsics, INLINE.pose.translated(np.array([0.0, 10.0, 0.0])))
    with pytest.raises(ValueError):
        triangulate(INLINE, (360.0, 270.0), twin, (360.0, 270.0))


@pytest.mark.parametrize("d", [[0.0, 0.0, 0.0], [2.0, 1.0, -1.0], [-4.0, -2.0, 2.0]])
def test_stereo_position_on_renders(d: list[float]) -> None:
    apex = APEX0 + np.array(d)
    res = _track(apex)
    truth = eye_geometry(apex, EyeAppearance(), ICFG, 3.0, 93.0).pupil_mm
    assert res.status == "found", res.reason
    err = res.position_mm - truth
    assert np.hypot(err[1], err[2]) < 0.03 and abs(err[0]) < 0.15


def test_blink_is_lost() -> None:
    res = _track(APEX0, EyeAppearance(closure=1.0))
    assert res.status == "lost"


def test_look_away_is_lost() -> None:
    assert _track(APEX0, EyeAppearance(yaw_deg=55.0)).status == "lost"
    assert _track(APEX0, EyeAppearance(pitch_deg=40.0)).status == "lost"  # under the upper lid


def test_the_other_eye_is_far() -> None:
    """The scanner over the right eye while the eye trackers put the target (left) eye 63 mm
    away: the pupil is found but flagged far."""
    expected_left = np.array([0.0, -63.0, 0.0])
    res = _track(APEX0, expected=expected_left)
    assert res.status == "far" and res.position_mm is not None
    assert _track(APEX0, expected=np.zeros(3)).status == "found"


def test_zero_order_hold_and_stale_depth() -> None:
    r_in, r_off = _renderers()
    tr = PupilTracker(INLINE, OFFSET)
    img = r_in.render([APEX0])
    assert tr.update_inline(0.0, img).reason == "no depth"  # no offset frame yet
    tr.update_offset(0.0, r_off.render([APEX0]))
    assert tr.update_inline(0.004, img).status == "found"  # held depth
    assert tr.update_inline(0.2, img).status == "lost"  # the held depth went stale


@pytest.mark.parametrize(
    "img",
    [np.zeros((270, 360), np.uint8), np.zeros((0, 0), np.uint8), np.zeros((540, 720), np.uint8),
     np.full((540, 720), 128, np.uint16), None],
)
def test_bad_frames_are_lost(img: object) -> None:
    tr = PupilTracker(INLINE, OFFSET)
    assert tr.update_inline(0.0, img).status == "lost"  # type: ignore[arg-type]
    assert tr.update_offset(0.0, img) is None  # type: ignore[arg-type]


def test_no_eye_in_view_is_lost() -> None:
    r_in, _ = _renderers()
    tr = PupilTracker(INLINE, OFFSET)
    assert tr.update_inline(0.0, r_in.render([np.array([-3.0, 40.0, 0.0])])).status == "lost"
    assert tr.update_inline(0.0, r_in.render([])).status == "lost"


def test_inline_camera_is_co_registered_with_the_scan() -> None:
    """The focal point is the inline image's centre; ±12 mm spans the frame's width."""
    uv, z = INLINE.project(np.array([[0.0, 0.0, 0.0], [0.0, -12.0, 0.0]]))
    assert np.allclose(uv[0], [359.5, 269.5]) and z[0] == pytest.approx(93.0)
    assert uv[1][0] == pytest.approx(359.5 + 360.0)
    assert Pose.look_at((0, 0, 0), (1, 0, 0)).rotation[:, 0] @ [0, -1, 0] == pytest.approx(1.0)
