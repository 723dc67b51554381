"""The two Intel RealSense D415 eye cameras over librealsense (pyrealsense2): `RealSenseCamera`, a
`Camera` (hw/frames.py) of 848 × 480 left-IR + depth frames (SPEC §1), live from the camera with
the configured serial number or played back from a `.db3` that librealsense recorded; and
`check()`, which `octbot check` runs.

The camera is driven at the sensor level — device → its depth sensor ("Stereo Module") → the
depth (z16, index 0) and left-IR (y8, index 1) profiles opened together → `start(callback)` —
not through `rs.pipeline`, which cannot take a software device: librealsense's own software
device (the tests' camera), a playback and a real D415 all go through this same code.

Discovery. A live camera is the device among `context.query_devices()` whose serial number is
the configured one; anything else is one line naming the serials that are there. librealsense
2.54+ keeps a software device added with `software_device.add_to(ctx)` in the context by a weak
pointer to a device-info that nothing else holds (rs.cpp `rs2_context_add_software_device`), so
it drops out of `query_devices()` as soon as `add_to` returns; the tests hold on to the
device-info the context announces (tests/realsense_fakes.py), and the driver then finds the
software device exactly as it finds a real one. A playback is the device `ctx.load_device()`
returns (a second lookup through `query_devices()` would open the file a second time: each
`create_device()` of a playback device-info is a new reader).

Frames. librealsense calls back on its own threads, one frame per stream. The callback copies
the pixels out at once (librealsense reuses a frame's memory once the callback returns, and a
real device stalls when its frame pool runs dry), pairs depth and IR by frame number — one
exposure of the stereo pair gives both, with the same number; librealsense's own syncer pairs
them the same way (src/core/matcher-factory.cpp, `create_DI_matcher`) — and hands the pair to the
asyncio loop with `call_soon_threadsafe`. Everything with state (timestamps, counters, the
frame for `read()`) then happens on the loop's thread, in arrival order.

Dropped frames (`dropped_frames`): gaps in the frame numbers (`SequenceCounter`: frames the
host never got, or one stream's half without its mate), plus frames this driver overwrote
because the consumer had not read the one before (live, only the newest frame is kept). A frame
number repeated (a frozen camera) is delivered again — the consumer decides what it means
(tracking/frame_checks.py) — and is neither a gap nor, when overwritten by its own repeat, a
drop: no frame was lost.

Time (see hw/frames.py). `t_hw_s` is the frame's `sensor_timestamp` metadata where the device
gives it: the middle of the exposure on the camera's clock, in µs (rs_frame.h;
librealsense #11873 measured it against an LED flash), which is what `t_s` is meant to be.
Without metadata (a kernel without librealsense's UVC metadata support) it is
`get_timestamp()` (ms) in whatever domain librealsense has: the camera clock
(`hardware_clock`: when readout started), or host time (`system_time`, `global_time`) — the
domain is in `timestamp_source` and in `check()`'s line, because with host time `t_s` is the
arrival less `min_delay_s`, not the exposure. The D400's 32-bit µs counter wraps every 71.6 min
(librealsense #2516): unwrapped here. `t_host_s` is `clock.now()` when the pair was complete (on
librealsense's thread where the clock allows it, else when the loop took it); `t_s` maps
`t_hw_s` onto the daemon's clock through `ClockMap`.

Playback: non-real-time (`set_real_time(False)`: librealsense waits for each callback before it
reads on), and the callback waits until `read()` has taken the frame before it returns, so a
replay delivers every recorded frame, in order, whatever the consumer's pace: deterministic.
`t_s` of a replay keeps the recorded spacing: `t_hw_s` plus one offset fixed at the first frame
(there is no live delivery to learn a clock map from). The end of the file is `PlaybackEnded`,
a `DeviceFault`: a consumer that treats any fault as the end of the device is right, and one
that wants to tell a finished replay from a broken camera can.

Faults (`DeviceFault`, one line each, from `connect()` or `read()`): no camera with the serial
(the serials found listed), no 848 × 480 depth + IR mode at the configured rate, intrinsics that
differ from the configured ones, an option the camera refuses, no frame for `timeout_s`
("… (disconnected?)"), the device removed (librealsense's devices-changed callback: the next
`read()` raises at once rather than after the timeout), the playback's end.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import pyrealsense2 as rs
from numpy.typing import NDArray

from octbot.camera import Intrinsics
from octbot.clock import Clock
from octbot.config import RealSenseBackend
from octbot.hw.frames import ClockMap, Frame, SequenceCounter
from octbot.hw.protocols import AsyncContext, DeviceFault

log = logging.getLogger(__name__)

Side = Literal["left", "right"]

# SPEC §1: the eye cameras stream 848 × 480 IR + depth (the D415's depth mode with the widest
# field at its closest range: min-Z 310 mm at 848 × 480, rig-figures §5)
WIDTH_PX = 848
HEIGHT_PX = 480
DEPTH_INDEX = 0  # librealsense's depth stream index
IR_INDEX = 1  # the left imager: the D415 computes depth from its viewpoint (frames.Frame)

# The configured intrinsics (the unit's, from `octbot calibrate cameras` or the camera's own
# report) may differ from the stream's by this much in fx, fy, cx, cy. 2 px of 600 px focal is
# 0.3 %: at the eye's 0.4 m that shifts a point 30 mm off axis by 0.1 mm, below the tracker's own
# error (rig-figures §5: 0.55 mm RMS depth at 0.5 m); more means another camera, another mode or
# a stale calibration (assumed).
INTRINSICS_TOLERANCE_PX = 2.0

# Opening: enumerate, open and start a D415 take about a second or two (librealsense's own
# figures vary with firmware); a USB link that has not answered in 10 s will not (assumed).
CONNECT_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0

# The D400's hardware timestamps are a 32-bit µs counter (librealsense #2516: it wraps after
# ≈ 1 h 11 min). A drop from within WRAP_MARGIN_US of the top to within it of zero is a wrap; any
# other step back is the camera restarting (ClockMap then restarts too). Frames are 1/6 s apart
# at the slowest mode, so 10 s is no stream (assumed).
WRAP_US = float(2**32)
WRAP_MARGIN_US = 10e6

# While the playback's callback waits for `read()` to take the frame before it, it looks this
# often at whether the camera is closing (a stop waits for the callback to return).
_PLAYBACK_POLL_S = 0.05

CHECK_FRAMES = 10

_SENSOR_TS = rs.frame_metadata_value.sensor_timestamp
_HW_DOMAINS = (rs.timestamp_domain.hardware_clock,)


class PlaybackEnded(DeviceFault):
    """The recording played to its end: every frame in it has been read."""


def intrinsics_from_rs(ri: rs.intrinsics) -> Intrinsics:
    """librealsense's intrinsics → ours (both: pixel centres at integer coordinates)."""
    return Intrinsics(
        int(ri.width), int(ri.height), float(ri.fx), float(ri.fy), float(ri.ppx), float(ri.ppy)
    )


