"""The step's record next to its metrics.json (step_trace.npz), for plots that put several runs
side by side (the report's Fig. 8: every mode's step response on one plot)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def save_step_trace(path: Path, data: dict[str, Any]) -> None:
    """Time from the step onset (ms); along the step's axis (mm): the true pupil, the robot, the
    scan centre (robot + galvo offset); and the lateral error's size (the y–z distance, mm)."""
    w, t_on, axis = data["window"], data["t_on"], data["axis"]
    robot = w["robot_mm"][:, axis]
    np.savez_compressed(
        path,
        t_ms=(w["t_s"] - t_on) * 1e3,
        pupil_mm=w["pupil_mm"][:, axis],
        robot_mm=robot,
        scan_mm=robot + w["galvo_mm"][:, axis - 1],
        lateral_error_mm=np.hypot(w["lateral_mm"][:, 0], w["lateral_mm"][:, 1]),
    )
