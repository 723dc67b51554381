"""The pupil cameras as the tracker knows them (`[tracking]`): pinhole models in the scanner frame
(focal point at the origin, +x along the optical axis away from the scanner). The inline camera
looks through the objective from the working distance, its field at the focal plane set by its
focal length; the offset camera sits beside the objective, aimed at the focal point."""

from __future__ import annotations

import numpy as np

from octbot.camera import Camera, Intrinsics, Pose
from octbot.config import TrackingConfig


def pupil_camera_models(t: TrackingConfig, working_distance_mm: float) -> tuple[Camera, Camera]:
    """(inline, offset) from the calibrated geometry."""
    wd = working_distance_mm
    w_in, h_in = t.pupil_inline_size_px
    f_in = 0.5 * w_in * wd / t.pupil_inline_half_field_y_mm
    inline = Camera(Intrinsics(w_in, h_in, f_in, f_in, (w_in - 1) / 2, (h_in - 1) / 2),
                    Pose.look_at((-wd, 0.0, 0.0), (0.0, 0.0, 0.0)))
    w_off, h_off = t.pupil_offset_size_px
    f_off = t.pupil_offset_focal_px
    pos = np.array([-wd, 0.0, 0.0]) + np.array(t.pupil_offset_position_mm)
    offset = Camera(Intrinsics(w_off, h_off, f_off, f_off, (w_off - 1) / 2, (h_off - 1) / 2),
                    Pose.look_at(pos, (0.0, 0.0, 0.0)))
    return inline, offset
