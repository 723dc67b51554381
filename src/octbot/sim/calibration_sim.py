"""`octbot calibrate cameras` on the simulated rig: the rendered eye cameras image the ArUco
target carried by the simulated robot, and the tracker's calibration solves their poses."""

from __future__ import annotations

import numpy as np

from octbot.camera import Array, Camera, Intrinsics, Pose
from octbot.config import Config
from octbot.sim.image_config import ImageSimConfig
from octbot.sim.render_eye import EyeCameraRenderer, TexturedQuad
from octbot.tracking.calibration import (
    ArucoTarget,
    CameraCalibration,
    calibrate_camera,
    default_positions_mm,
)


def eye_camera(cfg: Config, side: str, image_cfg: ImageSimConfig | None = None) -> Camera:
    """The configured pose of the `side` eye camera with the D415's intrinsics."""
    image_cfg = image_cfg or cfg.sim.image
    ec = cfg.sim.eye_camera
    pose = getattr(ec, side)
    k = Intrinsics.from_hfov(image_cfg.eye_width_px, image_cfg.eye_height_px, ec.hfov_deg)
    return Camera(k, Pose.look_at(pose.position_mm, pose.look_at_mm))


def target_from(image_cfg: ImageSimConfig) -> ArucoTarget:
    return ArucoTarget(image_cfg.aruco_dictionary, image_cfg.aruco_id, image_cfg.aruco_size_mm)


def calibrate_sim_cameras(
    cfg: Config, image_cfg: ImageSimConfig | None = None, seed: int = 0,
    true_cameras: dict[str, Camera] | None = None, positions_mm: list[Array] | None = None,
) -> dict[str, CameraCalibration]:
    """Calibrate both simulated eye cameras. `true_cameras` (default: the configured poses) are
    where the rendered cameras really are — a test can move them and check the recovery."""
    image_cfg = image_cfg or cfg.sim.image
    target = target_from(image_cfg)
    tex, _ = target.image()
    rng = np.random.default_rng(seed)
    centre = np.array(cfg.sim.head.position_mm) - np.array([140.0, 0.0, 0.0])
    positions = positions_mm or default_positions_mm(centre)
    out: dict[str, CameraCalibration] = {}
    for side in ("left", "right"):
        cam = (true_cameras or {}).get(side) or eye_camera(cfg, side, image_cfg)
        ec = cfg.sim.eye_camera
        renderer = EyeCameraRenderer(cam, image_cfg, rng, cfg.sim.head.ipd_mm,
                                     (ec.min_depth_mm, ec.max_depth_mm))

        def grab(p: Array, r: EyeCameraRenderer = renderer) -> np.ndarray:
            quad = TexturedQuad(tex, target.printed_corners_mm(p))
            return r.render(None, None, (quad,)).ir

        out[side] = calibrate_camera(cam.intrinsics, grab, positions, target)
    return out
