"""The rendered cameras (`sim.sensors = "image"`): producers of frames of the simulated world, which
implement the `Camera` protocol of hw/frames.py and nothing more. The trackers behind them are the
rig's own (tracking/camera_tasks.py), exactly as behind a RealSense or a GenICam camera.

Timing, as a real camera's: frames are exposed on the camera's own frame clock (fixed rate, from
connect), whether or not anyone reads them; each is rendered at its mid-exposure (the renderers
draw the motion over the exposure: motion blur), stamped with that time as the host sees the
camera's clock (`CameraClock`: its offset and jitter model the error of the host's mapping, so a
rendered frame's `t_hw_s` is that mapped stamp), and handed to the host after readout and transfer
from the exposure's end. The host keeps the newest `BUFFER_FRAMES`; an older frame nobody read is
dropped and counted, as librealsense's frame queue and a GenTL buffer pool drop them. The trackers'
processing time is theirs (slept in virtual time by the tracker task; spent on the real clock).

Rendering. In virtual time a frame is rendered inline, at its mid-exposure (deterministic). On the
real clock the world is read at mid-exposure on the event loop's thread and the frame rendered on
the render thread (one for all cameras, at the lowest priority): a render costs 25–80 ms of CPU
(the pupil cameras at 230 + 140 fps would want ≈ 14 cores of this machine), so a rendered camera
on the real clock delivers what the machine renders in time, and its frame clock skips the rest,
counted as dropped frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from octbot.camera import Array, Intrinsics
from octbot.clock import Clock
from octbot.hw.frames import Frame
from octbot.hw.protocols import DeviceFault
from octbot.sim.calibration_sim import true_eye_camera
from octbot.sim.devices import CLOCK_RNG_OFFSET, CameraClock, SimDevice
from octbot.sim.image_config import ImageSimConfig
from octbot.sim.render_eye import EyeCameraRenderer
from octbot.sim.render_pupil import EyeAppearance, PupilCameraRenderer, pupil_cameras
from octbot.sim.world import SimWorld

Rendered = tuple[np.ndarray, "np.ndarray | None", float]  # pixels, depth, mm per depth unit

# frames the host holds for a reader that is behind (librealsense's default frame queue holds a
# few; assumed 2: the newest and the one before)
BUFFER_FRAMES = 2


def blink_closure(t_s: float, cfg: ImageSimConfig) -> float:
    """Lid closure (0…1) of a periodic blink: closes and reopens linearly over its duration."""
    if cfg.blink_interval_s <= 0:
        return 0.0
    phase = t_s % cfg.blink_interval_s
    d = cfg.blink_duration_s
    if phase >= d:
        return 0.0
    return 1.0 - abs(2 * phase / d - 1.0)


# A rendering thread's nice value: the lowest (Linux: 19). Rendering is the simulator's work, not
# the rig's: the event loop (robot feedback, the console), the trackers and the control loop (which
# runs SCHED_FIFO) come first, and the rendered cameras get what the machine has left.
RENDER_NICE = 19


def _lowest_priority() -> None:
    """Run this (worker) thread at RENDER_NICE: Linux keeps a nice value per thread."""
    with contextlib.suppress(AttributeError, OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), RENDER_NICE)


# One render thread for all the rendered cameras of the process, not one per camera: each thread
# that renders takes the GIL between its numpy and OpenCV calls, and with four of them contending
# the control loop's thread waited for the GIL often enough to miss 112–168 of ≈ 4880 cycles in
# 20 s of `bench loop` on the image rig (this 2-core VM, 2026-12-15); with one, 2–13. The cameras
# then share one thread's renders: each delivers a few frames a second on this machine.
_POOL: ThreadPoolExecutor | None = None


def _render_pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(1, thread_name_prefix="render", initializer=_lowest_priority)
    return _POOL


class RenderedCamera(SimDevice):
    """A frame clock, a renderer (`capture`) and the host's small buffer of delivered frames."""

    def __init__(self, world: SimWorld, clock: Clock, name: str, intrinsics: Intrinsics,
                 fps: float, exposure_s: float, deliver_after_s: float,
                 camera_clock: CameraClock, phase_s: float = 0.0) -> None:
        super().__init__(world, clock)
        self.name = name
        self.intrinsics = intrinsics
        self.fps = fps
        self.exposure_s = exposure_s
        self.deliver_after_s = deliver_after_s  # readout + transfer after the exposure's end
        self.phase_s = phase_s
        self.camera_clock = camera_clock
        self.dropped_frames = 0
        self.frame_hook: Callable[[Frame], Frame] | None = None  # test hook: spoil frames
        self._buffer: deque[Frame] = deque()
        self._ready = asyncio.Event()
        self._producer: asyncio.Future[None] | None = None
        self._error: BaseException | None = None

    def prepare(self, t_s: float) -> Callable[[], Rendered]:
        """Read the world for the frame exposed about `t_s` (on the event loop's thread, under
        the world's lock) and return the rendering of it, which touches nothing shared (the
        head's motion is a pure function of time) and may run on a worker thread."""
        raise NotImplementedError

    def capture(self, t_s: float) -> Rendered:
        """(pixels, depth or None, mm per depth unit) of the frame exposed about `t_s`."""
        return self.prepare(t_s)()

    async def connect(self) -> None:
        await super().connect()
        self._start()

    async def close(self) -> None:
        if self._producer is not None:
            self._producer.cancel()
            await asyncio.gather(self._producer, return_exceptions=True)
            self._producer = None
        await super().close()

    def _start(self) -> None:
        if self._producer is None:
            self._producer = asyncio.ensure_future(self._produce())

    async def _render(self, t_mid: float) -> Rendered:
        """In virtual time inline (deterministic); on the real clock on the render thread, so
        that the event loop (robot feedback, the console) is never blocked by it."""
        job = self.prepare(t_mid)
        if self.clock.virtual:
            return job()
        return await asyncio.get_running_loop().run_in_executor(_render_pool(), job)

    async def _produce(self) -> None:
        loop = asyncio.get_running_loop()
        t0: float | None = None
        last_seq = -1
        try:
            async for t in self._periodic(self.fps, self.phase_s):
                t0 = t if t0 is None else t0
                seq = round((t - t0) * self.fps)
                # frames the machine could not render in time (on the real clock a render can
                # take longer than a frame period: the camera's frame clock skips them)
                self.dropped_frames += max(seq - last_seq - 1, 0)
                last_seq = seq
                t_mid = t + 0.5 * self.exposure_s
                await self.clock.sleep_until(t_mid)
                self._check()
                pixels, depth, unit = await self._render(t_mid)
                stamp = self.camera_clock.stamp(t_mid)
                deliver = t + self.exposure_s + self.deliver_after_s
                frame = Frame(self.name, seq, stamp, stamp, deliver, pixels, self.intrinsics,
                              depth, unit)
                loop.call_at(max(deliver, self.clock.now()), self._deliver, frame)
        except asyncio.CancelledError:
            raise
        except BaseException as exc:  # the camera failed (an injected fault): readers see it
            self._error = exc
            self._ready.set()

    def _deliver(self, frame: Frame) -> None:
        if self.frame_hook is not None:
            frame = self.frame_hook(frame)
        if len(self._buffer) >= BUFFER_FRAMES:
            self._buffer.popleft()
            self.dropped_frames += 1
        self._buffer.append(frame)
        self._ready.set()

    async def read(self) -> Frame:
        self._start()
        while not self._buffer:
            if self._error is not None:
                err = self._error
                raise err if isinstance(err, DeviceFault) else DeviceFault(f"{self.name}: {err}")
            self._ready.clear()
            await self._ready.wait()
        return self._buffer.popleft()