def _undistorted(ri: rs.intrinsics) -> bool:
    """True for a stream `octbot.camera` models exactly: no distortion, or a distortion model with
    all coefficients zero (the D415's rectified depth and IR: Brown-Conrady, [0 0 0 0 0])."""
    return ri.model == rs.distortion.none or not any(float(c) for c in ri.coeffs)


def serial_of(dev: rs.device) -> str:
    return (
        dev.get_info(rs.camera_info.serial_number)
        if dev.supports(rs.camera_info.serial_number)
        else ""
    )


def find_device(ctx: rs.context, serial: str, name: str) -> rs.device:
    """The device in `ctx` with `serial`; else DeviceFault naming the serials there are."""
    found = []
    for dev in ctx.query_devices():
        s = serial_of(dev)
        if s == serial:
            return dev
        found.append(s or "?")
    there = ", ".join(sorted(found)) if found else "none"
    raise DeviceFault(f"{name}: no RealSense camera with serial {serial} (connected: {there})")


def _depth_scale_mm(sensor: rs.depth_sensor) -> float:
    """mm per depth unit. librealsense keeps the depth scale as a float32 in metres: its shortest
    decimal (what the firmware was set to, 0.001 on a D415 by default) is the value meant, not
    the float32's binary expansion (1.0000000474974513 mm)."""
    return float(str(np.float32(sensor.get_depth_scale()))) * 1000.0


