"""`octbot bench eye`: the eye trackers on both rendered D415 frames (848 × 480 IR + depth) per
step, in video tracking mode, on one core (`cv2.setNumThreads(1)`); also the renderer's rate.

Figures (frame pairs per second: one frame of each camera):
- `fps`: the daemon's whole per-frame work, `EyeCameraTask.track` of both cameras in turn on one
  thread: per camera its designated eye and the other eye (the controller's stand-off uses the
  nearest cornea of both), one face detection shared by the two, with the scanner's body
  (`[tracking]`) and the robot's tool position, so that the depth pixels on the scanner are
  dropped (the scanner withdrawn, as while searching).
- `fps_designated_only`: the designated eye alone per camera (`EyeTracker.track`), masked as
  `fps`: what `fps` measured in earlier versions of this bench, to compare with their runs.
- `fps_no_scanner_mask`: as `fps_designated_only` without the tool position (no pixels dropped:
  the tracker before the mask), as in earlier versions. The mask costs the same whether or not
  the scanner is in view (every depth pixel of the eye region is deprojected and tested), so the
  frames are those of earlier versions: the head alone along a slow drift, 8 frames cycled (so
  every 8th frame jumps back 14 mm: a step the video-mode search falls back from).
- `fps_two_threads`: the daemon's work with each camera on a worker thread of its own, both at
  once (as the daemon runs them, `Offload`), in blocks of `BLOCK_PAIRS` pairs per thread: wall
  time per block. `cores` says how many cores could run them.
These four are timed in the same run, interleaved (frame by frame; the threaded blocks between
blocks of the others), so that they compare on a shared machine. `baseline_face_cascade_full_
frame_ms` is one Haar frontal-face detection on a whole 848 × 480 frame (the tracker never does
this: it searches a 4× reduced frame, near the last face): the bare cost of OpenCV on this
machine, the median of one per block, so that a slow machine tells from a slow tracker."""

from __future__ import annotations

import os
import statistics
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Literal, TypeVar

import cv2
import numpy as np

from octbot import config
from octbot.camera import Array, Intrinsics
from octbot.clock import LoopClock
from octbot.hw.frames import Frame
from octbot.sim.calibration_sim import eye_camera
from octbot.sim.render_eye import EyeCameraRenderer, RGBDFrame
from octbot.tracking.camera_tasks import EyeCameraTask
from octbot.tracking.eye import EyeTracker, ScannerVolume

Side = Literal["left", "right"]
SIDES: tuple[Side, Side] = ("left", "right")
BLOCK_PAIRS = 30  # pairs per threaded block (and per baseline sample)
T = TypeVar("T")


class _Replay:
    """A `Camera` (hw/frames.py) that replays pre-rendered frames in a loop: the tracker task's
    frame source, which the bench bypasses (it calls `EyeCameraTask.track` itself)."""

    def __init__(self, name: str, intrinsics: Intrinsics, frames: list[RGBDFrame]) -> None:
        self.name = name
        self.intrinsics = intrinsics
        self.dropped_frames = 0
        self._frames = [
            Frame(name, k, k / 30, k / 30, k / 30, f.ir, intrinsics, f.depth_mm, 1.0)
            for k, f in enumerate(frames)
        ]

    def frame(self, i: int) -> Frame:
        return self._frames[i % len(self._frames)]

    async def connect(self) -> None:
        pass

    async def close(self) -> None:
        pass

    async def read(self) -> Frame:  # pragma: no cover - the bench tracks frames itself
        return self._frames[0]


def _track_block(
    task: EyeCameraTask, source: _Replay, start: int, n: int, tool_mm: Array | None
) -> int:
    """`n` frames of one camera through the daemon's per-frame work; designated eyes found."""
    found = 0
    for i in range(start, start + n):
        task.track(source.frame(i), tool_mm)
        found += task.last is not None and task.last.status == "found"
    return found


def _at_once(
    pools: dict[Side, ThreadPoolExecutor], work: dict[Side, Callable[[], T]]
) -> tuple[float, list[T]]:
    """Each side's `work` on its own worker thread, released together: (wall s, results)."""
    go = threading.Barrier(len(work) + 1)

    def start(fn: Callable[[], T]) -> T:
        go.wait(timeout=10.0)
        return fn()

    futures = [pools[side].submit(start, fn) for side, fn in work.items()]
    go.wait(timeout=10.0)
    t0 = time.perf_counter()
    results = [f.result(timeout=60.0) for f in futures]
    return time.perf_counter() - t0, results


