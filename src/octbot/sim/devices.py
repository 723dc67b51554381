"""Simulated twins of the rig's devices, driven by one SimWorld.

They implement the protocols of `octbot.hw.protocols` and expose test hooks: `inject_fault()` makes
the device fail the way a real one would (its task raises), `commands` records what was written.
The sensors here work at the measurement level (`sim.sensors = "measurement"`): they turn the ground
truth into estimates with the noise of the paper's Table I, at the cameras' rates and latencies,
only while the eye is in the camera's view.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Callable

import numpy as np

from octbot.clock import Clock
from octbot.config import EyeCameraConfig, EyeCameraPose, PupilCameraConfig
from octbot.hw.protocols import AsyncContext, DeviceFault
from octbot.sim.world import SimWorld
from octbot.state import (
    EyeEstimate,
    GalvoState,
    PupilEstimate,
    RobotFeedback,
    SharedState,
    StageState,
    Vec,
)


class SimDevice(AsyncContext):
    name = "sim"

    def __init__(self, world: SimWorld, clock: Clock) -> None:
        self.world = world
        self.clock = clock
        self.connected = False
        self._fault: str | None = None

    async def connect(self) -> None:
        self.connected = True

    async def close(self) -> None:
        self.connected = False

    def inject_fault(self, message: str = "injected fault") -> None:
        """Test hook: the device fails at its next cycle."""
        self._fault = message

    def _check(self) -> None:
        if self._fault is not None:
            raise DeviceFault(f"{self.name}: {self._fault}")

    async def _periodic(self, rate_hz: float, phase_s: float = 0.0):  # type: ignore[no-untyped-def]
        """Yield the times of a fixed-rate cycle, on absolute deadlines. Cycles a stall of the
        event loop overslept are skipped, not replayed back to back: a real device's driver
        reads its newest sample (EGM's latest datagram, a camera's latest frame), and replaying
        hundreds of old ones would show stale feedback for as long after the stall. In virtual
        time nothing oversleeps, so nothing changes there."""
        t0 = self.clock.now() + phase_s
        k = 0
        while True:
            t = t0 + k / rate_hz
            await self.clock.sleep_until(t)
            behind = math.floor((self.clock.now() - t) * rate_hz)
            if behind >= 1:
                k += behind
                t = t0 + k / rate_hz
            self._check()
            yield t
            k += 1


# ------------------------------------------------------------------------------------ actuators
class SimRobot(SimDevice):
    """The IRB 120 behind EGM: feedback at 250 Hz; setpoints go into the robot plant.

    Feedback is the encoder position (the servo's output, `RobotPlant.nominal_mm`), never the
    tool's true position: the 10 µm repeatability wander is invisible to it, as on the rig. Each
    sample carries the time it was taken (EGM's header time, on the host's clock) and reaches the
    host `sim.robot.feedback_latency_ms` later."""

    name = "robot"

    def __init__(self, world: SimWorld, clock: Clock) -> None:
        super().__init__(world, clock)
        self.commands: deque[tuple[float, Vec]] = deque(maxlen=1000)
        self._last: tuple[float, Vec] | None = None
        # test hook: rewrites each feedback sample before it is published (None: not published,
        # as if the datagram were lost) — NaN samples, frozen feedback, a dead link
        self.feedback_hook: Callable[[RobotFeedback], RobotFeedback | None] | None = None
        self._halt: str | None = None  # why the robot was halted; set from any thread
        self._halt_applied = False

    @property
    def halted(self) -> str | None:
        return self._halt

    def halt(self, reason: str) -> None:
        # one attribute store (atomic under the GIL), no clock read (the clock may belong to a
        # loop on another thread): the plant applies it on the loop's thread, from the time it
        # was last advanced to — during a stall, the stall's start
        if self._halt is None:
            self._halt = reason

    def resume(self) -> None:
        self._halt = None
        self._halt_applied = False

    def _advance(self, t: float) -> None:
        """(World lock held.)"""
        if self._halt is not None and not self._halt_applied:
            self._halt_applied = True
            self.world.robot.stop(self.world.robot.time_s)
        self.world.robot.advance(t)

    async def run(self, state: SharedState) -> None:
        health = state.device(self.name)
        health.link = "up"
        loop = asyncio.get_running_loop()
        cfg = self.world.cfg.sim.robot
        latency_s = cfg.feedback_latency_ms * 1e-3

        def publish(sample: RobotFeedback) -> None:
            if self.feedback_hook is not None:
                sample = self.feedback_hook(sample)  # type: ignore[assignment]
            if sample is not None:
                state.robot.put(sample, self.clock.now())
                health.samples += 1
                health.last_t_s = sample.t_s

        async for t in self._periodic(cfg.rate_hz):
            with self.world.lock:
                self._advance(t)
                pos = self.world.robot.nominal_mm  # the encoders: no repeatability wander
            vel = np.zeros(3) if self._last is None else (pos - self._last[1]) / (t - self._last[0])
            self._last = (t, pos)
            sample = RobotFeedback(t, pos, vel)
            if latency_s > 0:
                loop.call_at(t + latency_s, publish, sample)
            else:
                publish(sample)

    async def write(self, position_mm: Vec) -> Vec:
        self._check()
        if self._halt is not None:
            raise DeviceFault(f"robot: halted ({self._halt}): setpoint refused")
        t = self.clock.now()
        with self.world.lock:
            self._advance(t)
            self.world.robot.command(t, position_mm)
        self.commands.append((t, position_mm))
        return position_mm


class SimGalvo(SimDevice):
    name = "galvo"

    def __init__(self, world: SimWorld, clock: Clock) -> None:
        super().__init__(world, clock)
        self.range_mm = world.cfg.sim.galvo.range_mm
        self._state: SharedState | None = None

    async def run(self, state: SharedState) -> None:
        self._state = state
        state.device(self.name).link = "up"
        async for _ in self._periodic(100.0):
            pass  # the analog output has nothing to read back; the loop only watches for faults

    async def write(self, offset_mm: tuple[float, float]) -> tuple[float, float]:
        self._check()
        t = self.clock.now()
        r = self.range_mm
        sent = (min(max(offset_mm[0], -r), r), min(max(offset_mm[1], -r), r))
        with self.world.lock:
            self.world.galvo.command(t, sent)
        if self._state is not None:
            self._state.galvo.put(GalvoState(t, sent), t)
        return sent


class SimRefArm(SimDevice):
    """The Zaber stage behind its serial link: a move command takes `command_latency_ms` to reach
    the device, and the link carries at most `update_hz` of them (newer setpoints replace a
    pending one). Position is polled back at the same rate."""

    name = "ref_arm"

    def __init__(self, world: SimWorld, clock: Clock) -> None:
        super().__init__(world, clock)
        cfg = world.cfg
        self.min_mm = cfg.safety.stage_min_mm
        self.max_mm = cfg.safety.stage_max_mm
        self._latency_s = cfg.sim.ref_arm.command_latency_ms * 1e-3
        self._rate_hz = cfg.sim.ref_arm.update_hz
        self._pending: float | None = None
        self._last_sent: float | None = None

    async def run(self, state: SharedState) -> None:
        health = state.device(self.name)
        health.link = "up"
        loop = asyncio.get_running_loop()
        async for t in self._periodic(self._rate_hz):
            pending = self._pending  # written by the control loop's thread: read it once
            if pending is not None and pending != self._last_sent:
                self._last_sent = pending
                loop.call_at(t + self._latency_s, self._arrive, pending)
            with self.world.lock:
                self.world.stage.advance(t)
                position = self.world.stage.position_mm
            state.stage.put(StageState(t, position), t)
            health.samples += 1
            health.last_t_s = t

    def _arrive(self, target_mm: float) -> None:
        with self.world.lock:
            self.world.stage.command(self.clock.now(), target_mm)

    async def write(self, position_mm: float) -> float:
        self._check()
        sent = min(max(float(position_mm), self.min_mm), self.max_mm)
        self._pending = sent
        return sent


# -------------------------------------------------------------------------- measurement sensors
class BiasField:
    """A smooth, position-dependent systematic error (std `sigma_mm` per axis, correlation length
    `length_mm`): a sum of random plane waves. It is what makes accuracy worse than precision in the
    paper's Table I (calibration and depth errors that change across the workspace)."""

    WAVES = 6

    def __init__(self, sigma_mm: Vec, length_mm: float, rng: np.random.Generator) -> None:
        k = rng.normal(size=(3, self.WAVES, 3))
        k *= (math.pi / length_mm) / np.linalg.norm(k, axis=2, keepdims=True)
        self._k = k
        self._phase = rng.uniform(0, 2 * math.pi, size=(3, self.WAVES))
        self._amp = np.asarray(sigma_mm, dtype=float) * math.sqrt(2.0 / self.WAVES)

    def at(self, p_mm: Vec) -> Vec:
        return self._amp * np.cos(self._k @ p_mm + self._phase).sum(axis=1)


def _noise_sigma(lateral_um: float, axial_um: float) -> Vec:
    return np.array([axial_um, lateral_um, lateral_um]) * 1e-3


# The truth over an exposure is averaged on this many evenly spaced sub-samples (midpoint rule:
# exact for motion linear over the exposure, a step inside it to 1/8 of its size). The head's
# motion is a function of time and can be sampled anywhere; the scanner's (for the pupil cameras)
# is sampled at the exposure's start and end, as the plants only run forward.
EXPOSURE_SUBSAMPLES = 8
CLOCK_RNG_OFFSET = 6  # a camera's clock jitter: world.rng(its rng_index + 6), indices 8..10


def _exposure_times(t_start_s: float, exposure_s: float) -> np.ndarray:
    n = EXPOSURE_SUBSAMPLES if exposure_s > 0 else 1
    return t_start_s + exposure_s * (np.arange(n) + 0.5) / n


class CameraClock:
    """The host's view of a camera's clock: a frame's timestamp is its mid-exposure, off by a
    constant `offset_ms` and scattered by `jitter_ms` rms (the error of mapping the camera's clock
    onto the host's). These are the only timestamps the controller sees."""

    def __init__(self, offset_ms: float, jitter_ms: float, rng: np.random.Generator) -> None:
        self._offset_s = offset_ms * 1e-3
        self._jitter_s = jitter_ms * 1e-3
        self._rng = rng

    def stamp(self, t_mid_s: float) -> float:
        jitter = self._rng.normal() * self._jitter_s if self._jitter_s > 0 else 0.0
        return t_mid_s + self._offset_s + jitter


class SimEyeCamera(SimDevice):
    """A fixed D415 with its eye tracker, at the measurement level: at each frame, every eye inside
    the camera's depth field of view is estimated (robot frame) with Table I noise and a bias field,
    from its true position averaged over the exposure. The estimate carries the frame's
    mid-exposure time as the host sees it (`CameraClock`) and arrives after readout, transfer and
    processing (`EyeCameraConfig.delivery_ms`) from the exposure's end."""

    def __init__(self, world: SimWorld, clock: Clock, side: str, rng_index: int) -> None:
        super().__init__(world, clock)
        self.name = f"eye_camera_{side}"
        self.side = side
        self.cfg: EyeCameraConfig = world.cfg.sim.eye_camera
        pose: EyeCameraPose = getattr(self.cfg, side)
        self.position_mm = np.array(pose.position_mm)
        fwd = np.array(pose.look_at_mm) - self.position_mm
        self._fwd = fwd / np.linalg.norm(fwd)
        right = np.cross(self._fwd, np.array([0.0, 0.0, 1.0]))
        self._right = right / np.linalg.norm(right)
        self._up = np.cross(self._right, self._fwd)
        self._rng = world.rng(rng_index)
        self._sigma = _noise_sigma(self.cfg.lateral_precision_um, self.cfg.axial_precision_um)
        bias = _noise_sigma(self.cfg.lateral_bias_um, self.cfg.axial_bias_um)
        self._bias = BiasField(bias, self.cfg.bias_length_mm, self._rng)
        self.camera_clock = CameraClock(
            self.cfg.clock_offset_ms, self.cfg.clock_jitter_ms,
            world.rng(rng_index + CLOCK_RNG_OFFSET),
        )

    def sees(self, p_mm: Vec) -> bool:
        d = p_mm - self.position_mm
        z = float(d @ self._fwd)
        if not self.cfg.min_depth_mm <= z <= self.cfg.max_depth_mm:
            return False
        h = math.degrees(math.atan2(abs(float(d @ self._right)), z))
        v = math.degrees(math.atan2(abs(float(d @ self._up)), z))
        return h <= self.cfg.hfov_deg / 2 and v <= self.cfg.vfov_deg / 2

    def measure(self, t_start_s: float, t_stamp_s: float) -> EyeEstimate:
        """The estimate from the frame exposed from `t_start_s`, stamped `t_stamp_s`."""
        ts = _exposure_times(t_start_s, self.cfg.exposure_ms * 1e-3)
        head = self.world.head
        out: dict[str, Vec | None] = {}
        for eye in ("left", "right"):
            p = np.mean([head.apex_mm(eye, float(t)) for t in ts], axis=0)
            t_mid = float(ts[len(ts) // 2])
            visible = head.in_view(t_mid) and not head.eye_hidden(eye, t_mid)
            if visible and self.sees(p):
                out[eye] = p + self._bias.at(p) + self._rng.normal(size=3) * self._sigma
            else:
                out[eye] = None
        return EyeEstimate(t_stamp_s, self.side, out["left"], out["right"])

    async def estimate(self, t_start_s: float, t_stamp_s: float) -> EyeEstimate:
        """The estimate from the frame exposed from `t_start_s` (called at the exposure's end),
        stamped `t_stamp_s` (the image twin renders and tracks here)."""
        return self.measure(t_start_s, t_stamp_s)

    async def run(self, state: SharedState) -> None:
        slot = state.eye_left if self.side == "left" else state.eye_right
        health = state.device(self.name)
        health.link = "up"
        loop = asyncio.get_running_loop()
        exposure = self.cfg.exposure_ms * 1e-3
        delivery = self.cfg.delivery_ms * 1e-3
        # the two cameras run free of each other: offset the right one by half a frame
        phase = 0.5 / self.cfg.fps if self.side == "right" else 0.0

        def publish(est: EyeEstimate) -> None:
            slot.put(est, self.clock.now())
            health.samples += 1
            health.last_t_s = est.t_s

        async for t in self._periodic(self.cfg.fps, phase):
            await self.clock.sleep_until(t + exposure)  # the frame is complete
            est = await self.estimate(t, self.camera_clock.stamp(t + 0.5 * exposure))
            loop.call_at(max(t + exposure + delivery, self.clock.now()), publish, est)


class SimPupilCameras(SimDevice):
    """The inline (230 fps) and offset (140 fps) pupil cameras with the stereo tracker, at the
    measurement level. Lateral position comes from the inline camera at its rate; depth needs the
    offset camera and is held between its frames (zero-order hold, paper §III-B). Each is the
    truth averaged over its frame's exposure (the pupil relative to the focal point: the eye's
    motion and the scanner's). The pupil is found only while it lies within the inline camera's
    field and depth range. An estimate carries the inline frame's mid-exposure time as the host
    sees it (`CameraClock`) and arrives after readout, transfer and processing from the exposure's
    end; an offset frame's depth is used from the same point of its own chain on."""

    name = "pupil_cameras"

    def __init__(self, world: SimWorld, clock: Clock, rng_index: int) -> None:
        super().__init__(world, clock)
        self.cfg: PupilCameraConfig = world.cfg.sim.pupil_camera
        self._rng = world.rng(rng_index)
        self._sigma = _noise_sigma(self.cfg.lateral_precision_um, self.cfg.axial_precision_um)
        bias = _noise_sigma(self.cfg.lateral_bias_um, self.cfg.axial_bias_um)
        self._bias = BiasField(bias, self.cfg.bias_length_mm, self._rng)
        self._depth_mm: float | None = None  # latest depth from the offset camera (held)
        self.camera_clock = CameraClock(
            self.cfg.clock_offset_ms, self.cfg.clock_jitter_ms,
            world.rng(rng_index + CLOCK_RNG_OFFSET),
        )

    def _focal(self, t_s: float) -> Vec:
        self.world.advance(t_s)
        return self.world.focal_point_mm()

    async def _exposed(self, t_start_s: float, exposure_s: float) -> Vec | None:
        """Expose from `t_start_s` (now) for `exposure_s`: the target eye's pupil relative to the
        focal point averaged over the exposure, if the inline camera sees it (returns at the
        exposure's end)."""
        w = self.world
        with w.lock:
            focal_start = self._focal(t_start_s)
        await self.clock.sleep_until(t_start_s + exposure_s)
        with w.lock:
            focal = 0.5 * (focal_start + self._focal(t_start_s + exposure_s))
            t_mid = t_start_s + 0.5 * exposure_s
            if not w.head.in_view(t_mid) or w.head.pupil_covered(t_mid):
                return None  # no face, or the lid over the pupil (sim/behaviour.py)
            if w.head.eye_hidden(w.target_eye, t_mid):
                return None
            ts = _exposure_times(t_start_s, exposure_s)
            pupil = np.mean([w.head.pupil_mm(w.target_eye, float(t)) for t in ts], axis=0)
        rel = pupil - focal
        c = self.cfg
        if abs(rel[1]) > c.half_field_y_mm or abs(rel[2]) > c.half_field_z_mm:
            return None
        if abs(rel[0]) > c.axial_range_mm:
            return None
        return rel

    async def _offset_camera(self) -> None:
        loop = asyncio.get_running_loop()
        exposure = self.cfg.offset_exposure_ms * 1e-3
        delivery = self.cfg.offset_delivery_ms * 1e-3

        def arrive(depth: float | None) -> None:
            self._depth_mm = depth

        async for t in self._periodic(self.cfg.offset_fps, 0.25 / self.cfg.offset_fps):
            rel = await self._exposed(t, exposure)
            depth = None
            if rel is not None:
                depth = float(rel[0] + self._bias.at(rel)[0] + self._rng.normal() * self._sigma[0])
            loop.call_at(t + exposure + delivery, arrive, depth)

    async def run(self, state: SharedState) -> None:
        health = state.device(self.name)
        health.link = "up"
        loop = asyncio.get_running_loop()
        exposure = self.cfg.inline_exposure_ms * 1e-3
        delivery = self.cfg.inline_delivery_ms * 1e-3
        nan3 = np.full(3, np.nan)

        def publish(t_stamp: float, lateral: Vec | None) -> None:
            depth = self._depth_mm
            if lateral is None or depth is None:
                est = PupilEstimate(t_stamp, False, nan3)
            else:
                est = PupilEstimate(t_stamp, True, np.array([depth, lateral[0], lateral[1]]))
            state.pupil.put(est, self.clock.now())
            health.samples += 1
            health.last_t_s = t_stamp

        offset_task = asyncio.ensure_future(self._offset_camera())
        try:
            async for t in self._periodic(self.cfg.inline_fps):
                if offset_task.done():
                    offset_task.result()  # re-raise the offset camera's failure
                rel = await self._exposed(t, exposure)
                lateral = None
                if rel is not None:
                    noisy = rel + self._bias.at(rel) + self._rng.normal(size=3) * self._sigma
                    lateral = noisy[1:]
                stamp = self.camera_clock.stamp(t + 0.5 * exposure)
                loop.call_at(t + exposure + delivery, publish, stamp, lateral)
        finally:
            offset_task.cancel()
            await asyncio.gather(offset_task, return_exceptions=True)