class _Unwrap32:
    """The D400's 32-bit µs timestamps made monotonic across wraps (WRAP_US)."""

    def __init__(self) -> None:
        self._last: float | None = None
        self._wraps = 0

    def __call__(self, raw_us: float) -> float:
        if (
            self._last is not None
            and self._last > WRAP_US - WRAP_MARGIN_US
            and raw_us < WRAP_MARGIN_US
        ):
            self._wraps += 1
        self._last = raw_us
        return raw_us + self._wraps * WRAP_US


class _FixedOffset:
    """A replay's clock map: `t_hw` plus an offset fixed at the first frame (less `min_delay_s`,
    as ClockMap), so that the frames keep the recorded spacing."""

    def __init__(self, min_delay_s: float) -> None:
        self.min_delay_s = min_delay_s
        self._offset_s: float | None = None

    def to_host(self, t_hw_s: float, t_host_s: float) -> float:
        if self._offset_s is None:
            self._offset_s = t_host_s - t_hw_s
        return t_hw_s + self._offset_s - self.min_delay_s


class _DevicesChanged:
    """One devices-changed callback per librealsense context, fanned out to the cameras on it: a
    context keeps only the last callback set (rs.cpp `rs2_set_devices_changed_callback_cpp`
    replaces its one subscription), and two cameras may share a context."""

    _lock: ClassVar[threading.Lock] = threading.Lock()
    _by_context: ClassVar[dict[int, _DevicesChanged]] = {}

    def __init__(self, ctx: rs.context) -> None:
        self.ctx = ctx  # held: the id stays this context's while the entry exists
        self.listeners: list[Callable[[rs.event_information], None]] = []
        ctx.set_devices_changed_callback(self._dispatch)

    def _dispatch(self, ev: rs.event_information) -> None:
        with self._lock:
            listeners = list(self.listeners)
        for fn in listeners:
            try:
                fn(ev)
            except Exception:  # never into librealsense's thread
                log.exception("devices-changed listener failed")

    @classmethod
    def attach(cls, ctx: rs.context, fn: Callable[[rs.event_information], None]) -> None:
        with cls._lock:
            watch = cls._by_context.get(id(ctx))
        if watch is None:
            watch = cls(ctx)  # outside the lock: librealsense may call back at once
            with cls._lock:
                watch = cls._by_context.setdefault(id(ctx), watch)
        with cls._lock:
            watch.listeners.append(fn)

    @classmethod
    def detach(cls, ctx: rs.context, fn: Callable[[rs.event_information], None]) -> None:
        with cls._lock:
            watch = cls._by_context.get(id(ctx))
            if watch is None:
                return
            with contextlib.suppress(ValueError):
                watch.listeners.remove(fn)
            if watch.listeners:
                return
            del cls._by_context[id(ctx)]
        with contextlib.suppress(RuntimeError):  # a callback that does nothing replaces ours
            ctx.set_devices_changed_callback(lambda ev: None)


@dataclass
class _Half:
    """One stream's frame, copied out of librealsense."""

    frame_number: int
    data: NDArray[np.generic]
    t_hw_us: float
    hardware_clock: bool  # a 32-bit camera-clock timestamp (unwrapped on the loop's thread)
    with_metadata: bool  # timed by its sensor_timestamp metadata


