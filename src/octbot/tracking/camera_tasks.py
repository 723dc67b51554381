"""The tracker tasks: consumers of frames from any `Camera` (hw/frames.py), real or rendered,
that publish the eye and pupil estimates into SharedState. They are the rig's eye-camera and
pupil-camera devices: the daemon connects, runs and closes them like any other.

Each frame passes the frame checks first (tracking/frame_checks.py): a repeated, late or malformed
frame never reaches a tracker; a camera that keeps repeating itself is reported frozen
(`DeviceHealth.fault`, which the control loop latches: the rig withdraws). A tracker that fails
on a frame gives "lost", never an exception that ends the task; the camera's own failure (its
`read()` raising `DeviceFault`: disconnected, silent) does end it, and the daemon reports it.

Where the work runs. In virtual time it runs inline: a worker thread would let virtual time run
ahead of it and break determinism; instead the configured processing time is slept in virtual
time, so that an estimate is published as late as the rig's tracker would publish it. On the
real clock each task has one worker thread of its own (`Offload`): the eye tracker's OpenCV
cascades and numpy release the GIL, so two cameras' trackers run beside the 4 ms control loop
(which runs on a thread of its own, `control/loop.py`) and beside each other on two cores. A
process would isolate the GIL completely but must ship every 848 × 480 frame pair (≈1.2 MB)
across; the loop's figures with threads are in the README (`octbot bench loop`, serve). One
thread per task, not a shared pool: a tracker keeps state between frames (its video mode, the
pupil tracker's held depth), so its frames must be tracked in order, one at a time.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Literal, TypeVar

import numpy as np

from octbot.camera import Array, Intrinsics, Pose
from octbot.camera import Camera as CameraModel
from octbot.clock import Clock
from octbot.config import Config
from octbot.hw.frames import Camera, Frame
from octbot.hw.protocols import AsyncContext
from octbot.state import DeviceHealth, EyeEstimate, PupilEstimate, SharedState
from octbot.tracking.eye import EyeTrack, EyeTracker, ScannerVolume
from octbot.tracking.frame_checks import FrameChecks, Verdict
from octbot.tracking.pupil import PupilParams, PupilResult, PupilTracker
from octbot.tracking.pupil_geometry import pupil_camera_models

FrameHook = Callable[[str, str, float, np.ndarray], None]

log = logging.getLogger("octbot.tracking")
T = TypeVar("T")


class Offload:
    """Runs a tracker's work: inline in virtual time, else on this task's own worker thread."""

    def __init__(self, clock: Clock, name: str) -> None:
        self.clock = clock
        self.name = name
        self._pool: ThreadPoolExecutor | None = None

    async def __call__(self, fn: Callable[[], T]) -> T:
        if self.clock.virtual:
            return fn()
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix=self.name)
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


async def _processing_time(clock: Clock, seconds: float) -> None:
    """In virtual time the tracking took no time at all: sleep the rig's processing time, so that
    what it gives is used as late as on the rig. On the real clock the work took its own time."""
    if clock.virtual and seconds > 0:
        await clock.sleep_until(clock.now() + seconds)


def _still_frozen(was_frozen: bool, verdict: Verdict) -> bool:
    """A camera is frozen from its `frozen_after_frames`-th repeat until a good frame."""
    if verdict.frozen:
        return True
    return was_frozen and verdict.problem is not None


class EyeCameraTask(AsyncContext):
    """One RealSense D415 (or its rendering) with the eye trackers behind it: its designated eye
    (paper: one camera per eye, placed for a clear view of it) and the other eye where the face
    detector finds it — the controller's stand-off uses the nearest cornea of both, and eq. (1)'s
    moving average runs over both cameras' estimates of the target eye."""

    def __init__(self, camera: Camera, pose: Pose, side: Literal["left", "right"],
                 cfg: Config, clock: Clock, *, virtual_processing_s: float = 0.0) -> None:
        self.name = f"eye_camera_{side}"
        self.camera = camera
        self.pose = pose  # the camera's calibrated pose (robot frame)
        self.side = side
        self.clock = clock
        self.virtual_processing_s = virtual_processing_s
        self.scanner = ScannerVolume.from_config(cfg.tracking)  # the rig's CAD, not the renderer's
        self._trackers_for(camera.intrinsics)
        self.robot_stale_after_s = cfg.control.robot_stale_after_s
        t = cfg.tracking
        self.checks = FrameChecks(camera.intrinsics.shape, t.eye_frame_max_age_s,
                                  t.frozen_after_frames, with_depth=True)
        self.offload = Offload(clock, self.name)
        self.frozen = False
        self.last: EyeTrack | None = None
        self.log: list[tuple[EyeEstimate, Array | None]] | None = None  # test hook: keep these
        # the recorder's hook (record/recorder.py `Recorder.frame`): (camera, stream, t_s, image)
        # of each frame taken; it decimates and queues without waiting. None: no recording
        self.on_frame: FrameHook | None = None

    def record_streams(self, cfg: Config) -> list[tuple[str, str, str]]:
        """The image streams a recording declares for this camera: (camera, stream, format)."""
        return [(self.name, "ir", cfg.record.eye_camera_format), (self.name, "depth", "png")]

    def _trackers_for(self, intrinsics: Intrinsics) -> None:
        """The trackers of both eyes for frames with these intrinsics: the camera's nominal ones
        at first, then its own as its frames report them (a D415's factory calibration)."""
        model = CameraModel(intrinsics, self.pose)
        other: Literal["left", "right"] = "right" if self.side == "left" else "left"
        self.tracker = EyeTracker(model, self.side, scanner=self.scanner)
        # the other eye in the designated tracker's face (`track_in_face`): one face detection
        self.other_tracker = EyeTracker(model, other, scanner=self.scanner)

    async def connect(self) -> None:
        await self.camera.connect()

    async def close(self) -> None:
        self.offload.close()
        await self.camera.close()

    def tool_mm(self, state: SharedState, t_s: float) -> Array | None:
        """The robot's measured tool position when the frame was exposed, at `t_s` (EGM feedback
        from the slot's history, never the simulator's truth), or None without feedback that
        close to it: the tracker then drops no scanner pixels, as before any feedback. Close: no
        further than the controller's own staleness limit, so the tool moved at most 100 mm/s ×
        20 ms = 2 mm between, inside the `[tracking]` margin."""
        best = None
        for s in reversed(state.robot.recent()):
            d = abs(s.sample.t_s - t_s)
            if best is None or d < best[0]:
                best = (d, s.sample.position_mm)
            elif s.sample.t_s < t_s:
                break  # older still: further away
        if best is None or best[0] > self.robot_stale_after_s:
            return None
        return best[1]

    def _run_tracker(self, tracker: EyeTracker, frame: Frame, tool_mm: Array | None) -> EyeTrack:
        try:
            tracker.depth_unit_mm = frame.depth_unit_mm
            return tracker.track(frame.pixels, frame.depth, tool_mm)  # type: ignore[arg-type]
        except Exception as exc:  # a tracker bug on one frame must not stop the camera
            log.warning("%s: tracking failed: %s", self.name, exc)
            tracker.reset()
            return EyeTrack("lost", reason=f"tracker error: {exc}")

    def track(self, frame: Frame, tool_mm: Array | None) -> EyeEstimate:
        if frame.intrinsics != self.tracker.camera.intrinsics:
            self._trackers_for(frame.intrinsics)
        res = self._run_tracker(self.tracker, frame, tool_mm)
        try:  # the other eye in the face the designated tracker used on this frame
            self.other_tracker.depth_unit_mm = frame.depth_unit_mm
            track = self.other_tracker.track_in_face
            other = track(frame.pixels, frame.depth, res.face_px, tool_mm)  # type: ignore[arg-type]
        except Exception as exc:  # a tracker bug on one frame must not stop the camera
            log.warning("%s: tracking the other eye failed: %s", self.name, exc)
            self.other_tracker.reset()
            other = EyeTrack("lost", reason=f"tracker error: {exc}")
        self.last = res
        pos = {
            self.tracker.eye: res.position_mm if res.status == "found" else None,
            self.other_tracker.eye: other.position_mm if other.status == "found" else None,
        }
        return EyeEstimate(frame.t_s, self.side, pos["left"], pos["right"])

    async def run(self, state: SharedState) -> None:
        slot = state.eye_left if self.side == "left" else state.eye_right
        health = state.device(self.name)
        health.link = "up"
        while True:
            frame = await self.camera.read()
            verdict = self.checks.check(frame)
            health.dropped = self.camera.dropped_frames
            health.late = self.checks.late
            self.frozen = _still_frozen(self.frozen, verdict)
            health.fault = f"{self.name}: frozen ({verdict.problem})" if self.frozen else None
            if verdict.late:
                continue  # history: the next frame is already on its way
            hook = self.on_frame
            if hook is not None:
                hook(self.name, "ir", frame.t_s, frame.pixels)
                if frame.depth is not None:
                    hook(self.name, "depth", frame.t_s, frame.depth)
            tool = None
            if verdict.problem is None:
                tool = self.tool_mm(state, frame.t_s)  # read with the frame, not in the worker
                est = await self.offload(lambda f=frame, t=tool: self.track(f, t))
            else:
                self.tracker.reset()
                self.other_tracker.reset()
                self.last = EyeTrack("lost", reason=verdict.problem)
                est = EyeEstimate(frame.t_s, self.side, None, None)
            await _processing_time(self.clock, self.virtual_processing_s)
            slot.put(est, self.clock.now())
            if self.log is not None:
                self.log.append((est, tool))
            health.samples += 1
            health.last_t_s = est.t_s


