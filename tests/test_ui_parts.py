"""The console's pure parts: the IRB 120 sketch's IK, image rendering, plot histories, the
loopback test that guards control, and the status banner."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from octbot.state import ControlStatus, vec
from octbot.ui import imaging, robot_model
from octbot.ui.commands import is_loopback
from octbot.ui.history import PlotHistory, Ring
from octbot.ui.panels import health_html, status_html
from octbot.ui.snapshot import DeviceRow, Snapshot


def _corners(cfg):  # type: ignore[no-untyped-def]
    lo, hi = cfg.safety.workspace_min_mm, cfg.safety.workspace_max_mm
    return [np.array(c, float) for c in itertools.product(*zip(lo, hi, strict=True))]


def test_ik_keeps_the_link_lengths_and_reaches_the_wrist_over_the_workspace(cfg) -> None:  # type: ignore[no-untyped-def]
    targets = [*_corners(cfg), np.array(cfg.control.recovery_mm, float)]
    for tool in targets:
        p = robot_model.arm_points_mm(tool)
        assert np.linalg.norm(p["elbow"] - p["shoulder"]) == pytest.approx(270.0, abs=1e-6)
        assert np.linalg.norm(p["forearm"] - p["elbow"]) == pytest.approx(70.0, abs=1e-6)
        assert np.linalg.norm(p["wrist"] - p["forearm"]) == pytest.approx(302.0, abs=1e-6)
        # every workspace pose is reachable: the wrist lands exactly where the tool needs it
        np.testing.assert_allclose(p["wrist"], robot_model.wrist_centre_mm(tool), atol=1e-6)
        assert p["elbow"][2] > p["shoulder"][2]  # elbow up, clear of the table
        # the wrist stays in front of axis 1 (no flip of the base as the scanner moves)
        assert p["wrist"][0] > 100.0


def test_an_unreachable_target_is_drawn_stretched_not_broken() -> None:
    p = robot_model.arm_points_mm(np.array((2000.0, 0.0, 400.0)))
    assert all(np.all(np.isfinite(v)) for v in p.values())
    reach = np.linalg.norm(p["wrist"] - p["shoulder"])
    assert reach == pytest.approx(270.0 + math.hypot(70.0, 302.0), abs=1e-3)


def test_links_are_posed_with_orthonormal_rotations(cfg) -> None:  # type: ignore[no-untyped-def]
    for link in robot_model.links(np.array(cfg.control.recovery_mm, float)):
        r = link.rotation
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)
        assert all(s > 0 for s in link.size_mm)


def test_contrast_lut_maps_the_display_window_onto_0_255() -> None:
    same = imaging.contrast_lut((-25.0, 45.0), (-25.0, 45.0))
    np.testing.assert_array_equal(same, np.arange(256))
    narrow = imaging.contrast_lut((-25.0, 45.0), (0.0, 20.0))
    db = -25.0 + np.arange(256) * 70.0 / 255
    assert np.all(narrow[db <= 0.0] == 0) and np.all(narrow[db >= 20.0] == 255)
    assert np.all(np.diff(narrow.astype(int)) >= 0)


def test_a_bscan_renders_at_its_true_aspect_with_scale_bars() -> None:
    img = np.full((1376, 512), 10, np.uint8)
    out = imaging.render_gray(img, 12.0, 7.4, (-25.0, 45.0), (-25.0, 45.0), "raster #1")
    assert out.shape == (296, 480, 3) and out.dtype == np.uint8
    bar = np.all(out == imaging.BAR_COLOUR, axis=2)
    # the lateral bar: 2 mm of 12 mm at 480 px = 80 px, in the bottom rows
    assert bar[-13:-10].sum(axis=1).max() >= 80
    # the depth bar: 2 mm of 7.4 mm at 296 px = 80 px, in the left columns
    assert bar[:, 10:13].sum(axis=0).max() >= 80


def test_the_placeholder_says_what_is_missing() -> None:
    out = imaging.placeholder("no B-scan yet", 12.0, 7.4)
    assert out.shape == (296, 480, 3)
    assert out.std() > 0  # text was drawn on the dark frame


def test_ring_keeps_order_and_window() -> None:
    r = Ring(5, 1)
    for i in range(8):
        r.add(float(i), (float(i) * 10,))
    t, v = r.ordered()
    np.testing.assert_array_equal(t, [3, 4, 5, 6, 7])
    t, v = r.window(now_s=7.0, window_s=2.5, max_points=100)
    np.testing.assert_array_equal(t, [-2, -1, 0])
    np.testing.assert_array_equal(v[:, 0], [50, 60, 70])


def _status(t: float, state: str, err: np.ndarray | None) -> ControlStatus:
    return ControlStatus(
        t, state, "pupil", True, False, None, vec(0, 0, 0), (0.0, 0.0), 75.0, err, 0, 0
    )


def test_plot_history_leaves_out_cycles_without_an_error() -> None:
    h = PlotHistory()
    h.add_control([_status(0.0, "Recovery", None), _status(0.004, "TrackEye", vec(0.5, 3.0, 4.0))])
    t, e = h.error.window(0.004, 10.0, 500)
    np.testing.assert_allclose(t, [0.0])
    np.testing.assert_allclose(e, [[5.0, 0.5]])  # lateral = |(y, z)|, axial = x


@pytest.mark.parametrize(
    ("address", "local"),
    [
        ("127.0.0.1", True),
        ("127.3.2.1", True),
        ("::1", True),
        ("::ffff:127.0.0.1", True),
        ("192.168.1.20", False),
        ("10.0.0.1", False),
        ("::ffff:10.0.0.1", False),
        ("", False),
        (None, False),
        ("not-an-address", False),
    ],
)
def test_loopback(address: str | None, local: bool) -> None:
    assert is_loopback(address) is local


def _snapshot(**kw) -> Snapshot:  # type: ignore[no-untyped-def]
    base = dict(
        t_s=10.0,
        control=_status(10.0, "TrackPupil", vec(0, 0, 0)),
        control_new=[],
        control_seq=1,
        robot=None,
        eye_left=None,
        eye_right=None,
        pupil=None,
        galvo=None,
        stage=None,
        bscan=None,
        volume=None,
        devices=[
            DeviceRow("robot", 100, 0, 9.996, "up", None, 0.0),
            DeviceRow("galvo", 0, 2, None, "down", "DeviceFault: cable <cut>", None),
        ],
        faults_new=[],
        faults_seen=0,
        interventions=[(9.5, "speed clamped")],
        cycles=2500,
        missed=3,
        armed=True,
        estop=False,
        mode="pupil",
        truth=None,
    )
    base.update(kw)
    return Snapshot(**base)  # type: ignore[arg-type]


def test_status_banner_colours_state_mode_and_estop() -> None:
    html = status_html(_snapshot())
    assert "TrackPupil" in html and "#1e9e3c" in html and "mode pupil" in html
    stopped = status_html(_snapshot(estop=True, armed=False))
    assert "EMERGENCY STOP" in stopped and "#c62828" in stopped


def test_health_table_lists_devices_and_escapes_their_errors() -> None:
    html = health_html(_snapshot(), {"robot": 250.0})
    assert "250.0" in html and "3 overruns" in html and "speed clamped" in html
    assert "&lt;cut&gt;" in html and "<cut>" not in html


def test_health_shows_a_cameras_dropped_and_late_frames() -> None:
    import dataclasses

    snap = _snapshot()
    cam = DeviceRow("eye_camera_left", 50, 0, 9.9, "up", None, 0.05, dropped=7, late=2)
    html = health_html(dataclasses.replace(snap, devices=[*snap.devices, cam]), {})
    assert "7 frames dropped, 2 late" in html
    assert "frames dropped" not in health_html(snap, {})  # devices without frames: errors only


def test_health_shows_planner_fallbacks_and_a_held_approach() -> None:
    import dataclasses

    status = dataclasses.replace(
        _status(10.0, "TrackPupil", vec(0, 0, 0)),
        planner_errors=4,
        hold="stand-off estimates disagree: pupil cameras 440.0 mm, eye cameras <433.0> mm",
    )
    html = health_html(_snapshot(control=status), {})
    assert "4 planner fallbacks" in html
    assert "approach held" in html and "&lt;433.0&gt;" in html
    assert "approach held" not in health_html(_snapshot(), {})
