"""The pupil cameras over GenICam: harvesters on a GenTL producer (Spinnaker's on the rig), each
camera an `octbot.hw.frames.Camera`: the FLIR Blackfly S BFS-U3-04S2M inline (720 × 540 Mono8 at
230 fps) and the Blackfly BFLY-PGE-13E4C offset (colour, 140 fps; SPEC §1, rig-figures §4).

One Harvester per process. A GenTL producer is loaded once per process: a second Harvester that
loads the same .cti lists no devices at all (seen here with genicam's simulated producer, and
reported for real cameras: genicam/harvesters #223; DeepLabCut-live-GUI #76 moved to one shared
Harvester for that reason), and `Harvester.update()` invalidates every ImageAcquirer it made. So a
`GenicamSystem` owns the one Harvester: it loads the producer and lists the devices once, when the
first of its cameras connects, makes an ImageAcquirer per camera (by serial number), and resets
the Harvester when the last one closes. A second system on the same producer in this process is
refused with one line instead of finding no cameras.

Settings, through SFNC node names (what Spinnaker's GenTL producer exposes), in this order because
each bounds the next (the size and the exposure bound the frame rate): AcquisitionMode Continuous,
PixelFormat, Width/Height (the calibration's size, else refused), ExposureAuto Off + ExposureTime,
TriggerSelector FrameStart + TriggerMode/TriggerSource, AcquisitionFrameRateEnable +
AcquisitionFrameRate, and the data stream's StreamBufferHandlingMode. The backend's `apply_*`
say which groups the driver writes. A group asked for whose node the device lacks is refused at
connect with one line naming the node and the camera: nothing is skipped silently. A group not
asked for is left as the device has it, read back and reported (`check`), so a camera that does
not do what the config assumes is visible — the simulated producer of the tests (viky.cti) has no
exposure and no trigger nodes, so its configs say `apply_exposure = false`, and the rig's say
true. Three nodes that SFNC makes optional are written where present and otherwise taken as
absent for a reason: ExposureAuto (no auto exposure to turn off), TriggerSelector (a single
trigger), and the frame rate's enable switch (a rate node that is writable is in use); the enable
switch is AcquisitionFrameRateEnable on the Blackfly S, AcquisitionFrameRateEnabled with
AcquisitionFrameRateAuto on FLIR's first-generation cameras such as the 13E4C (as their node maps
list them, e.g. klecknerlab/simple_pyspin's Chameleon3 listing; forum/issue). Every value written
is read back; a float the device rounded by more than `READBACK_TOLERANCE` is refused.

Frames. Mono8 is copied out as it is; a Bayer or colour format becomes grey through OpenCV:
RGB/BGR(a) by its luma, Y = 0.299 R + 0.587 G + 0.114 B (ITU-R BT.601, `cv2.COLOR_*2GRAY`) —
brightness as the trackers' thresholds were made for on a mono image, no channel favoured — and
Bayer by OpenCV's bilinear demosaic followed by the same luma (`COLOR_Bayer*2GRAY`), which keeps
the full resolution that 2 × 2 binning would halve. PFNC names a Bayer tile by its top-left
pixel (BayerRG8: R G / G B); OpenCV's old constant names are shifted by a pixel (its BayerBG means
PFNC's BayerRG), so the driver uses OpenCV's explicit RGGB/BGGR/GRBG/GBRG aliases. The pixels are
copied out inside `with buffer:` and the buffer goes back to the producer however the copy ends.

Time. `t_hw_s` is the buffer's timestamp: GenTL's BUFFER_INFO_TIMESTAMP_NS where the producer has
it, else BUFFER_INFO_TIMESTAMP in ticks of the device's DEVICE_INFO_TIMESTAMP_FREQUENCY (or the
GigE Vision node GevTimestampTickFrequency). harvesters' own `Buffer.timestamp_frequency` is not
used: its last fallback reads an attribute the Buffer does not have (AttributeError with viky,
harvesters 1.4.3), and its `timestamp` turns "not available" into 0. A producer whose buffers
carry no timestamp (viky) is refused when `require_device_timestamps` (the rig: Spinnaker stamps
every buffer), else its frames are stamped at their arrival. `t_host_s` is `clock.now()` when
the buffer arrived (in the worker thread where the clock allows, else on the event loop just
after), and `t_s` maps `t_hw_s` onto the daemon's clock (`ClockMap`), less half the exposure and
the configured readout + transfer.

Dropped frames. `seq` is the buffer's frame id, the device's own counter, so every frame lost on
the way — overwritten in the producer (`buffer_handling = "NewestOnly"`, which hands the tracker
the latest frame instead of a queue of old ones), discarded as incomplete, or never sent — is a
gap (`SequenceCounter`). The producer's own counts (STREAM_INFO_NUM_UNDERRUN, and incomplete
buffers harvesters discarded) are the same frames seen from the host, not more of them (viky in
NewestOnly: each gap equals the growth of its underrun count), so `dropped_frames` is the larger
of the two counts since the first frame read, never their sum: a producer whose frame ids are
its own delivery count still shows its losses.

Threads. harvesters' objects are not meant to be used from two threads at once, so each camera
has one worker thread of its own: connect, every fetch and close run there, in order. A read that
is cancelled leaves its fetch to end at its deadline, and the camera's close queues behind it; a
close therefore never tears the acquirer down under a fetch. The acquirer is made in that worker,
not on the main thread, where harvesters would install its own SIGINT handler over the daemon's.

The GIL. genicam's bindings hold Python's GIL through every GenTL call, the wait in EventGetData
included, so harvesters' blocking fetch stalls every thread of the process while it waits
(measured here with viky: another thread's 1 ms sleeps took 7 ms at the median with harvesters'
default 1 ms waits, 10.5 ms with 10 ms waits; the control loop's 4 ms cycle would not survive
it). The worker therefore never waits inside the library: it asks the stream how many buffers
await delivery (STREAM_INFO_NUM_AWAIT_DELIVERY, which GenTL makes mandatory and which returns at
once), sleeps `POLL_S` between asks (a sleep lets the GIL go), and takes a buffer that is there
with EventGetData's timeout at 0 (measured: 1 ms sleeps of another thread then take 1.1 ms at
the median, 2.5-3.4 ms at the 99th percentile, as with no camera at all: 1.2 and 3.0). A producer
without that count is polled with a fetch that gives up at once. The price: a frame waits up to
`POLL_S` longer, and the sleeps' wake-ups cost CPU (≈ 45 µs each on the 2-core test machine).

Faults: no frame for `timeout_s` → `DeviceFault("pupil_inline: no frame for 0.5 s")`; a camera
that errors or disappears (a GenTL/GenApi exception, or any other from the library) → one-line
`DeviceFault`; a missing producer file → a `DeviceFault` at connect (not at config load, so
rig.toml loads on a machine without the SDK) naming the path and what to install. Close stops the
acquisition and releases the acquirer and, with the last camera, the producer, whatever failed
before; its own errors are logged, never raised.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, TypeVar

import cv2
import numpy as np
from genicam import genapi, gentl
from harvesters.core import Callback, Harvester, ImageAcquirer, ParameterKey, ParameterSet
from numpy.typing import NDArray

from octbot.camera import Intrinsics
from octbot.clock import Clock
from octbot.config import GenicamBackend
from octbot.hw.frames import ClockMap, Frame, SequenceCounter
from octbot.hw.protocols import AsyncContext, DeviceFault

log = logging.getLogger(__name__)
# harvesters logs through the logger of the first Harvester's config (a module global): ours, so
# its records reach the daemon's log and not a stream handler of its own; ERROR and above only,
# as it warns once per incomplete buffer, which the driver counts instead
_LIB_LOG = logging.getLogger(__name__ + ".harvesters")
_LIB_LOG.setLevel(logging.ERROR)

T = TypeVar("T")
Role = Literal["inline", "offset"]
ROLES: tuple[Role, ...] = ("inline", "offset")

SPINNAKER_CTI = "/opt/spinnaker/lib/spinnaker-gentl/Spinnaker_GenTL.cti"
GENICAM_ERRORS = (genapi.GenericException, gentl.GenericException)
# a float read back (exposure, frame rate) may differ from what was written by the device's
# rounding (the exposure steps with the sensor's line time): 1 % (assumed) is rounding, more is
# a setting the device did not take
READBACK_TOLERANCE = 0.01
# the worker's sleep between asking the stream for a buffer (see "The GIL"): a frame is taken up
# to 0.5 ms after it arrived (an eighth of the inline camera's 4.35 ms frame at 230 fps), for
# ≈2000 wake-ups a second at most (assumed balance)
POLL_S = 0.5e-3
# a fetch asked for a buffer that is there gives up after this (its EventGetData calls, each with
# a timeout of 0, are then spent): it holds the GIL in short calls only
FETCH_SPIN_S = 1e-4
CHECK_FRAMES = 10  # frames `check` reads from each camera

# PFNC pixel format → bytes per pixel, and OpenCV's conversion to grey (None: Mono8, copied)
_TO_GREY: dict[str, tuple[int, int | None]] = {
    "Mono8": (1, None),
    "BayerRG8": (1, cv2.COLOR_BayerRGGB2GRAY),
    "BayerBG8": (1, cv2.COLOR_BayerBGGR2GRAY),
    "BayerGR8": (1, cv2.COLOR_BayerGRBG2GRAY),
    "BayerGB8": (1, cv2.COLOR_BayerGBRG2GRAY),
    "RGB8": (3, cv2.COLOR_RGB2GRAY),
    "BGR8": (3, cv2.COLOR_BGR2GRAY),
    "RGBa8": (4, cv2.COLOR_RGBA2GRAY),
    "BGRa8": (4, cv2.COLOR_BGRA2GRAY),
}
PIXEL_FORMATS: tuple[str, ...] = tuple(_TO_GREY)


def to_grey(
    data: NDArray[np.uint8], pixel_format: str, width_px: int, height_px: int
) -> NDArray[np.uint8]:
    """A buffer's image as (rows, cols) uint8 grey, always in new memory (the buffer goes back
    to the producer). `data`: the image's bytes, row after row, each row possibly padded."""
    channels, code = _TO_GREY[pixel_format]
    line = width_px * channels
    if height_px <= 0 or data.size < height_px * line:
        raise ValueError(
            f"{data.size} bytes hold no {pixel_format} image of {width_px}x{height_px} pixels"
        )
    stride = data.size // height_px
    rows = data[: height_px * stride].reshape(height_px, stride)[:, :line]
    if code is None:
        return np.array(rows, dtype=np.uint8, copy=True)
    image = rows.reshape(height_px, width_px, channels) if channels > 1 else rows
    if stride != line:
        image = np.ascontiguousarray(image)
    return np.asarray(cv2.cvtColor(image, code), dtype=np.uint8)


