"""Eye-camera calibration (paper §III-A): an ArUco target on the end effector is posed at several
robot positions; in each camera the marker's four corners are detected (cv2.aruco, sub-pixel
corner refinement) and, since the robot knows where the target is, every corner is a known point
of the robot frame. One PnP solve over all views (SQPnP, then Levenberg–Marquardt refinement)
gives the camera's pose in the robot frame directly.

The target's geometry: a square marker of side `size_mm` whose centre is `offset_mm` from the
tool point, facing the cameras (−x), its image right along robot −y and its image down along −z —
how it looks from the robot's side, like the patient's face.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from octbot.camera import Array, Camera, Intrinsics, Pose


@dataclass(frozen=True)
class ArucoTarget:
    dictionary: str = "DICT_4X4_50"
    marker_id: int = 7
    size_mm: float = 80.0
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def corners_mm(self, tool_mm: Array) -> Array:
        """The marker's corners (robot frame) in ArUco's order: top-left, top-right,
        bottom-right, bottom-left."""
        c = np.asarray(tool_mm, float) + np.asarray(self.offset_mm)
        h = self.size_mm / 2
        return c + np.array([[0, h, h], [0, -h, h], [0, -h, -h], [0, h, -h]], dtype=float)

    def image(self, px_per_cell: int = 24) -> tuple[NDArray[np.uint8], float]:
        """The printed target: the marker with a one-cell white margin, and the margin's
        fraction of the printed side (the texture spans size · (1 + 2 · margin))."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        cells = d.markerSize + 2  # marker bits + its black border
        marker = cv2.aruco.generateImageMarker(d, self.marker_id, cells * px_per_cell)
        pad = px_per_cell
        return cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255), (
            1 / cells
        )

    def printed_corners_mm(self, tool_mm: Array) -> Array:
        """Corners of the printed square (marker + margin), for rendering it."""
        _, margin = self.image()
        c = np.asarray(tool_mm, float) + np.asarray(self.offset_mm)
        h = self.size_mm / 2 * (1 + 2 * margin)
        return c + np.array([[0, h, h], [0, -h, h], [0, -h, -h], [0, h, -h]], dtype=float)


@dataclass(frozen=True)
class CameraCalibration:
    """A camera's pose in the robot frame, as the config wants it, and the fit's quality."""

    position_mm: tuple[float, float, float]
    look_at_mm: tuple[float, float, float]
    rotation: Array  # columns: the camera's x (right), y (down), z (forward) in the robot frame
    roll_deg: float  # rotation about the axis away from "rows horizontal" (the config assumes 0)
    rms_px: float
    views: int


def detect_marker(grey: NDArray[np.uint8], target: ArucoTarget) -> Array | None:
    """The target's four corners (pixels, ArUco order) refined to sub-pixel, or None."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, target.dictionary))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(d, params)
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return None
    for c, i in zip(corners, ids.ravel(), strict=True):
        if int(i) == target.marker_id:
            return c.reshape(4, 2).astype(np.float64)
    return None


def solve_pose(intrinsics: Intrinsics, points_mm: Array, pixels: Array,
               look_distance_mm: float = 350.0) -> CameraCalibration:
    """Camera pose in the robot frame from robot-frame points and their pixels."""
    obj = np.ascontiguousarray(points_mm, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    if len(obj) < 6:
        raise ValueError(f"calibration needs at least two marker views, got {len(obj) // 4}")
    k = intrinsics.K
    dist = np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(obj, img, k, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise ValueError("the marker views do not determine the camera's pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, k, dist, rvec, tvec)
    r_wc, _ = cv2.Rodrigues(rvec)  # robot → camera
    rot = r_wc.T  # camera → robot: columns are the camera's axes
    pos = (-rot @ tvec).ravel()
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=2))))
    fwd = rot[:, 2]
    look = pos + look_distance_mm * fwd
    # roll: the angle between the camera's x axis and the horizontal right of a level camera
    level = Pose.look_at(pos, look).rotation
    roll = math.degrees(math.atan2(float(rot[:, 0] @ level[:, 1]), float(rot[:, 0] @ level[:, 0])))
    return CameraCalibration(tuple(pos), tuple(look), rot, roll, rms, len(obj) // 4)


def default_positions_mm(centre_mm: Sequence[float] = (300.0, 0.0, 400.0)) -> list[Array]:
    """A 3 × 3 × 2 grid of target positions (±60 mm lateral, ±50 mm vertical, 2 depths 80 mm
    apart) around the workspace's centre: depth and lateral spread make the pose well posed."""
    c = np.asarray(centre_mm, float)
    return [c + np.array([dx, dy, dz]) for dx in (-40.0, 40.0) for dy in (-60.0, 0.0, 60.0)
            for dz in (-50.0, 0.0, 50.0)]


def calibrate_camera(
    intrinsics: Intrinsics, grab: Callable[[Array], NDArray[np.uint8] | None],
    positions_mm: Sequence[Array], target: ArucoTarget = ArucoTarget(),
) -> CameraCalibration:
    """Move the target to each position (`grab(position)` moves the robot there and returns
    the camera's IR frame), detect it, and solve the camera's pose. Views where the marker is
    not found are skipped."""
    pts, pix = [], []
    for p in positions_mm:
        frame = grab(np.asarray(p, float))
        if frame is None:
            continue
        c = detect_marker(frame, target)
        if c is None:
            continue
        pts.append(target.corners_mm(p))
        pix.append(c)
    if len(pts) < 2:
        raise ValueError(f"the marker was found in {len(pts)} of {len(positions_mm)} views")
    return solve_pose(intrinsics, np.concatenate(pts), np.concatenate(pix))


def pose_error(est: CameraCalibration, truth: Camera) -> tuple[float, float]:
    """(position error mm, rotation error deg) against a known camera."""
    dp = float(np.linalg.norm(np.asarray(est.position_mm) - truth.pose.position_mm))
    r = est.rotation.T @ truth.pose.rotation
    ang = math.degrees(math.acos(float(np.clip((np.trace(r) - 1) / 2, -1, 1))))
    return dp, ang