class RealSenseCamera(AsyncContext):
    """One D415 (`side`), live by `backend.serial_<side>` or played from `backend.playback_<side>`
    when that names a file. `intrinsics`: the configured ones, checked against the stream's on
    connect (None: take the stream's — `check()`, which has no calibration to hold them to).
    `context`: the librealsense context to find the camera in (default: one of its own).
    `min_delay_s`: the fixed part of a frame's delay from mid-exposure to the host (ClockMap);
    default one frame period at `backend.fps` (assumed: the D415's rolling shutter reads a frame
    out over up to a frame period and its depth follows readout; the end-to-end latencies of
    rig-figures §5, 9–91 ms by different methods, are none of them the fixed part alone — the
    rig's figure comes from a measurement, and only shifts `t_s` by a constant)."""

    def __init__(
        self,
        name: str,
        backend: RealSenseBackend,
        side: Side,
        clock: Clock,
        intrinsics: Intrinsics | None,
        *,
        context: rs.context | None = None,
        min_delay_s: float | None = None,
        intrinsics_tolerance_px: float = INTRINSICS_TOLERANCE_PX,
    ) -> None:
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', not {side!r}")
        self.name = name
        self.backend = backend
        self.side = side
        self._clock = clock
        self._want = intrinsics
        # with None, a placeholder of the mode's size until connect() reads the stream's
        self.intrinsics = intrinsics or Intrinsics(WIDTH_PX, HEIGHT_PX, 1.0, 1.0, 0.0, 0.0)
        self._ctx_given = context
        self.min_delay_s = 1.0 / backend.fps if min_delay_s is None else min_delay_s
        self._tol_px = intrinsics_tolerance_px
        self.serial: str = getattr(backend, f"serial_{side}")
        self.playback_path: str = getattr(backend, f"playback_{side}")
        self.sync_mode: int = getattr(backend, f"sync_mode_{side}")
        # what connect() found, for check() and the log
        self.device_name = ""
        self.device_serial = ""
        self.depth_unit_mm = 1.0
        self.timestamp_source = ""
        self.warnings: list[str] = []
        self.frames_received = 0  # pairs handed to the loop (the latest kept for read())
        self._reset()

    # ---------------------------------------------------------------------------- state
    def _reset(self) -> None:
        self._ctx: rs.context | None = None
        self._device: rs.device | None = None
        self._sensor: rs.sensor | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None
        self._closing = threading.Event()
        self._pair_lock = threading.Lock()
        self._pending: dict[bool, _Half] = {}  # keyed by is-depth
        self._ts_kind: bool | None = None  # the first frame's: sensor_timestamp metadata or not
        self._slot = threading.Semaphore(1)  # playback: the one frame not yet read
        self._latest: Frame | None = None
        self._fault: str | None = None
        self._ended = False
        self._seq = SequenceCounter()
        self._overwritten = 0
        self._untimed = 0
        self._unwrap = _Unwrap32()
        self._map: ClockMap | _FixedOffset = (
            _FixedOffset(self.min_delay_s) if self.playback_path else ClockMap(self.min_delay_s)
        )
        self.frames_received = 0

    @property
    def dropped_frames(self) -> int:
        """Frames the camera made that `read()` never returned (sequence gaps, frames this driver
        overwrote for a slow consumer, frames without their timestamp)."""
        return self._seq.dropped + self._overwritten + self._untimed

    @property
    def source(self) -> str:
        """Where the frames come from, for messages."""
        if self.playback_path:
            return f"playback {self.playback_path}"
        return f"serial {self.serial}"

    # ---------------------------------------------------------------------------- connect
    async def connect(self) -> None:
        if self._sensor is not None:
            return
        self._reset()
        self.warnings = []
        self._loop = asyncio.get_running_loop()
        self._event = asyncio.Event()
        try:
            async with asyncio.timeout(CONNECT_TIMEOUT_S):
                await asyncio.to_thread(self._open)
        except TimeoutError:
            self._closing.set()  # _open tears down what it opened once it returns
            raise DeviceFault(
                f"{self.name}: {self.source} did not open within {CONNECT_TIMEOUT_S:.0f} s"
            ) from None

    def _open(self) -> None:
        """Find, configure and start the camera (a worker thread: librealsense blocks)."""
        try:
            self._open_inner()
        except DeviceFault:
            self._teardown()
            raise
        except Exception as exc:  # librealsense raises RuntimeError & co.: one line, ours
            self._teardown()
            raise DeviceFault(f"{self.name}: {self.source}: {exc}") from exc
        if self._closing.is_set():  # connect() gave up on us meanwhile
            self._teardown()

    def _open_inner(self) -> None:
        ctx = self._ctx_given if self._ctx_given is not None else rs.context()
        self._ctx = ctx
        if self.playback_path:
            dev = self._load_playback(ctx)
        else:
            dev = find_device(ctx, self.serial, self.name)
        self._device = dev
        self.device_serial = serial_of(dev)
        self.device_name = (
            dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else "RealSense"
        )
        _DevicesChanged.attach(ctx, self._on_devices_changed)
        try:
            sensor = dev.first_depth_sensor()
        except RuntimeError:
            raise DeviceFault(
                f"{self.name}: {self.source} ({self.device_name}) has no depth sensor"
            ) from None
        self.depth_unit_mm = _depth_scale_mm(sensor.as_depth_sensor())
        depth_p, ir_p = self._profiles(sensor)
        for which, p in (("depth", depth_p), ("IR", ir_p)):
            self._check_intrinsics(which, p.as_video_stream_profile().get_intrinsics())
        if self.playback_path:
            # a playback's options are what was recorded, and read-only
            self.warnings += self._recorded_options(sensor)
            dev.as_playback().set_status_changed_callback(self._on_playback_status)
        else:
            self._configure(sensor)
        self._sensor = sensor  # from here on, teardown stops and closes it
        sensor.open([depth_p, ir_p])
        sensor.start(self._on_frame)

    def _load_playback(self, ctx: rs.context) -> rs.device:
        path = Path(self.playback_path)
        if not path.is_file():
            raise DeviceFault(f"{self.name}: playback file {path} not found")
        try:
            dev = ctx.load_device(str(path))
        except RuntimeError as exc:
            raise DeviceFault(f"{self.name}: cannot play {path}: {exc}") from None
        dev.set_real_time(False)  # every frame, in order, at the consumer's pace
        recorded = serial_of(dev)
        if self.serial and recorded != self.serial:
            # another camera's recording would pair its frames with this camera's calibration
            ctx.unload_device(str(path))
            raise DeviceFault(
                f"{self.name}: {path} was recorded from serial {recorded or '?'}, "
                f"not serial_{self.side} = {self.serial}"
            )
        return dev

    def _profiles(self, sensor: rs.sensor) -> tuple[rs.stream_profile, rs.stream_profile]:
        want = {
            (rs.stream.depth, DEPTH_INDEX, rs.format.z16): None,
            (rs.stream.infrared, IR_INDEX, rs.format.y8): None,
        }
        rates: set[int] = set()
        for p in sensor.get_stream_profiles():
            if not p.is_video_stream_profile():
                continue
            v = p.as_video_stream_profile()
            key = (p.stream_type(), p.stream_index(), p.format())
            if key not in want or (v.width(), v.height()) != (WIDTH_PX, HEIGHT_PX):
                continue
            if p.stream_type() == rs.stream.depth:
                rates.add(p.fps())
            if p.fps() == self.backend.fps:
                want[key] = p
        depth_p = want[(rs.stream.depth, DEPTH_INDEX, rs.format.z16)]
        ir_p = want[(rs.stream.infrared, IR_INDEX, rs.format.y8)]
        if depth_p is None or ir_p is None:
            offered = ", ".join(str(r) for r in sorted(rates)) or "none"
            raise DeviceFault(
                f"{self.name}: {self.source} ({self.device_name}) has no {WIDTH_PX}x{HEIGHT_PX} "
                f"z16 depth + y8 IR({IR_INDEX}) at {self.backend.fps} fps "
                f"({WIDTH_PX}x{HEIGHT_PX} depth at: {offered} fps)"
            )
        return depth_p, ir_p

    def _check_intrinsics(self, which: str, ri: rs.intrinsics) -> None:
        got = intrinsics_from_rs(ri)
        if not _undistorted(ri):
            coeffs = " ".join(f"{float(c):g}" for c in ri.coeffs)
            raise DeviceFault(
                f"{self.name}: the {which} stream is distorted ({ri.model}, "
                f"[{coeffs}]); octbot's camera model has no distortion"
            )
        if self._want is None:
            self._want = got
            self.intrinsics = got
            return
        want = self._want
        if want.shape != got.shape:
            raise DeviceFault(
                f"{self.name}: configured intrinsics are {want.width_px}x"
                f"{want.height_px}, the camera's {which} stream is {got.width_px}x"
                f"{got.height_px}"
            )
        off = [
            f"{k} {getattr(want, k):.2f} vs {getattr(got, k):.2f}"
            for k in ("fx_px", "fy_px", "cx_px", "cy_px")
            if abs(getattr(want, k) - getattr(got, k)) > self._tol_px
        ]
        if off:
            raise DeviceFault(
                f"{self.name}: configured intrinsics differ from the camera's "
                f"{which} stream by more than {self._tol_px:g} px: "
                + ", ".join(off)
                + " (configured vs camera)"
            )

    # ---------------------------------------------------------------------------- options
    def _configure(self, sensor: rs.sensor) -> None:
        """Exposure, emitter, inter-camera sync: set, then read back. Exposure is required (the
        tracker's IR image depends on it); the emitter and the sync mode are warnings when the
        device has no such option — librealsense's software device (the tests) has only the
        options a test gives it, and other D400 models lack one or the other (a D405 has no
        projector); neither stops the frames, so the camera runs and `check()` shows the
        warning. A D415 has both (its projector; its sync connector, rig-figures §5). A value the
        device refuses or does not keep is a fault either way."""
        b = self.backend
        if b.exposure_us == 0:
            self._set(sensor, rs.option.enable_auto_exposure, 1.0, required=True)
        else:
            # auto-exposure off first: on a D400, writing the exposure while auto-exposure is on
            # turns it off by itself (option.cpp auto_disabling_control), but say so explicitly
            self._set(sensor, rs.option.enable_auto_exposure, 0.0, required=True)
            self._set(sensor, rs.option.exposure, float(b.exposure_us), required=True)
        self._set(
            sensor, rs.option.emitter_enabled, 1.0 if b.emitter_enabled else 0.0, required=False
        )
        self._set(sensor, rs.option.inter_cam_sync_mode, float(self.sync_mode), required=False)

    def _set(self, sensor: rs.sensor, option: rs.option, value: float, *, required: bool) -> None:
        label = option.name
        if not sensor.supports(option):
            msg = f"{self.name}: {self.source} ({self.device_name}) has no {label} option"
            if required:
                raise DeviceFault(msg)
            self.warnings.append(msg + f"; {label} = {value:g} not set")
            log.warning("%s; %s = %g not set", msg, label, value)
            return
        try:
            sensor.set_option(option, value)
            got = sensor.get_option(option)
            step = sensor.get_option_range(option).step
        except RuntimeError as exc:
            raise DeviceFault(f"{self.name}: {label} = {value:g} refused: {exc}") from None
        if abs(got - value) > max(0.5 * step, 1e-6):
            raise DeviceFault(f"{self.name}: {label} set to {value:g} reads back {got:g}")

    def _recorded_options(self, sensor: rs.sensor) -> list[str]:
        """A replay cannot set options: say where the recording differs from the config."""
        b = self.backend
        wanted = [(rs.option.enable_auto_exposure, 1.0 if b.exposure_us == 0 else 0.0)]
        if b.exposure_us != 0:
            wanted.append((rs.option.exposure, float(b.exposure_us)))
        wanted.append((rs.option.emitter_enabled, 1.0 if b.emitter_enabled else 0.0))
        out = []
        for option, value in wanted:
            if sensor.supports(option):
                got = sensor.get_option(option)
                if abs(got - value) > 1e-6:
                    label = option.name
                    out.append(
                        f"{self.name}: {self.playback_path} was recorded with {label} = "
                        f"{got:g}, the config says {value:g}"
                    )
        return out

    # ---------------------------------------------------------------------------- frames
    def _post(self, fn: Callable[..., None], *args: object) -> None:
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody to tell
            loop.call_soon_threadsafe(fn, *args)

    def _on_frame(self, f: rs.frame) -> None:
        """librealsense's thread: copy, pair, hand over. Never raises into librealsense."""
        try:
            self._take(f)
        except Exception as exc:
            log.exception("%s: frame callback failed", self.name)
            self._post(self._fail, f"{self.name}: frame callback failed: {exc}")

    def _take(self, f: rs.frame) -> None:
        if self._closing.is_set():
            return
        t_host_s = self._clock.now() if self._clock.thread_safe else None
        is_depth = f.get_profile().stream_type() == rs.stream.depth
        n = int(f.get_frame_number())
        # a copy: librealsense reuses the frame's memory once this callback returns
        data = np.array(np.asanyarray(f.get_data()), copy=True)
        with_md = f.supports_frame_metadata(_SENSOR_TS)
        if with_md:
            t_hw_us, hw_clock = float(f.get_frame_metadata(_SENSOR_TS)), True
        else:
            t_hw_us = float(f.get_timestamp()) * 1000.0
            hw_clock = f.get_frame_timestamp_domain() in _HW_DOMAINS
        half = _Half(n, data, t_hw_us, hw_clock, with_md)
        with self._pair_lock:
            if self._ts_kind is None and not is_depth:
                self._ts_kind = with_md
                self.timestamp_source = (
                    "sensor_timestamp metadata (mid-exposure, camera clock)"
                    if with_md
                    else f"get_timestamp ({f.get_frame_timestamp_domain().name})"
                )
            mate = self._pending.get(not is_depth)
            if mate is None or mate.frame_number != n:
                # the first of the two; one left waiting lost its mate (the gap shows it)
                self._pending[is_depth] = half
                return
            del self._pending[not is_depth]
        depth, ir = (half, mate) if is_depth else (mate, half)
        if ir.with_metadata != self._ts_kind:
            # a frame timed otherwise than the stream's first would break the clock map
            self._post(self._count_untimed)
            return
        if self.playback_path:
            # back-pressure: the replay waits until read() took the frame before
            while not self._slot.acquire(timeout=_PLAYBACK_POLL_S):
                if self._closing.is_set():
                    return
        self._post(self._arrive, depth, ir, t_host_s)

    def _count_untimed(self) -> None:
        self._untimed += 1

    def _arrive(self, depth: _Half, ir: _Half, t_host_s: float | None) -> None:
        """The loop's thread: time and count the pair, keep it for read()."""
        if self._closing.is_set():
            return
        if t_host_s is None:
            t_host_s = self._clock.now()
        t_hw_us = self._unwrap(ir.t_hw_us) if ir.hardware_clock else ir.t_hw_us
        t_hw_s = t_hw_us * 1e-6
        n = ir.frame_number
        self._seq.update(n)
        frame = Frame(
            camera=self.name,
            seq=n,
            t_s=self._map.to_host(t_hw_s, t_host_s),
            t_hw_s=t_hw_s,
            t_host_s=t_host_s,
            pixels=ir.data,  # type: ignore[arg-type]
            intrinsics=self.intrinsics,
            depth=depth.data,  # type: ignore[arg-type]
            depth_unit_mm=self.depth_unit_mm,
        )
        if self._latest is not None and self._latest.seq != n:
            self._overwritten += 1  # the consumer is slow: only the newest is kept
        self._latest = frame
        self.frames_received += 1
        self._wake()

    def _fail(self, msg: str) -> None:
        if self._fault is None:
            self._fault = msg
        self._wake()

    def _end(self) -> None:
        self._ended = True
        self._wake()

    def _wake(self) -> None:
        if self._event is not None:
            self._event.set()

    def _on_devices_changed(self, ev: rs.event_information) -> None:
        dev = self._device
        if dev is not None and not self._closing.is_set() and ev.was_removed(dev):
            self._post(self._fail, f"{self.name}: {self.source} ({self.device_name}) removed")

    def _on_playback_status(self, status: rs.playback_status) -> None:
        # STOPPED also follows our own stop on close: ignored then
        if status == rs.playback_status.stopped and not self._closing.is_set():
            self._post(self._end)

    async def read(self) -> Frame:
        if self._event is None or self._loop is None:
            raise DeviceFault(f"{self.name}: not connected")
        timeout_s = self.backend.timeout_s
        deadline = self._loop.time() + timeout_s
        while self._latest is None and self._fault is None and not self._ended:
            self._event.clear()
            try:
                async with asyncio.timeout_at(deadline):
                    await self._event.wait()
            except TimeoutError:
                raise DeviceFault(
                    f"{self.name}: no frame for {timeout_s:.1f} s (disconnected?)"
                ) from None
        if self._fault is not None:
            raise DeviceFault(self._fault)
        frame = self._latest
        if frame is None:
            raise PlaybackEnded(
                f"{self.name}: playback of {self.playback_path} ended after "
                f"{self.frames_received} frames"
            )
        self._latest = None
        if self.playback_path:
            self._slot.release()
        return frame

    # ---------------------------------------------------------------------------- close
    async def close(self) -> None:
        self._closing.set()
        if self._ctx is not None:
            _DevicesChanged.detach(self._ctx, self._on_devices_changed)
        if self._sensor is not None or self._device is not None:
            try:
                async with asyncio.timeout(STOP_TIMEOUT_S):
                    await asyncio.to_thread(self._teardown)
            except TimeoutError:
                log.error("%s: did not stop within %.0f s", self.name, STOP_TIMEOUT_S)
        if self._fault is None:
            self._fault = f"{self.name}: closed"
        self._wake()

    def _teardown(self) -> None:
        """Stop, close, unload (a worker thread). Each step may fail on a device already gone."""
        self._closing.set()  # a playback callback waiting for its slot returns
        sensor, self._sensor = self._sensor, None
        if sensor is not None:
            with contextlib.suppress(RuntimeError):
                sensor.stop()
            with contextlib.suppress(RuntimeError):
                sensor.close()
        if self._ctx is not None:
            _DevicesChanged.detach(self._ctx, self._on_devices_changed)
            if self.playback_path and self._device is not None:
                with contextlib.suppress(RuntimeError):
                    self._ctx.unload_device(str(Path(self.playback_path)))
        self._device = None