def _one_line(exc: BaseException) -> str:
    """A library exception as one short line: GenApi's text up to its " : … thrown in node …"
    trailer (which repeats the node and names a C++ file)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text.split(" : ")[0].rstrip(". ")


@dataclass(frozen=True)
class GenicamSettings:
    """What a camera was set to, as read back after writing (None: the device has no such node;
    `*_set` False: the config left it as the device had it)."""

    serial: str
    model: str
    pixel_format: str
    width_px: int
    height_px: int
    exposure_us: float | None
    exposure_set: bool
    frame_rate_hz: float | None
    frame_rate_set: bool
    trigger: str | None  # "free-running", "TriggerSource Line0", or what an unset device has
    trigger_set: bool
    buffer_handling: str  # the stream's StreamBufferHandlingMode ("" : not read)

    def describe(self) -> str:
        def part(label: str, value: str | None, was_set: bool) -> str:
            if value is None:
                return f"{label}: no node (not set)"
            return f"{label} {value}" + ("" if was_set else " (not set: the device's)")

        exposure = None if self.exposure_us is None else f"{self.exposure_us:g} µs"
        rate = None if self.frame_rate_hz is None else f"{self.frame_rate_hz:g} fps"
        return ", ".join(
            [
                f"{self.pixel_format} {self.width_px}x{self.height_px}",
                part("exposure", exposure, self.exposure_set),
                part("frame rate", rate, self.frame_rate_set),
                part("trigger", self.trigger, self.trigger_set),
                f"buffers {self.buffer_handling or 'as the producer has them'}",
            ]
        )


@dataclass(frozen=True)
class _Raw:
    """One frame as the worker thread hands it over."""

    pixels: NDArray[np.uint8]
    seq: int
    t_hw_s: float | None  # None: the producer gives no timestamp
    t_host_s: float | None  # None: the clock is read on the event loop
    host_lost: int  # frames the producer overwrote or discarded since the first frame read


class _Counter(Callback):
    """Counts harvesters' INCOMPLETE_BUFFER events (buffers it discarded and re-queued)."""

    def __init__(self) -> None:
        self.count = 0

    def emit(self, context: object | None = None) -> None:
        self.count += 1