class RenderedEyeCamera(RenderedCamera):
    """A rendered D415: 848 × 480 IR and depth of the simulated head, the scanner in front of it
    where the robot truly is, from the camera's true pose (off by sim.seed's calibration error
    from the configured pose the trackers know)."""

    def __init__(self, world: SimWorld, clock: Clock, side: str, rng_index: int,
                 image_cfg: ImageSimConfig | None = None) -> None:
        cfg = world.cfg.sim.eye_camera
        icfg = image_cfg or world.cfg.sim.image
        self.unit = true_eye_camera(world.cfg, side, icfg)
        super().__init__(
            world, clock, f"eye_camera_{side}", self.unit.camera.intrinsics, cfg.fps,
            cfg.exposure_ms * 1e-3, (cfg.readout_ms + cfg.transfer_ms) * 1e-3,
            CameraClock(cfg.clock_offset_ms, cfg.clock_jitter_ms,
                        world.rng(rng_index + CLOCK_RNG_OFFSET)),
            # the two cameras run free of each other: the right one half a frame later
            phase_s=0.5 / cfg.fps if side == "right" else 0.0,
        )
        self.side = side
        self.icfg = icfg
        self.renderer = EyeCameraRenderer(
            self.unit.camera, icfg, world.rng(rng_index), world.cfg.sim.head.ipd_mm,
            (cfg.min_depth_mm, cfg.max_depth_mm), self.unit.disparity_offset_px,
        )

    def prepare(self, t_s: float) -> Callable[[], Rendered]:
        w = self.world
        with w.lock:
            w.advance(t_s)
            present = w.head.in_view(t_s)  # sim/behaviour.py: the face may be away a while
            robot = w.robot.position_mm

        def head_at(tau: float) -> Array | None:
            if not present:
                return None
            return 0.5 * (w.head.apex_mm("left", tau) + w.head.apex_mm("right", tau))

        ic = self.icfg

        def render() -> Rendered:
            f = self.renderer.render_exposure(
                head_at, t_s, self.exposure_s, robot, ic.motion_blur_step_px,
                ic.motion_blur_max_subframes,
            )
            return f.ir, f.depth_mm, ic.depth_unit_mm

        return render


