"""The pinhole camera model shared by the renderers (`sim/`) and the trackers (`tracking/`).

It sits at the bottom of the import graph (beside `state` and `config`) so that the simulated
cameras and the real-hardware trackers use one definition of intrinsics, pose, projection and
deprojection without `tracking/` importing `sim/`.

Camera frame: OpenCV's — +x right in the image, +y down, +z forward along the optical axis, mm.
A pose maps camera coordinates into a parent frame (the robot base frame for the eye cameras,
the scanner frame for the pupil cameras): p_parent = R @ p_cam + t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Intrinsics:
    """Pixel grid and focal lengths of an undistorted pinhole camera (pixel centres at integers)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_hfov(cls, width_px: int, height_px: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the centre, focal length from the horizontal field
        (Intel's convention for the D415: f = ½·width / tan(½·HFOV))."""
        f = 0.5 * width_px / math.tan(math.radians(hfov_deg) / 2)
        return cls(width_px, height_px, f, f, (width_px - 1) / 2, (height_px - 1) / 2)

    @property
    def K(self) -> Array:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of an image from this camera."""
        return (self.height_px, self.width_px)


@dataclass(frozen=True)
class Pose:
    """Rotation (columns: the camera's x, y, z axes in the parent frame) and position (mm)."""

    rotation: Array
    position_mm: Array

    @classmethod
    def look_at(
        cls, position_mm: Array | tuple[float, ...], target_mm: Array | tuple[float, ...],
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> Pose:
        """A camera at `position_mm` aimed at `target_mm` with no roll about its axis: image
        rows stay horizontal (the convention of `SimEyeCamera` and of the config's poses)."""
        p = np.asarray(position_mm, dtype=float)
        fwd = np.asarray(target_mm, dtype=float) - p
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(up, dtype=float))
        n = np.linalg.norm(right)
        if n < 1e-9:
            raise ValueError("a camera cannot look along its up vector")
        right /= n
        down = np.cross(fwd, right)
        return cls(np.column_stack([right, down, fwd]), p)

    @property
    def forward(self) -> Array:
        return self.rotation[:, 2].copy()

    def to_camera(self, points: Array) -> Array:
        """Parent-frame points (..., 3) into camera coordinates."""
        return (np.asarray(points, dtype=float) - self.position_mm) @ self.rotation

    def to_parent(self, points: Array) -> Array:
        """Camera-frame points (..., 3) into the parent frame."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.position_mm

    def translated(self, offset_mm: Array) -> Pose:
        return Pose(self.rotation, self.position_mm + np.asarray(offset_mm, dtype=float))


@dataclass(frozen=True)
class Camera:
    intrinsics: Intrinsics
    pose: Pose

    def project(self, points: Array) -> tuple[Array, Array]:
        """Parent-frame points (N, 3) → pixel coordinates (N, 2) and depth z along the axis (N,).
        Points behind the camera get NaN pixels."""
        pc = self.pose.to_camera(np.atleast_2d(points))
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.intrinsics.fx_px * pc[:, 0] / z + self.intrinsics.cx_px
            v = self.intrinsics.fy_px * pc[:, 1] / z + self.intrinsics.cy_px
        uv = np.column_stack([u, v])
        uv[z <= 0] = np.nan
        return uv, z

    def rays(self, uv: Array) -> Array:
        """Pixel coordinates (N, 2) → ray directions in the parent frame, scaled so that the
        camera-frame z component is 1 (a point at depth z is `position + z · ray`)."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        k = self.intrinsics
        d = np.column_stack(
            [(uv[:, 0] - k.cx_px) / k.fx_px, (uv[:, 1] - k.cy_px) / k.fy_px, np.ones(len(uv))]
        )
        return d @ self.pose.rotation.T

    def deproject(self, uv: Array, z_mm: Array) -> Array:
        """Pixels with their depth along the axis (z16 convention) → parent-frame points."""
        return self.pose.position_mm + self.rays(uv) * np.asarray(z_mm, dtype=float)[:, None]