def _serial_of(info: Any) -> str:
    try:
        return str(info.serial_number)
    except GENICAM_ERRORS:
        return ""


class GenicamSystem:
    """The one Harvester of a process for a GenTL producer: loads it when the first of its
    cameras connects, makes the cameras' acquirers by serial number, and resets it when the last
    one closes. Its methods other than `camera()` run in the cameras' worker threads."""

    _held: ClassVar[dict[str, GenicamSystem]] = {}  # producer (real path) → the system holding it
    _held_lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, backend: GenicamBackend, clock: Clock) -> None:
        self.backend = backend
        self.clock = clock
        self._lock = threading.Lock()
        self._harvester: Harvester | None = None
        self._key = ""
        self._users = 0

    def camera(
        self, role: Role, intrinsics: Intrinsics, *, name: str | None = None
    ) -> GenicamCamera:
        return GenicamCamera(self, role, intrinsics, name=name)

    @property
    def loaded(self) -> bool:
        """Whether the producer is loaded (some camera of this system is open)."""
        return self._harvester is not None

    def serials(self) -> list[str]:
        """The serial numbers the producer listed (while loaded)."""
        h = self._harvester
        return [] if h is None else [_serial_of(d) for d in h.device_info_list]

    def open_device(self, serial: str, who: str) -> ImageAcquirer:
        """The acquirer of the camera with this serial number, exclusively opened."""
        with self._lock:
            if self._users == 0:
                self._load()
            self._users += 1
            try:
                return self._create(serial, who)
            except BaseException:
                self._release_locked()
                raise

    def close_device(self, ia: ImageAcquirer, who: str) -> None:
        """Stop and destroy an acquirer this system made (errors logged); the producer goes
        with the last one."""
        with self._lock:
            try:
                ia.stop()
            except Exception as exc:
                log.warning("%s: stopping the acquisition failed: %s", who, _one_line(exc))
            try:
                with ia:  # its __exit__ destroys it, once, however far that gets
                    pass
            except Exception as exc:
                log.warning("%s: releasing the camera failed: %s", who, _one_line(exc))
            self._release_locked()

    def _load(self) -> None:
        path = self.backend.producer
        if not os.path.isfile(path):
            raise DeviceFault(
                f"GenTL producer {path!r} not found: install the Spinnaker SDK's GenTL producer "
                f"(e.g. {SPINNAKER_CTI}) and name it in [rig.pupil_cameras] producer"
            )
        key = os.path.realpath(path)
        with self._held_lock:
            holder = self._held.get(key)
            if holder is not None and holder is not self:
                raise DeviceFault(
                    f"GenTL producer {path} is already loaded by another GenicamSystem in this "
                    "process (a second Harvester sees no cameras): make both cameras from one"
                )
            self._held[key] = self
        h = Harvester(config=ParameterSet({ParameterKey.LOGGER: _LIB_LOG}))
        try:
            h.add_file(path, check_existence=True, check_validity=True)
            h.update()
        except (OSError, *GENICAM_ERRORS) as exc:
            self._unload(h, key)
            raise DeviceFault(
                f"GenTL producer {path}: cannot load it ({_one_line(exc)}); is it a GenTL "
                f"producer (.cti) for this machine, e.g. {SPINNAKER_CTI}?"
            ) from None
        if not h.device_info_list:
            self._unload(h, key)
            raise DeviceFault(
                f"GenTL producer {path} lists no cameras (connected, powered, and not open in "
                "another program?)"
            )
        self._harvester, self._key = h, key

    def _create(self, serial: str, who: str) -> ImageAcquirer:
        h = self._harvester
        assert h is not None
        found = [d for d in h.device_info_list if _serial_of(d) == serial]
        if not found:
            listed = ", ".join(repr(s) for s in self.serials())
            raise DeviceFault(
                f"{who}: no camera with serial {serial!r}; {self.backend.producer} lists "
                f"serials {listed}"
            )
        config = ParameterSet(
            {ParameterKey.TIMEOUT_PERIOD_ON_UPDATE_EVENT_DATA_CALL: 0}  # ms: never wait in it
        )
        try:
            return h.create(found[0], config=config)
        except GENICAM_ERRORS as exc:
            raise DeviceFault(
                f"{who}: cannot open the camera (in use by another program?): {_one_line(exc)}"
            ) from None

    def _release_locked(self) -> None:
        self._users -= 1
        if self._users == 0 and self._harvester is not None:
            h, self._harvester = self._harvester, None
            self._unload(h, self._key)

    def _unload(self, h: Harvester, key: str) -> None:
        try:
            h.reset()
        except Exception as exc:
            log.warning("GenTL producer %s: unloading it failed: %s", key, _one_line(exc))
        with self._held_lock:
            if self._held.get(key) is self:
                del self._held[key]


