"""`octbot bench eye`: the eye tracker on both rendered D415 frames (848 × 480 IR + depth) per
step, in video tracking mode, on one core; also the renderer's own rate."""

from __future__ import annotations

import time

import cv2
import numpy as np

from octbot import config
from octbot.sim.calibration_sim import eye_camera
from octbot.sim.render_eye import EyeCameraRenderer
from octbot.tracking.eye import EyeTracker


def run(pairs: int = 150, seed: int = 0) -> dict[str, float | str]:
    cv2.setNumThreads(1)
    cfg = config.load()
    icfg = cfg.sim.image
    rng = np.random.default_rng(seed)
    head = np.array(cfg.sim.head.position_mm)
    sides = ("left", "right")
    cams = {s: eye_camera(cfg, s, icfg) for s in sides}
    renderers = {s: EyeCameraRenderer(cams[s], icfg, rng) for s in sides}
    trackers = {s: EyeTracker(cams[s], s) for s in sides}  # type: ignore[arg-type]
    # 8 head positions along a slow drift, both cameras (pre-rendered)
    t0 = time.perf_counter()
    frames = [{s: renderers[s].render(head + np.array([0.0, 2.0 * k, 1.0 * k])) for s in sides}
              for k in range(8)]
    render_pairs_s = (time.perf_counter() - t0) / len(frames)
    found = 0
    t1 = time.perf_counter()
    for i in range(pairs):
        for s in sides:
            f = frames[i % len(frames)][s]
            found += trackers[s].track(f.ir, f.depth_mm).status == "found"
    total = time.perf_counter() - t1
    return {
        "bench": "eye",
        "fps": round(pairs / total, 1),  # pairs of frames (both cameras) per second
        "found_fraction": round(found / (2 * pairs), 3),
        "render_fps": round(1 / render_pairs_s, 1),
        "frame": "848x480",
    }