# ------------------------------------------------------------------------------- octbot check
async def check(backend: RealSenseBackend, clock: Clock, frames: int = CHECK_FRAMES) -> list[str]:
    """Open each eye camera alone, read `frames` frames, close it; one line per camera (and one
    per warning). DeviceFault, one line, when a camera cannot deliver them."""
    lines: list[str] = []
    for side in ("left", "right"):
        cam = RealSenseCamera(f"eye camera {side}", backend, side, clock, None)  # type: ignore[arg-type]
        await cam.connect()
        got: list[Frame] = []
        try:
            for _ in range(frames):
                got.append(await cam.read())
        except PlaybackEnded:
            raise DeviceFault(
                f"eye camera {side} ({cam.source}): the recording holds only "
                f"{len(got)} of the {frames} frames checked"
            ) from None
        finally:
            await cam.close()
        span_s = got[-1].t_hw_s - got[0].t_hw_s
        measured = f"{(len(got) - 1) / span_s:.1f}" if span_s > 0 else "?"
        k = cam.intrinsics
        what = (
            cam.source
            if not cam.playback_path
            else (f"{cam.source}, serial {cam.device_serial or '?'}")
        )
        lines.append(
            f"eye camera {side} ({what}, {cam.device_name}): {k.width_px}x{k.height_px} "
            f"depth+IR at {backend.fps} fps ({measured} measured), {len(got)} frames, "
            f"{cam.dropped_frames} dropped; depth unit {cam.depth_unit_mm:g} mm; fx {k.fx_px:.2f} "
            f"fy {k.fy_px:.2f} cx {k.cx_px:.2f} cy {k.cy_px:.2f} px; timestamps: "
            f"{cam.timestamp_source}"
        )
        lines.extend(cam.warnings)
    return lines
