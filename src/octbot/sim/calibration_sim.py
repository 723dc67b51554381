"""`octbot calibrate cameras` on the simulated rig: the rendered eye cameras image the ArUco
target carried by the simulated robot, and the tracker's calibration solves their poses."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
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
    """The `side` eye camera as the trackers know it: the calibrated pose (`[tracking]`
    eye_camera_*, what `octbot calibrate cameras` wrote) with the simulated D415's intrinsics."""
    image_cfg = image_cfg or cfg.sim.image
    pose = cfg.tracking.eye_camera_left if side == "left" else cfg.tracking.eye_camera_right
    k = Intrinsics.from_hfov(image_cfg.eye_width_px, image_cfg.eye_height_px,
                             cfg.sim.eye_camera.hfov_deg)
    return Camera(k, Pose.look_at(pose.position_mm, pose.look_at_mm))


def placed_eye_camera(cfg: Config, side: str, image_cfg: ImageSimConfig | None = None) -> Camera:
    """Where the simulated world places the `side` eye camera before the calibration error
    (`[sim.eye_camera.*]`)."""
    image_cfg = image_cfg or cfg.sim.image
    ec = cfg.sim.eye_camera
    pose = getattr(ec, side)
    k = Intrinsics.from_hfov(image_cfg.eye_width_px, image_cfg.eye_height_px, ec.hfov_deg)
    return Camera(k, Pose.look_at(pose.position_mm, pose.look_at_mm))


# The calibration error's random stream: its own seed sequence from sim.seed (not one of the
# world's streams, so that drawing it changes no other noise), one child per camera.
_CALIBRATION_STREAM = 0xCA1B


@dataclass(frozen=True)
class EyeCameraUnit:
    """A simulated D415 as it really is: its true pose (where the renderer puts it) and its depth
    calibration's disparity offset. The rig's trackers know only the configured pose
    (`eye_camera`: what `octbot calibrate cameras` wrote), which differs from the truth by the
    calibration error."""

    camera: Camera
    disparity_offset_px: float


def unit_rng(seed: int, side: str) -> np.random.Generator:
    return np.random.default_rng(
        np.random.SeedSequence([seed, _CALIBRATION_STREAM, 0 if side == "left" else 1])
    )


def true_eye_camera(cfg: Config, side: str, image_cfg: ImageSimConfig | None = None
                    ) -> EyeCameraUnit:
    """The `side` eye camera of the simulated world for sim.seed: its placement moved by a
    calibration error (each axis of the rotation and of the position normal with the configured
    SD, `[sim.image] eye_calibration_*`) and a disparity offset of the depth (SD
    `depth_disparity_offset_sd_px`), drawn from sim.seed: reproducible, and another seed is
    another rig. The rotation is about the camera's centre, in the robot frame."""
    image_cfg = image_cfg or cfg.sim.image
    nominal = placed_eye_camera(cfg, side, image_cfg)
    rng = unit_rng(cfg.sim.seed, side)
    rot_rad = rng.normal(size=3) * math.radians(image_cfg.eye_calibration_rotation_sd_deg)
    pos_mm = rng.normal(size=3) * image_cfg.eye_calibration_position_sd_mm
    disparity_px = float(rng.normal()) * image_cfg.depth_disparity_offset_sd_px
    r, _ = cv2.Rodrigues(rot_rad.reshape(3, 1))
    pose = Pose(r @ nominal.pose.rotation, nominal.pose.position_mm + pos_mm)
    return EyeCameraUnit(Camera(nominal.intrinsics, pose), disparity_px)


def target_from(image_cfg: ImageSimConfig) -> ArucoTarget:
    return ArucoTarget(image_cfg.aruco_dictionary, image_cfg.aruco_id, image_cfg.aruco_size_mm)


def calibrate_sim_cameras(
    cfg: Config, image_cfg: ImageSimConfig | None = None, seed: int = 0,
    true_cameras: dict[str, Camera] | None = None, positions_mm: list[Array] | None = None,
) -> dict[str, CameraCalibration]:
    """Calibrate both simulated eye cameras. `true_cameras` (default: the simulated world's,
    `true_eye_camera`: the configured poses moved by sim.seed's calibration error) are where the
    rendered cameras really are — a test can move them and check the recovery."""
    image_cfg = image_cfg or cfg.sim.image
    target = target_from(image_cfg)
    tex, _ = target.image()
    rng = np.random.default_rng(seed)
    centre = np.array(cfg.sim.head.position_mm) - np.array([140.0, 0.0, 0.0])
    positions = positions_mm or default_positions_mm(centre)
    out: dict[str, CameraCalibration] = {}
    for side in ("left", "right"):
        cam = (true_cameras or {}).get(side) or true_eye_camera(cfg, side, image_cfg).camera
        ec = cfg.sim.eye_camera
        renderer = EyeCameraRenderer(cam, image_cfg, rng, cfg.sim.head.ipd_mm,
                                     (ec.min_depth_mm, ec.max_depth_mm))

        def grab(p: Array, r: EyeCameraRenderer = renderer) -> np.ndarray:
            quad = TexturedQuad(tex, target.printed_corners_mm(p))
            return r.render(None, None, (quad,)).ir

        out[side] = calibrate_camera(cam.intrinsics, grab, positions, target)
    return out
