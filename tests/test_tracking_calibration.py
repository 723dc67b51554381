"""ArUco calibration of the eye cameras recovers a known pose."""

from __future__ import annotations

import numpy as np

from octbot import config
from octbot.camera import Camera, Pose
from octbot.sim.calibration_sim import calibrate_sim_cameras, eye_camera
from octbot.tracking.calibration import pose_error, solve_pose

CFG = config.load()


def test_calibration_recovers_a_known_pose() -> None:
    truth = {}
    for side, dp, dl in (("left", [4.0, -3.0, 2.0], [0.0, 12.0, -8.0]),
                         ("right", [-3.0, 5.0, -4.0], [6.0, -10.0, 9.0])):
        c = eye_camera(CFG, side)
        look = np.array(getattr(CFG.sim.eye_camera, side).look_at_mm) + dl
        truth[side] = Camera(c.intrinsics, Pose.look_at(c.pose.position_mm + dp, look))
    result = calibrate_sim_cameras(CFG, true_cameras=truth, seed=3)
    for side, est in result.items():
        pos_err, rot_err = pose_error(est, truth[side])
        assert pos_err <= 1.0 and rot_err <= 0.5, (side, pos_err, rot_err)
        assert est.views >= 6 and est.rms_px < 1.0
        # and it differs from the configured pose it was not told about: the test can fail
        assert pose_error(est, eye_camera(CFG, side))[0] > 3.0


def test_solve_pose_is_exact_on_synthetic_points() -> None:
    cam = eye_camera(CFG, "left")
    rng = np.random.default_rng(2)
    pts = rng.uniform([280, -80, 330], [360, 80, 470], size=(24, 3))
    uv, _ = cam.project(pts)
    est = solve_pose(cam.intrinsics, pts, uv)
    pos_err, rot_err = pose_error(est, cam)
    assert pos_err < 1e-3 and rot_err < 1e-3 and abs(est.roll_deg) < 1e-3


# ------------------------------------------------------------ the calibration error of the rig
def test_the_calibration_error_is_drawn_per_seed_and_reproducible() -> None:
    from octbot.sim.calibration_sim import true_eye_camera

    ic = CFG.sim.image
    seeds = [config.replace(CFG, sim={"seed": s}) for s in (1, 2)]
    for side in ("left", "right"):
        nominal = eye_camera(CFG, side)
        a, again = true_eye_camera(seeds[0], side), true_eye_camera(seeds[0], side)
        b = true_eye_camera(seeds[1], side)
        assert np.array_equal(a.camera.pose.rotation, again.camera.pose.rotation)
        assert np.array_equal(a.camera.pose.position_mm, again.camera.pose.position_mm)
        assert a.disparity_offset_px == again.disparity_offset_px
        assert not np.allclose(a.camera.pose.position_mm, b.camera.pose.position_mm)
        assert a.disparity_offset_px != b.disparity_offset_px
        # of the configured size: within 4 SD per axis (3-D: √3 ·), and not nothing
        for unit in (a, b):
            cal = type("Cal", (), {})()
            cal.position_mm, cal.rotation = nominal.pose.position_mm, nominal.pose.rotation
            dp, dr = pose_error(cal, unit.camera)  # type: ignore[arg-type]
            assert 0.0 < dp <= 4 * np.sqrt(3) * ic.eye_calibration_position_sd_mm
            assert 0.0 < dr <= 4 * np.sqrt(3) * ic.eye_calibration_rotation_sd_deg
            assert abs(unit.disparity_offset_px) <= 4 * ic.depth_disparity_offset_sd_px
    # without an error the world's camera is the configured one
    exact = config.replace(CFG, sim={"image": {"eye_calibration_position_sd_mm": 0.0,
                                               "eye_calibration_rotation_sd_deg": 0.0}})
    unit = true_eye_camera(exact, "left")
    assert np.allclose(unit.camera.pose.position_mm, eye_camera(CFG, "left").pose.position_mm)
    assert np.allclose(unit.camera.pose.rotation, eye_camera(CFG, "left").pose.rotation)


def test_the_tracker_sees_the_world_through_its_calibrated_pose() -> None:
    """The renderer draws the eye from the true camera, the tracker deprojects with the
    configured one: the estimate moves by the calibration error, as the geometry predicts, and
    another seed moves it elsewhere (errors inflated so the effect stands above the tracker's)."""
    from octbot.clock import LoopClock
    from octbot.sim.calibration_sim import true_eye_camera
    from octbot.sim.rendered_cameras import RenderedEyeCamera
    from octbot.sim.world import SimWorld
    from octbot.tracking.camera_tasks import EyeCameraTask, eye_camera_pose

    big = {"eye_calibration_position_sd_mm": 2.0, "eye_calibration_rotation_sd_deg": 0.5,
           "depth_disparity_offset_sd_px": 0.0}
    head = np.array(CFG.sim.head.position_mm)
    apex = head + np.array([0.0, -CFG.sim.head.ipd_mm / 2, 0.0])
    est = {}
    for seed in (1, 2):
        cfg = config.replace(CFG, sim={"seed": seed, "image": big})
        c = LoopClock()
        cam = EyeCameraTask(RenderedEyeCamera(SimWorld(cfg), c, "left", 2),
                            eye_camera_pose(cfg, "left"), "left", cfg, c)
        cam.renderer = cam.camera.renderer
        unit = true_eye_camera(cfg, "left")
        assert np.array_equal(cam.renderer.camera.pose.rotation, unit.camera.pose.rotation)
        configured = eye_camera(cfg, "left").pose  # what the tracker knows
        assert np.array_equal(cam.tracker.camera.pose.rotation, configured.rotation)
        assert np.array_equal(cam.tracker.camera.pose.position_mm, configured.position_mm)
        for _ in range(3):  # the tracker's video mode settles on the face
            f = cam.renderer.render(head)
            res = cam.tracker.track(f.ir, f.depth_mm)
        assert res.status == "found", res.reason
        # what a perfect tracker reports: the true camera's view deprojected by the configured pose
        predicted = cam.tracker.camera.pose.to_parent(unit.camera.pose.to_camera(apex))
        est[seed] = res.position_mm
        assert np.linalg.norm(res.position_mm - predicted) < 1.0
        assert np.linalg.norm(res.position_mm - apex) > 1.0  # the error shows
    assert np.linalg.norm(est[1] - est[2]) > 1.0