class PupilCamerasTask(AsyncContext):
    """The inline (230 fps) and offset (140 fps) pupil cameras with the stereo pupil tracker and
    its zero-order hold (paper §III-B): an offset frame's depth is held until the next one, an
    inline frame gives the lateral position and the estimate.

    The wrong-eye guard comes from the control config (the target eye, the working distance, the
    apex-to-pupil distance) and the eye trackers' estimates: a pupil far from where they put the
    target eye is another eye, published as not found with its position kept, since to the state
    machine "pupil lost OR pupil far" is one event."""

    name = "pupil_cameras"

    def __init__(self, inline: Camera, offset: Camera, tracker: PupilTracker, cfg: Config,
                 clock: Clock, *, virtual_processing_s: float = 0.0) -> None:
        self.inline = inline
        self.offset = offset
        self.tracker = tracker
        self.clock = clock
        self.virtual_processing_s = virtual_processing_s
        c = cfg.control
        self.target_eye = c.target_eye
        self.working_distance_mm = c.working_distance_mm
        self.apex_to_pupil_mm = c.apex_to_pupil_mm
        t = cfg.tracking
        self.inline_checks = FrameChecks(tracker.inline.intrinsics.shape, t.pupil_frame_max_age_s,
                                         t.frozen_after_frames)
        self.offset_checks = FrameChecks(tracker.offset.intrinsics.shape, t.pupil_frame_max_age_s,
                                         t.frozen_after_frames)
        # one worker for both cameras: they share the tracker's state (the held depth, the
        # inline pupil's ray), so their frames are tracked one at a time
        self.offload = Offload(clock, self.name)
        self.on_frame: FrameHook | None = None  # the recorder's hook, as EyeCameraTask's
        self.frozen = {"inline": False, "offset": False}
        self.last: PupilResult | None = None

    async def connect(self) -> None:
        await self.inline.connect()
        try:
            await self.offset.connect()
        except BaseException:
            await self.inline.close()
            raise

    async def close(self) -> None:
        self.offload.close()
        try:
            await self.offset.close()
        finally:
            await self.inline.close()

    def expected_mm(self, state: SharedState) -> Array | None:
        """Where the eye trackers put the target pupil, in the scanner frame (None: unknown).
        The scanner frame is the robot frame translated to the focal point (the robot holds the
        scanner's orientation fixed), which lies `working_distance_mm` ahead of the tool along
        +x; the pupil lies `apex_to_pupil_mm` behind the corneal apex the eye trackers find."""
        fb = state.robot.get()
        if fb is None:
            return None
        est = [s.get() for s in (state.eye_left, state.eye_right)]
        pts = [e.eye(self.target_eye) for e in est if e is not None]
        pts = [p for p in pts if p is not None and bool(np.all(np.isfinite(p)))]
        if not pts:
            return None
        focal = fb.position_mm + np.array([self.working_distance_mm, 0.0, 0.0])
        return np.mean(pts, axis=0) + np.array([self.apex_to_pupil_mm, 0.0, 0.0]) - focal

    def _inline(self, t_s: float, img: np.ndarray, expected_mm: Array | None) -> PupilResult:
        try:
            return self.tracker.update_inline(t_s, img, expected_mm)
        except Exception as exc:
            log.warning("pupil tracking failed: %s", exc)
            return PupilResult(t_s, "lost", reason=f"tracker error: {exc}")

    def _offset(self, t_s: float, img: np.ndarray) -> None:
        try:
            self.tracker.update_offset(t_s, img)
        except Exception as exc:
            log.warning("offset pupil tracking failed: %s", exc)

    def _note(self, health: DeviceHealth, which: str, verdict: Verdict) -> None:
        """Both cameras' counters into the one device's health; frozen while either is."""
        ic, oc = self.inline_checks, self.offset_checks
        health.dropped = self.inline.dropped_frames + self.offset.dropped_frames
        health.late = ic.late + oc.late
        self.frozen[which] = _still_frozen(self.frozen[which], verdict)
        frozen = [k for k, v in self.frozen.items() if v]
        health.fault = f"{self.name}: {' and '.join(frozen)} camera frozen" if frozen else None

    def record_streams(self, cfg: Config) -> list[tuple[str, str, str]]:
        return [(f"pupil_{w}", "grey", cfg.record.pupil_camera_format)
                for w in ("inline", "offset")]

    async def _next_frame(self, which: str, health: DeviceHealth) -> tuple[Frame, Verdict]:
        """The `which` camera's next frame that is not late, checked and counted."""
        camera, checks = ((self.inline, self.inline_checks) if which == "inline"
                          else (self.offset, self.offset_checks))
        while True:
            frame = await camera.read()
            verdict = checks.check(frame)
            self._note(health, which, verdict)
            if not verdict.late:  # a late one is history: the next is already on its way
                hook = self.on_frame
                if hook is not None:
                    hook(f"pupil_{which}", "grey", frame.t_s, frame.pixels)
                return frame, verdict

    async def _offset_camera(self, health: DeviceHealth) -> None:
        while True:
            frame, verdict = await self._next_frame("offset", health)
            # the depth is used from when the frame's processing is done
            await _processing_time(self.clock, self.virtual_processing_s)
            if verdict.problem is None:
                await self.offload(lambda f=frame: self._offset(f.t_s, f.pixels))

    async def _inline_camera(self, state: SharedState, health: DeviceHealth) -> None:
        nan3 = np.full(3, np.nan)
        while True:
            frame, verdict = await self._next_frame("inline", health)
            if verdict.problem is None:
                expected = self.expected_mm(state)
                res = await self.offload(
                    lambda f=frame, e=expected: self._inline(f.t_s, f.pixels, e)
                )
            else:
                res = PupilResult(frame.t_s, "lost", reason=verdict.problem)
            await _processing_time(self.clock, self.virtual_processing_s)
            self.last = res
            pos = res.position_mm if res.position_mm is not None else nan3
            state.pupil.put(PupilEstimate(res.t_s, res.status == "found", pos), self.clock.now())
            health.samples += 1
            health.last_t_s = res.t_s

    async def run(self, state: SharedState) -> None:
        health = state.device(self.name)
        health.link = "up"
        tasks = [asyncio.ensure_future(self._inline_camera(state, health)),
                 asyncio.ensure_future(self._offset_camera(health))]
        try:
            # either camera failing ends the device (with its own error)
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                t.result()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


def eye_camera_pose(cfg: Config, side: str) -> Pose:
    """The `side` eye camera's calibrated pose (robot frame, `[tracking]` eye_camera_*)."""
    p = cfg.tracking.eye_camera_left if side == "left" else cfg.tracking.eye_camera_right
    return Pose.look_at(p.position_mm, p.look_at_mm)


def pupil_tracker(cfg: Config) -> PupilTracker:
    """The stereo pupil tracker with the calibrated pupil cameras and the `[tracking]` limits."""
    inline, offset = pupil_camera_models(cfg.tracking, cfg.control.working_distance_mm)
    t = cfg.tracking
    return PupilTracker(inline, offset, PupilParams(axial_range_mm=t.pupil_axial_range_mm,
                                                    far_mm=t.pupil_far_mm))
