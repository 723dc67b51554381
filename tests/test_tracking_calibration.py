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