def run(pairs: int = 150, seed: int = 0) -> dict[str, float | str]:
    cv2.setNumThreads(1)
    cfg = config.load()
    icfg = cfg.sim.image
    rng = np.random.default_rng(seed)
    head = np.array(cfg.sim.head.position_mm)
    tool = np.array(cfg.control.recovery_mm)  # the scanner withdrawn, as while searching
    cams = {s: eye_camera(cfg, s, icfg) for s in SIDES}
    renderers = {s: EyeCameraRenderer(cams[s], icfg, rng) for s in SIDES}
    scanner = ScannerVolume.from_config(cfg.tracking)
    # 8 head positions along a slow drift, both cameras (pre-rendered)
    t0 = time.perf_counter()
    frames = [
        {s: renderers[s].render(head + np.array([0.0, 2.0 * k, 1.0 * k])) for s in SIDES}
        for k in range(8)
    ]
    render_pairs_s = (time.perf_counter() - t0) / len(frames)
    sources = {
        s: _Replay(f"eye_camera_{s}", cams[s].intrinsics, [f[s] for f in frames]) for s in SIDES
    }

    def tasks() -> dict[Side, EyeCameraTask]:
        return {s: EyeCameraTask(sources[s], cams[s].pose, s, cfg, LoopClock()) for s in SIDES}

    daemon, threaded = tasks(), tasks()
    single = {
        name: {s: EyeTracker(cams[s], s, scanner=scanner) for s in SIDES}
        for name in ("designated", "unmasked")
    }
    variants = {"daemon": tool, "designated": tool, "unmasked": None}
    elapsed = dict.fromkeys(variants, 0.0)
    found = dict.fromkeys(variants, 0)
    found_other = 0
    threaded_s, found_threaded = 0.0, 0
    baseline_ms: list[float] = []  # one full-frame face detection
    baseline_threads_ms: list[float] = []  # one per camera at once, on two threads
    cascades = {
        side: cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
        for side in SIDES
    }
    pools = {s: ThreadPoolExecutor(1, thread_name_prefix=f"bench_eye_{s}") for s in SIDES}
    try:
        for b0 in range(0, pairs, BLOCK_PAIRS):
            n = min(BLOCK_PAIRS, pairs - b0)
            for i in range(b0, b0 + n):
                # interleaved frame by frame: a load change on a shared machine hits all alike
                t1 = time.perf_counter()
                for s in SIDES:
                    est = daemon[s].track(sources[s].frame(i), tool)
                    found["daemon"] += est.eye(s) is not None
                    found_other += est.eye("right" if s == "left" else "left") is not None
                elapsed["daemon"] += time.perf_counter() - t1
                for name in ("designated", "unmasked"):
                    t1 = time.perf_counter()
                    for s in SIDES:
                        f = frames[i % len(frames)][s]
                        res = single[name][s].track(f.ir, f.depth_mm, variants[name])
                        found[name] += res.status == "found"
                    elapsed[name] += time.perf_counter() - t1
            # the same block with one worker thread per camera, both at once
            wall_s, results = _at_once(
                pools,
                {
                    side: (
                        lambda side=side, start=b0, n=n: _track_block(
                            threaded[side], sources[side], start, n, tool
                        )
                    )
                    for side in SIDES
                },
            )
            threaded_s += wall_s
            found_threaded += sum(results)
            # the library alone: a full-frame face detection per camera, in turn, then at once
            irs = {side: frames[b0 % len(frames)][side].ir for side in SIDES}
            for side in SIDES:
                t1 = time.perf_counter()
                cascades[side].detectMultiScale(irs[side], 1.1, 4, minSize=(96, 96))
                baseline_ms.append(1000 * (time.perf_counter() - t1))
            wall_s, _ = _at_once(
                pools,
                {
                    side: (
                        lambda side=side, irs=irs: cascades[side].detectMultiScale(
                            irs[side], 1.1, 4, minSize=(96, 96)
                        )
                    )
                    for side in SIDES
                },
            )
            baseline_threads_ms.append(1000 * wall_s)
    finally:
        for pool in pools.values():
            pool.shutdown(wait=True)
    return {
        "bench": "eye",
        "fps": round(pairs / elapsed["daemon"], 1),
        "fps_designated_only": round(pairs / elapsed["designated"], 1),
        "fps_no_scanner_mask": round(pairs / elapsed["unmasked"], 1),
        "fps_two_threads": round(pairs / threaded_s, 1),
        "cores": len(os.sched_getaffinity(0)),
        "baseline_face_cascade_full_frame_ms": round(statistics.median(baseline_ms), 1),
        # 2.0: the two threads ran on two cores; 1.0: the machine gave them one core's time
        "baseline_two_thread_speedup": round(sum(baseline_ms) / sum(baseline_threads_ms), 2),
        "found_fraction": round(found["daemon"] / (2 * pairs), 3),
        "found_fraction_other_eye": round(found_other / (2 * pairs), 3),
        "found_fraction_two_threads": round(found_threaded / (2 * pairs), 3),
        "found_fraction_designated_only": round(found["designated"] / (2 * pairs), 3),
        "found_fraction_no_scanner_mask": round(found["unmasked"] / (2 * pairs), 3),
        "render_fps": round(1 / render_pairs_s, 1),
        "frame": "848x480",
        "fps_work": "frame pairs/s: both eyes of both cameras (EyeCameraTask.track), one thread",
    }