def _role_config(backend: GenicamBackend, role: Role) -> tuple[str, str, float, float, float]:
    """(serial, pixel format, fps, exposure µs, readout + transfer ms) of one camera."""
    if role == "inline":
        return (
            backend.inline_serial,
            backend.inline_pixel_format,
            backend.inline_fps,
            backend.inline_exposure_us,
            backend.inline_readout_transfer_ms,
        )
    return (
        backend.offset_serial,
        backend.offset_pixel_format,
        backend.offset_fps,
        backend.offset_exposure_us,
        backend.offset_readout_transfer_ms,
    )


# how a config leaves a group of settings as the camera has it
_LEAVE_AS_IS = {
    "exposure": "set apply_exposure = false to leave the exposure as the camera has it",
    "frame_rate": "set apply_frame_rate = false to leave the frame rate as the camera has it",
    "trigger": "set apply_trigger = false to leave the trigger as the camera has it",
    "buffer_handling": 'set buffer_handling = "" to leave the producer\'s mode',
}


class _Device:
    """One camera's acquirer, used only from that camera's worker thread: open (configure and
    start), fetch, close."""

    def __init__(
        self, system: GenicamSystem, role: Role, name: str, size_px: tuple[int, int] | None
    ) -> None:
        self.system = system
        self.backend = system.backend
        self.clock = system.clock
        self.name = name
        self.size_px = size_px  # (width, height) the calibration is for; None: take the device's
        cfg = _role_config(self.backend, role)
        self.serial, self.pixel_format, self.fps, self.exposure_us, self.readout_ms = cfg
        self.who = f"{name} (serial {self.serial})"
        self.settings: GenicamSettings | None = None
        self.ia: ImageAcquirer | None = None
        self.timestamps = "not known before the first frame"
        self._ts_mode: str | None = None  # "ns" | "ticks" | "none", from the first frame
        self._tick_hz = 0.0
        self._own_seq = 0
        self._frame_ids = True
        self._incomplete = _Counter()
        self._underrun_ok = True
        self._await_count = True  # the producer counts buffers awaiting delivery
        self._lost_base: int | None = None
        self._closed = False

    @property
    def min_delay_s(self) -> float:
        """Mid-exposure to the host at best: half the exposure (as read back; 0 where the device
        has none) plus the configured readout and transfer."""
        exposure_us = (self.settings.exposure_us if self.settings else None) or 0.0
        return 0.5e-6 * exposure_us + 1e-3 * self.readout_ms

    # ---------------------------------------------------------------------------- open / close
    def open(self) -> None:
        if self._closed:
            raise DeviceFault(f"{self.name}: closed")
        self.ia = self.system.open_device(self.serial, self.who)
        try:
            self.settings = self._configure(self.ia)
            self.ia.add_callback(ImageAcquirer.Events.INCOMPLETE_BUFFER, self._incomplete)
            self.ia.start()
        except DeviceFault:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise DeviceFault(f"{self.who}: cannot start it: {_one_line(exc)}") from None
        log.info("%s: %s", self.who, self.settings.describe())

    def close(self) -> None:
        self._closed = True
        ia, self.ia = self.ia, None
        if ia is not None:
            self.system.close_device(ia, self.who)

    # ------------------------------------------------------------------------------- settings
    def _node(self, nm: Any, name: str, what: str) -> Any:
        if not nm.has_node(name):
            hint = _LEAVE_AS_IS.get(what)
            raise DeviceFault(
                f"{self.who}: the camera has no node {name} ({what.replace('_', ' ')})"
                + (f"; {hint}" if hint else "")
            )
        return getattr(nm, name)  # harvesters' node map has its nodes as attributes

    def _write(self, nm: Any, name: str, value: Any, what: str) -> Any:
        """Write a node (where it differs) and return what it reads back."""
        node = self._node(nm, name, what)
        try:
            if node.value != value:
                node.value = value
            got = node.value
        except GENICAM_ERRORS as exc:
            raise DeviceFault(
                f"{self.who}: cannot set {name} = {value!r}: {_one_line(exc)}{_allowed(node)}"
            ) from None
        if not isinstance(value, float) and got != value:  # floats: `_check_float`
            raise DeviceFault(f"{self.who}: {name} reads back {got!r}, not the {value!r} set")
        return got

    def _read(self, nm: Any, name: str) -> Any:
        """A node's value, or None where the device has none or it cannot be read."""
        if not nm.has_node(name):
            return None
        try:
            return getattr(nm, name).value
        except GENICAM_ERRORS:
            return None

    def _check_float(self, name: str, want: float, got: float, unit: str) -> float:
        if abs(float(got) - want) > READBACK_TOLERANCE * abs(want):
            raise DeviceFault(
                f"{self.who}: {name} reads back {float(got):g} {unit}, not the {want:g} asked for"
            )
        return float(got)

    def _configure(self, ia: ImageAcquirer) -> GenicamSettings:
        nm = ia.remote_device.node_map
        b = self.backend
        try:
            if nm.has_node("AcquisitionMode"):
                self._write(nm, "AcquisitionMode", "Continuous", "acquisition_mode")
            pixel_format = str(self._write(nm, "PixelFormat", self.pixel_format, "pixel_format"))
            if self.size_px is not None:
                want_w, want_h = self.size_px
                self._write(nm, "Width", want_w, "size")
                self._write(nm, "Height", want_h, "size")
            width = int(self._node(nm, "Width", "size").value)
            height = int(self._node(nm, "Height", "size").value)
            if self.size_px is not None and (width, height) != self.size_px:
                raise DeviceFault(
                    f"{self.who}: gives {width}x{height} pixels, the calibration (intrinsics) is "
                    f"for {self.size_px[0]}x{self.size_px[1]}"
                )
            exposure = self._exposure(nm)
            trigger = self._trigger(nm)
            rate = self._frame_rate(nm)
            handling = self._buffer_handling(ia)
        except DeviceFault:
            raise
        except GENICAM_ERRORS as exc:
            raise DeviceFault(f"{self.who}: cannot configure it: {_one_line(exc)}") from None
        return GenicamSettings(
            serial=self.serial,
            model=str(self._read(nm, "DeviceModelName") or ia.device.module.model),
            pixel_format=pixel_format,
            width_px=width,
            height_px=height,
            exposure_us=exposure,
            exposure_set=b.apply_exposure,
            frame_rate_hz=rate,
            frame_rate_set=b.apply_frame_rate,
            trigger=trigger,
            trigger_set=b.apply_trigger,
            buffer_handling=handling,
        )

    def _exposure(self, nm: Any) -> float | None:
        if not self.backend.apply_exposure:
            got = self._read(nm, "ExposureTime")
            return None if got is None else float(got)
        if nm.has_node("ExposureAuto"):  # SFNC-optional: absent, there is no auto to turn off
            self._write(nm, "ExposureAuto", "Off", "exposure")
        got = self._write(nm, "ExposureTime", float(self.exposure_us), "exposure")
        return self._check_float("ExposureTime", self.exposure_us, got, "µs")

    def _trigger(self, nm: Any) -> str | None:
        source = self.backend.trigger_source
        if not self.backend.apply_trigger:
            mode = self._read(nm, "TriggerMode")
            if mode is None:
                return None
            return "free-running" if mode == "Off" else f"TriggerMode {mode}"
        if nm.has_node("TriggerSelector"):  # SFNC-optional: absent, the one trigger is it
            self._write(nm, "TriggerSelector", "FrameStart", "trigger")
        # Spinnaker takes a TriggerSource only while TriggerMode is Off
        self._write(nm, "TriggerMode", "Off", "trigger")
        if not source:
            return "free-running"
        self._write(nm, "TriggerSource", source, "trigger")
        self._write(nm, "TriggerMode", "On", "trigger")
        return f"TriggerSource {source}"

    def _frame_rate(self, nm: Any) -> float | None:
        if not self.backend.apply_frame_rate:
            got = self._read(nm, "AcquisitionFrameRate")
            return None if got is None else float(got)
        free = not self.backend.trigger_source
        if nm.has_node("AcquisitionFrameRateAuto"):  # first-generation FLIR cameras
            self._write(nm, "AcquisitionFrameRateAuto", "Off", "frame_rate")
        for enable in ("AcquisitionFrameRateEnable", "AcquisitionFrameRateEnabled"):
            if nm.has_node(enable):
                # triggered, the trigger paces the frames and a rate limit would only drop some
                self._write(nm, enable, free, "frame_rate")
                break
        if not free:
            got = self._read(nm, "AcquisitionFrameRate")
            return None if got is None else float(got)
        got = self._write(nm, "AcquisitionFrameRate", float(self.fps), "frame_rate")
        rate = self._check_float("AcquisitionFrameRate", self.fps, got, "fps")
        # Spinnaker's resulting rate: what the exposure and the link allow of the one asked for
        resulting = self._read(nm, "AcquisitionResultingFrameRate")
        if resulting is not None:
            self._check_float("AcquisitionResultingFrameRate", self.fps, resulting, "fps")
        return rate

    def _buffer_handling(self, ia: ImageAcquirer) -> str:
        mode = self.backend.buffer_handling
        dnm = ia.data_streams[0].node_map
        if not mode:
            return str(self._read(dnm, "StreamBufferHandlingMode") or "")
        return str(self._write(dnm, "StreamBufferHandlingMode", mode, "buffer_handling"))

    # ----------------------------------------------------------------------------------- frames
    def fetch(self, timeout_s: float) -> _Raw:
        """The next whole frame, copied out; DeviceFault after `timeout_s` without one, or when
        the camera fails. Polls (see "The GIL"): never waits inside the library."""
        ia = self.ia
        if ia is None:
            raise DeviceFault(f"{self.name}: not connected")
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceFault(f"{self.name}: no frame for {timeout_s:g} s")
                if not self._awaiting(ia):
                    time.sleep(min(POLL_S, remaining))
                    continue
                # None: not signalled yet, or incomplete (discarded and counted); the sleep keeps
                # a producer whose count and events disagree from spinning until the deadline
                buf = ia.try_fetch(timeout=FETCH_SPIN_S)
                if buf is None:
                    time.sleep(min(POLL_S, remaining))
                    continue
                with buf:  # back to the producer however the copy ends
                    return self._take(buf)
        except DeviceFault:
            raise
        except Exception as exc:
            raise DeviceFault(f"{self.who}: the camera failed: {_one_line(exc)}") from None

    def _awaiting(self, ia: ImageAcquirer) -> bool:
        """Whether a buffer awaits delivery (True where the producer cannot say)."""
        if not self._await_count:
            return True
        try:
            return int(ia.data_streams[0].module.num_awaiting_delivery) > 0
        except GENICAM_ERRORS:
            self._await_count = False
            log.info("%s: the producer does not count buffers awaiting delivery", self.who)
            return True

    def _take(self, buf: Any) -> _Raw:
        t_host_s = self.clock.now() if self.clock.thread_safe else None
        settings = self.settings
        assert settings is not None
        payload = buf.payload
        components = [] if payload is None else payload.components
        if not components:
            raise DeviceFault(f"{self.who}: a buffer without an image in it")
        comp = components[0]
        got = (comp.data_format, comp.width, comp.height)
        want = (settings.pixel_format, settings.width_px, settings.height_px)
        if got != want:
            raise DeviceFault(
                f"{self.who}: a {got[0]} {got[1]}x{got[2]} frame; it was set to "
                f"{want[0]} {want[1]}x{want[2]}"
            )
        pixels = to_grey(comp.data, comp.data_format, comp.width, comp.height)
        module = buf.module
        return _Raw(pixels, self._seq(module), self._hw_time(module), t_host_s, self._lost())

    def _seq(self, module: Any) -> int:
        self._own_seq += 1
        if self._frame_ids:
            try:
                return int(module.frame_id)
            except GENICAM_ERRORS:
                self._frame_ids = False  # a count of our own: losses only from the producer's
                log.warning("%s: buffers carry no frame id", self.who)
        return self._own_seq

    def _hw_time(self, module: Any) -> float | None:
        if self._ts_mode is None:
            self._ts_mode, self._tick_hz = self._find_timestamps(module)
            if self._ts_mode == "none" and self.backend.require_device_timestamps:
                raise DeviceFault(
                    f"{self.who}: its buffers carry no timestamp (require_device_timestamps = "
                    "true; false stamps frames at their arrival)"
                )
        if self._ts_mode == "ns":
            return int(module.timestamp_ns) * 1e-9
        if self._ts_mode == "ticks":
            return int(module.timestamp) / self._tick_hz
        return None

    def _find_timestamps(self, module: Any) -> tuple[str, float]:
        try:
            if int(module.timestamp_ns) > 0:
                self.timestamps = "device (GenTL ns)"
                return "ns", 1e9
        except GENICAM_ERRORS:
            pass
        try:
            ticks = int(module.timestamp)
        except GENICAM_ERRORS:
            ticks = 0
        hz = self._tick_frequency_hz() if ticks > 0 else 0.0
        if hz > 0:
            self.timestamps = f"device ({hz:g} ticks/s)"
            return "ticks", hz
        self.timestamps = "host arrival (the producer gives none)"
        return "none", 0.0

    def _tick_frequency_hz(self) -> float:
        ia = self.ia
        assert ia is not None
        try:
            return float(ia.device.module.timestamp_frequency)
        except GENICAM_ERRORS:
            pass
        got = self._read(ia.remote_device.node_map, "GevTimestampTickFrequency")
        return 0.0 if got is None else float(got)

    def _lost(self) -> int:
        """Frames the producer overwrote (no free buffer) or harvesters discarded (incomplete)
        since the first frame read."""
        underrun = 0
        if self._underrun_ok and self.ia is not None:
            try:
                underrun = int(self.ia.data_streams[0].module.num_underrun)
            except GENICAM_ERRORS:
                self._underrun_ok = False
        total = underrun + self._incomplete.count
        if self._lost_base is None:
            self._lost_base = total
        return total - self._lost_base