class PupilScene:
    """What the two pupil cameras share: the eyes relative to the moving scanner, their gaze and
    lids, and the scanner's velocity from consecutive captures of either camera."""

    def __init__(self, world: SimWorld, icfg: ImageSimConfig, rng: np.random.Generator) -> None:
        self.world = world
        self.icfg = icfg
        cfg = world.cfg.sim.pupil_camera
        wd = world.cfg.sim.scanner.working_distance_mm
        self.inline, self.offset = pupil_cameras(wd, cfg.half_field_y_mm, icfg)
        a2p = world.cfg.sim.head.apex_to_pupil_mm
        self.r_inline = PupilCameraRenderer(self.inline, icfg, rng, icfg.inline_aperture_mm, wd,
                                            a2p, wd)
        d_off = float(np.linalg.norm(self.offset.pose.position_mm))
        self.r_offset = PupilCameraRenderer(self.offset, icfg, rng, icfg.offset_aperture_mm,
                                            d_off, a2p, wd)
        self.look = EyeAppearance()  # test hook: gaze of both eyes
        self._focal_prev: tuple[float, Array] | None = None
        self._scanner_v = np.zeros(3)

    def _scanner_velocity(self, t_s: float) -> Array:
        """The cameras' (the scanner's) velocity, from the focal point at this and the previous
        capture: what moves the cameras during an exposure (robot frame, mm/s)."""
        focal = self.world.focal_point_mm()
        prev = self._focal_prev
        if prev is not None and t_s > prev[0]:
            self._scanner_v = (focal - prev[1]) / (t_s - prev[0])
        self._focal_prev = (t_s, focal)
        return self._scanner_v

    def prepare(self, which: str, t_s: float, exposure_s: float) -> Callable[[], np.ndarray]:
        """The frame exposed about `t_s`: the eyes relative to the moving cameras averaged over
        the exposure (motion blur). The head's motion is exact at every sub-frame; the cameras'
        is the scanner's over its last capture interval (≤ 7 ms), held over the exposure."""
        w = self.world
        with w.lock:
            w.advance(t_s)
            present = w.head.in_view(t_s)
            focal = w.focal_point_mm()
            v = self._scanner_velocity(t_s)
            # the lid: the image config's periodic blink, or the patient's (sim/behaviour.py)
            lid = max(blink_closure(t_s, self.icfg), w.head.behaviour.lid_closure(t_s))
        look = EyeAppearance(self.look.yaw_deg, self.look.pitch_deg, max(self.look.closure, lid))

        def apices_at(tau: float) -> list[Array]:
            if not present:
                return []
            here = focal + v * (tau - t_s)
            return [w.head.apex_mm(e, tau) - here for e in ("left", "right")]

        ic = self.icfg
        r = self.r_inline if which == "inline" else self.r_offset
        return lambda: r.render_exposure(apices_at, t_s, exposure_s, [look, look],
                                         ic.motion_blur_step_px, ic.motion_blur_max_subframes)


class RenderedPupilCamera(RenderedCamera):
    """The inline (Blackfly S 04S2M, 230 fps, through the objective) or the offset (Blackfly
    13E4C, 140 fps, beside it) pupil camera, rendered from their shared `PupilScene`."""

    def __init__(self, scene: PupilScene, clock: Clock, which: str,
                 camera_clock: CameraClock) -> None:
        cfg = scene.world.cfg.sim.pupil_camera
        inline = which == "inline"
        model = scene.inline if inline else scene.offset
        if inline:
            timing = (cfg.inline_fps, cfg.inline_exposure_ms,
                      cfg.inline_readout_ms + cfg.inline_transfer_ms, 0.0)
        else:
            # the offset camera's frame clock starts a quarter frame after the inline one's
            timing = (cfg.offset_fps, cfg.offset_exposure_ms,
                      cfg.offset_readout_ms + cfg.offset_transfer_ms, 0.25 / cfg.offset_fps)
        fps, exposure_ms, deliver_ms, phase_s = timing
        super().__init__(scene.world, clock, f"pupil_{which}", model.intrinsics, fps,
                         exposure_ms * 1e-3, deliver_ms * 1e-3, camera_clock, phase_s)
        self.scene = scene
        self.which = which

    def prepare(self, t_s: float) -> Callable[[], Rendered]:
        job = self.scene.prepare(self.which, t_s, self.exposure_s)
        return lambda: (job(), None, 1.0)


def rendered_pupil_cameras(world: SimWorld, clock: Clock, rng_index: int,
                           image_cfg: ImageSimConfig | None = None
                           ) -> tuple[PupilScene, RenderedPupilCamera, RenderedPupilCamera]:
    """The scene and the inline and offset cameras. Both cameras' timestamps are mapped through
    one host clock model (the two share one `CameraClock`: as before, one jitter stream)."""
    icfg = image_cfg or world.cfg.sim.image
    scene = PupilScene(world, icfg, world.rng(rng_index))
    pc = world.cfg.sim.pupil_camera
    cc = CameraClock(pc.clock_offset_ms, pc.clock_jitter_ms,
                     world.rng(rng_index + CLOCK_RNG_OFFSET))
    return scene, RenderedPupilCamera(scene, clock, "inline", cc), \
        RenderedPupilCamera(scene, clock, "offset", cc)
