"""`octbot bench pupil`: the inline pupil detector's throughput and latency on rendered 720 × 540
frames, on one core (OpenCV's own threads off), plus the offset line search's time."""

from __future__ import annotations

import time

import cv2
import numpy as np

from octbot.sim import image_config
from octbot.sim.render_pupil import EyeAppearance, PupilCameraRenderer, pupil_cameras
from octbot.tracking.pupil import PupilTracker, detect_pupil


def run(frames: int = 3000, seed: int = 0) -> dict[str, float | str]:
    cv2.setNumThreads(1)
    cfg = image_config.default()
    inline, offset = pupil_cameras(93.0, 12.0, cfg)
    rng = np.random.default_rng(seed)
    r_in = PupilCameraRenderer(inline, cfg, rng, cfg.inline_aperture_mm, 93.0)
    r_off = PupilCameraRenderer(offset, cfg, rng, cfg.offset_aperture_mm,
                                float(np.linalg.norm(offset.pose.position_mm)))
    # 16 distinct frames around the focal point (pre-rendered: the bench times the tracker)
    apices = [np.array([-3.0 + rng.uniform(-2, 2), *rng.uniform(-3, 3, 2)]) for _ in range(16)]
    imgs = [r_in.render([a], [EyeAppearance()]) for a in apices]
    offs = [r_off.render([a], [EyeAppearance()]) for a in apices[:4]]
    tracker = PupilTracker(inline, offset)
    px_per_mm = tracker.px_per_mm
    lat = np.empty(frames)
    t0 = time.perf_counter()
    for i in range(frames):
        t = time.perf_counter()
        detect_pupil(imgs[i % len(imgs)], px_per_mm, tracker.params)
        lat[i] = time.perf_counter() - t
    total = time.perf_counter() - t0
    t1 = time.perf_counter()
    n_off = 200
    for i in range(n_off):
        tracker.update_inline(0.0, imgs[i % 4])
        tracker.update_offset(0.0, offs[i % 4])
    off_ms = (time.perf_counter() - t1) / n_off * 1e3
    return {
        "bench": "pupil",
        "fps": round(frames / total, 1),
        "latency_ms_p99": round(float(np.percentile(lat, 99)) * 1e3, 4),
        "latency_ms_median": round(float(np.median(lat)) * 1e3, 4),
        "inline_plus_offset_ms": round(off_ms, 3),
        "frame": "720x540",
    }