def _allowed(node: Any) -> str:
    """What a node takes, for an error message ("" where that cannot be read)."""
    try:
        if hasattr(node, "symbolics"):
            return " (the camera offers " + ", ".join(str(s) for s in node.symbolics) + ")"
        return f" (range {node.min:g} … {node.max:g})"
    except Exception:
        return ""


class GenicamCamera(AsyncContext):
    """One pupil camera (`octbot.hw.frames.Camera`) of a `GenicamSystem`. `intrinsics` is the
    calibration; the camera is set to its size, and refused if it cannot give it."""

    def __init__(
        self,
        system: GenicamSystem,
        role: Role,
        intrinsics: Intrinsics,
        *,
        name: str | None = None,
    ) -> None:
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        self.name = name or f"pupil_{role}"
        self.role = role
        self.intrinsics = intrinsics
        self.dropped_frames = 0
        self._system = system
        self._clock = system.clock
        self._device: _Device | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._seq = SequenceCounter()
        self._clock_map = ClockMap(0.0)

    def __repr__(self) -> str:
        serial = _role_config(self._system.backend, self.role)[0]
        return f"GenicamCamera({self.name!r}, serial {serial!r})"

    @property
    def settings(self) -> GenicamSettings | None:
        """The settings as read back at connect (None before)."""
        return None if self._device is None else self._device.settings

    @property
    def timestamps(self) -> str:
        """Where `t_hw_s` comes from (known after the first frame)."""
        return "not connected" if self._device is None else self._device.timestamps

    @property
    def image_acquirer(self) -> ImageAcquirer | None:
        """harvesters' acquirer of this camera while connected (diagnostics and tests)."""
        return None if self._device is None else self._device.ia

    async def _call(self, fn: Callable[..., T], *args: Any) -> T:
        assert self._executor is not None
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    async def connect(self) -> None:
        if self._executor is not None:
            raise DeviceFault(f"{self.name}: already connected")
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=self.name)
        size = (self.intrinsics.width_px, self.intrinsics.height_px)
        # set before the open runs, so that a close (after a cancelled connect too) queues
        # behind it and releases whatever it opened
        self._device = _Device(self._system, self.role, self.name, size)
        self._seq = SequenceCounter()
        self.dropped_frames = 0
        try:
            await self._call(self._device.open)
        except BaseException:
            await self.close()
            raise
        self._clock_map = ClockMap(self._device.min_delay_s)

    async def read(self) -> Frame:
        device = self._device
        if device is None or self._executor is None:
            raise DeviceFault(f"{self.name}: not connected")
        raw = await self._call(device.fetch, self._system.backend.timeout_s)
        t_host_s = self._clock.now() if raw.t_host_s is None else raw.t_host_s
        t_hw_s = t_host_s if raw.t_hw_s is None else raw.t_hw_s
        self._seq.update(raw.seq)
        self.dropped_frames = max(self._seq.dropped, raw.host_lost)
        return Frame(
            camera=self.name,
            seq=raw.seq,
            t_s=self._clock_map.to_host(t_hw_s, t_host_s),
            t_hw_s=t_hw_s,
            t_host_s=t_host_s,
            pixels=raw.pixels,
            intrinsics=self.intrinsics,
        )

    async def close(self) -> None:
        device, executor = self._device, self._executor
        self._device = self._executor = None
        if executor is None:
            return
        try:
            if device is not None:
                await asyncio.get_running_loop().run_in_executor(executor, device.close)
        except Exception as exc:  # close_device logs its own; this is anything else
            log.warning("%s: close failed: %s", self.name, _one_line(exc))
        finally:
            executor.shutdown(wait=False)


async def _check_one(system: GenicamSystem, role: Role, clock: Clock) -> str:
    name = f"pupil_{role}"
    device = _Device(system, role, name, None)
    loop = asyncio.get_running_loop()
    executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"check-{name}")
    try:
        await loop.run_in_executor(executor, device.open)
        seq = SequenceCounter()
        lost = 0
        times: list[float] = []
        for _ in range(CHECK_FRAMES):
            raw = await loop.run_in_executor(executor, device.fetch, system.backend.timeout_s)
            t_host_s = clock.now() if raw.t_host_s is None else raw.t_host_s
            times.append(t_host_s if raw.t_hw_s is None else raw.t_hw_s)
            seq.update(raw.seq)
            lost = raw.host_lost
        settings = device.settings
        assert settings is not None
        span_s = times[-1] - times[0]
        rate = f"{(len(times) - 1) / span_s:.1f} fps" if span_s > 0 else "rate not measurable"
        return (
            f"pupil camera {role} ({name}, serial {settings.serial}, {settings.model}): "
            f"{settings.describe()}; {len(times)} frames at {rate}, "
            f"{max(seq.dropped, lost)} dropped, timestamps: {device.timestamps}"
        )
    finally:
        try:
            await loop.run_in_executor(executor, device.close)
        finally:
            executor.shutdown(wait=False)


async def check(backend: GenicamBackend, clock: Clock) -> list[str]:
    """Open each pupil camera alone, set it as configured (its size as it is: `check` has no
    calibration), read `CHECK_FRAMES` frames, and say what it does; DeviceFault with one line
    when something is wrong."""
    system = GenicamSystem(backend, clock)
    return [await _check_one(system, role, clock) for role in ROLES]
