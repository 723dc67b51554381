"""The pupil-camera driver (`hw/genicam.py`) through the real harvesters on genicam's simulated
GenTL producer (viky.cti: devices with serials "0", "1", "2"; RGBa8 or Mono8, 100…800 pixels a
side, 1…200 fps, a green, red or blue ball on white). Both cameras by serial, frames and their
times, settings written and read back, each refusal, a camera that stops or disappears, frames
a slow consumer lost, and a close that releases everything after each of them.

What the simulator cannot do, and so is not tested here: buffer timestamps (viky gives none, so
the device-timestamp path — GenTL ns or ticks over the tick frequency — runs only on a real
producer; the refusal of a producer without them is tested), exposure and trigger nodes (viky
has none: the refusal of a config that asks for them is tested), and incomplete buffers."""

from __future__ import annotations

import asyncio
import itertools
import re
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import cv2
import genicam
import numpy as np
import pytest

from octbot import config
from octbot.camera import Intrinsics
from octbot.clock import LoopClock, PreciseClock
from octbot.hw.frames import Camera
from octbot.hw.genicam import PIXEL_FORMATS, GenicamCamera, GenicamSystem, check, to_grey
from octbot.hw.protocols import DeviceFault
from waiting import wait_for_async

CTI = str(Path(genicam.__file__).parent / "viky.cti")
BACKEND: dict[str, object] = {
    "kind": "genicam",
    "producer": CTI,
    "inline_serial": "0",
    "offset_serial": "1",
    "inline_pixel_format": "Mono8",
    "offset_pixel_format": "RGBa8",  # viky's own format: converted to grey by the driver
    "inline_fps": 100.0,  # viky goes to 200 fps; 100 keeps a 2-core machine's reader ahead
    "offset_fps": 50.0,
    "inline_exposure_us": 2000.0,
    "offset_exposure_us": 2000.0,
    "inline_readout_transfer_ms": 2.9,
    "offset_readout_transfer_ms": 10.0,
    "trigger_source": "",
    "apply_exposure": False,  # viky has no ExposureTime
    "apply_frame_rate": True,
    "apply_trigger": False,  # nor TriggerMode
    "buffer_handling": "NewestOnly",
    "require_device_timestamps": False,  # nor buffer timestamps
    "timeout_s": 0.5,
}
BASE = config.load()
INLINE = Intrinsics.from_hfov(720, 540, 40.0)  # the BFS-U3-04S2M's frame (SPEC §1)
OFFSET = Intrinsics.from_hfov(640, 512, 40.0)  # the 13E4C's 1280 × 1024 is beyond viky's 800
GREEN_LUMA = round(0.587 * 255)  # viky's ball on serial "1" is pure green (0, 255, 0)
CONNECT_S = 10.0

# What a loaded 2-core CI machine may add to a wall-clock wait (a stall of a few hundred ms has
# been seen, tests/waiting.py): an upper bound on a timeout's firing allows this much.
STALL_S = 1.0


def backend(**changes: object) -> config.GenicamBackend:
    cfg = config.replace(BASE, rig={"pupil_cameras": {**BACKEND, **changes}})
    assert isinstance(cfg.rig.pupil_cameras, config.GenicamBackend)
    return cfg.rig.pupil_cameras


@pytest.fixture(autouse=True)
def released() -> object:
    """After every test, no producer is left loaded: each close released it."""
    yield
    assert not GenicamSystem._held, "a GenTL producer was left loaded"


@asynccontextmanager
async def connected(*cams: GenicamCamera) -> AsyncIterator[None]:
    try:
        await asyncio.wait_for(asyncio.gather(*(c.connect() for c in cams)), CONNECT_S)
        yield
    finally:
        for cam in cams:
            await asyncio.wait_for(cam.close(), CONNECT_S)


async def connect_fails(cam: GenicamCamera) -> str:
    """The one line a refused connect raises (and the camera closed again)."""
    with pytest.raises(DeviceFault) as info:
        await asyncio.wait_for(cam.connect(), CONNECT_S)
    await cam.close()
    text = str(info.value)
    assert "\n" not in text
    return text


async def test_both_cameras_by_serial_deliver_frames() -> None:
    system = GenicamSystem(backend(), LoopClock())
    inline, offset = system.camera("inline", INLINE), system.camera("offset", OFFSET)
    assert isinstance(inline, Camera)
    async with connected(inline, offset):
        both = await asyncio.gather(inline.read(), offset.read())  # both stream at once
        assert [f.camera for f in both] == ["pupil_inline", "pupil_offset"]
        inline_frames = [await inline.read() for _ in range(6)]
        offset_frames = [await offset.read() for _ in range(4)]
        for cam, got, k in ((inline, inline_frames, INLINE), (offset, offset_frames, OFFSET)):
            for f in got:
                assert f.camera == cam.name
                assert f.pixels.shape == k.shape and f.pixels.dtype == np.uint8
                assert f.depth is None and f.intrinsics is k
                assert f.t_s <= f.t_host_s
            seqs = [f.seq for f in got]
            assert seqs == sorted(set(seqs)), seqs  # strictly increasing
            assert all(b.t_s > a.t_s for a, b in itertools.pairwise(got))
        # no device timestamps: stamped at arrival, less the fixed delay (no exposure node)
        assert inline_frames[-1].t_hw_s == inline_frames[-1].t_host_s
        assert inline_frames[-1].age_s == pytest.approx(2.9e-3)
        assert offset_frames[-1].age_s == pytest.approx(10e-3)
        assert inline_frames[-1].pixels.std() > 0  # the ball on its background
        # RGBa8 → BT.601 luma: white stays 255, the green ball becomes 0.587 × 255
        assert set(np.unique(offset_frames[-1].pixels)) == {GREEN_LUMA, 255}
        # written and read back, as the driver reports it and as the node map has it
        s = inline.settings
        assert s is not None
        assert (s.serial, s.pixel_format, s.width_px, s.height_px) == ("0", "Mono8", 720, 540)
        assert (s.frame_rate_hz, s.buffer_handling, s.exposure_us) == (100.0, "NewestOnly", None)
        ia = offset.image_acquirer
        assert ia is not None
        nm = ia.remote_device.node_map
        assert (nm.PixelFormat.value, nm.Width.value, nm.Height.value) == ("RGBa8", 640, 512)
        assert nm.AcquisitionFrameRate.value == 50.0
        assert ia.data_streams[0].node_map.StreamBufferHandlingMode.value == "NewestOnly"
        assert inline.timestamps.startswith("host arrival")
    assert not system.loaded


def test_to_grey_formats() -> None:
    h, w = 6, 8
    # Mono8 with padded rows: copied out without the padding, in memory of its own
    mono = np.arange(h * w, dtype=np.uint8).reshape(h, w)
    padded = np.concatenate([mono, np.full((h, 3), 99, np.uint8)], axis=1).ravel()
    grey = to_grey(padded, "Mono8", w, h)
    assert np.array_equal(grey, mono) and not np.shares_memory(grey, padded)
    # colour: BT.601 luma of a red scene (OpenCV's 0.299 R + 0.587 G + 0.114 B)
    red = {
        "RGB8": (255, 0, 0),
        "BGR8": (0, 0, 255),
        "RGBa8": (255, 0, 0, 0),
        "BGRa8": (0, 0, 255, 0),
    }
    for fmt, px in red.items():
        data = np.tile(np.array(px, np.uint8), h * w)
        assert np.all(to_grey(data, fmt, w, h) == round(0.299 * 255)), fmt
    # Bayer: a red scene seen through each PFNC tile (named by its top-left pixel) comes out as
    # red's luma, a blue one as blue's — OpenCV's old Bayer names are shifted by a pixel
    tiles = {"BayerRG8": "RGGB", "BayerBG8": "BGGR", "BayerGR8": "GRBG", "BayerGB8": "GBRG"}
    for fmt, tile in tiles.items():
        for colour, luma in (("R", 0.299), ("B", 0.114)):
            mosaic = np.zeros((h, w), np.uint8)
            for (dy, dx), c in zip(((0, 0), (0, 1), (1, 0), (1, 1)), tile, strict=True):
                if c == colour:
                    mosaic[dy::2, dx::2] = 255
            got = to_grey(mosaic.ravel(), fmt, w, h)
            assert got.shape == (h, w)
            assert abs(float(got[2:-2, 2:-2].mean()) - luma * 255) < 1.0, (fmt, colour)
    assert set(PIXEL_FORMATS) == {"Mono8", "RGB8", "BGR8", "RGBa8", "BGRa8"} | {
        f"Bayer{t}8" for t in ("RG", "BG", "GR", "GB")
    }
    with pytest.raises(ValueError, match="hold no Mono8 image"):
        to_grey(np.zeros(10, np.uint8), "Mono8", w, h)
    assert cv2.COLOR_BayerRGGB2GRAY == cv2.COLOR_BayerBG2GRAY  # the shift the driver avoids


async def test_a_thread_safe_clock_is_read_when_the_frame_arrives() -> None:
    clock = PreciseClock()  # the daemon's: read in the worker, as the buffer arrives
    system = GenicamSystem(backend(), clock)
    cam = system.camera("inline", INLINE)
    async with connected(cam):
        before = clock.now()
        frame = await cam.read()
        after = clock.now()
    assert before <= frame.t_host_s <= after
    assert frame.t_s == pytest.approx(frame.t_host_s - 2.9e-3)


async def test_wrong_serial_names_the_serials_found() -> None:
    system = GenicamSystem(backend(inline_serial="7"), LoopClock())
    text = await connect_fails(system.camera("inline", INLINE))
    assert text == (
        f"pupil_inline (serial 7): no camera with serial '7'; {CTI} lists serials '0', '1', '2'"
    )


async def test_missing_producer_is_one_line_at_connect(tmp_path: Path) -> None:
    path = str(tmp_path / "Spinnaker_GenTL.cti")
    b = backend(producer=path)  # the config loads without the SDK
    text = await connect_fails(GenicamSystem(b, LoopClock()).camera("inline", INLINE))
    assert path in text and "Spinnaker SDK's GenTL producer" in text
    assert "/opt/spinnaker/lib/spinnaker-gentl/Spinnaker_GenTL.cti" in text
    with pytest.raises(DeviceFault, match="not found"):
        await asyncio.wait_for(check(b, LoopClock()), CONNECT_S)
    not_one = tmp_path / "notes.cti"
    not_one.write_text("not a library\n")
    text = await connect_fails(
        GenicamSystem(backend(producer=str(not_one)), LoopClock()).camera("inline", INLINE)
    )
    assert text.startswith(f"GenTL producer {not_one}: cannot load it")


@pytest.mark.parametrize(
    ("changes", "node"),
    [({"apply_exposure": True}, "ExposureTime"), ({"apply_trigger": True}, "TriggerMode")],
)
async def test_a_setting_asked_for_without_its_node_is_refused(
    changes: dict[str, object], node: str
) -> None:
    what = "exposure" if node == "ExposureTime" else "trigger"
    text = await connect_fails(
        GenicamSystem(backend(**changes), LoopClock()).camera("inline", INLINE)
    )
    assert text == (
        f"pupil_inline (serial 0): the camera has no node {node} ({what}); set apply_{what} = "
        f"false to leave the {what} as the camera has it"
    )


async def test_refused_settings() -> None:
    system = GenicamSystem(backend(), LoopClock())
    text = await connect_fails(system.camera("inline", Intrinsics.from_hfov(1280, 1024, 40.0)))
    assert text.startswith("pupil_inline (serial 0): cannot set Width = 1280:")
    assert "range 100 … 800" in text
    system = GenicamSystem(backend(inline_pixel_format="BayerRG8"), LoopClock())
    text = await connect_fails(system.camera("inline", INLINE))
    assert text.startswith("pupil_inline (serial 0): cannot set PixelFormat = 'BayerRG8'")
    assert text.endswith("(the camera offers RGBa8, Mono8)")
    # viky steps its rate by 1 fps: 1.5 reads back as 2, not rounding but another rate
    system = GenicamSystem(backend(inline_fps=1.5), LoopClock())
    text = await connect_fails(system.camera("inline", INLINE))
    assert (
        text
        == "pupil_inline (serial 0): AcquisitionFrameRate reads back 2 fps, not the 1.5 asked for"
    )


async def test_a_camera_that_stops_times_out_and_closes() -> None:
    system = GenicamSystem(backend(timeout_s=0.3), LoopClock())
    cam = system.camera("inline", INLINE)
    async with connected(cam):
        await cam.read()
        ia = cam.image_acquirer
        assert ia is not None
        ia.remote_device.node_map.AcquisitionStop.execute()  # the camera stops streaming
        with pytest.raises(DeviceFault) as info:
            for _ in range(3):  # a frame already delivered may still be waiting
                t0 = time.monotonic()
                await asyncio.wait_for(cam.read(), 5.0)
        elapsed = time.monotonic() - t0
        assert str(info.value) == "pupil_inline: no frame for 0.3 s"
        # never before the timeout; after it within STALL_S, what a loaded CI machine may add
        assert 0.3 <= elapsed < 0.3 + STALL_S
    # everything was released: the same camera opens again and streams
    async with connected(cam):
        assert (await cam.read()).pixels.shape == INLINE.shape


async def test_a_camera_that_disappears_is_a_fault_and_closes() -> None:
    system = GenicamSystem(backend(), LoopClock())
    cam, other = system.camera("inline", INLINE), system.camera("offset", OFFSET)
    async with connected(cam, other):
        await cam.read()
        ia = cam.image_acquirer
        assert ia is not None
        ia.device.module.close()  # the GenTL device handle goes away under the driver
        with pytest.raises(DeviceFault) as info:
            await asyncio.wait_for(cam.read(), 5.0)
        assert str(info.value).startswith("pupil_inline (serial 0): the camera failed: GenTL")
        assert "\n" not in str(info.value)
        await cam.close()  # after the error: no exception, and the other camera streams on
        assert cam.image_acquirer is None and system.loaded
        assert (await other.read()).pixels.shape == OFFSET.shape
    assert not system.loaded
    async with connected(cam):
        assert (await cam.read()).pixels.shape == INLINE.shape


async def test_a_cancelled_read_then_close_releases_within_its_bound() -> None:
    # 2 fps: the read waits in the worker's fetch when it is cancelled; the close queues behind
    # that fetch, which ends at its deadline (0.3 s) or with a frame, and then stops the stream,
    # which viky does at its next frame time (up to its 0.5 s frame period)
    system = GenicamSystem(backend(inline_fps=2.0, timeout_s=0.3), LoopClock())
    cam = system.camera("inline", INLINE)
    await asyncio.wait_for(cam.connect(), CONNECT_S)
    read = asyncio.create_task(cam.read())
    await asyncio.sleep(0.05)  # not the test's logic: only so that the fetch has begun
    read.cancel()
    t0 = time.monotonic()
    await asyncio.wait_for(cam.close(), 5.0)
    assert time.monotonic() - t0 < 0.3 + 0.5 + STALL_S
    assert read.cancelled()
    assert not system.loaded and cam.image_acquirer is None
    await cam.close()  # a second close is nothing


async def test_a_slow_consumer_counts_the_frames_it_missed() -> None:
    system = GenicamSystem(backend(), LoopClock())
    cam = system.camera("inline", INLINE)
    async with connected(cam):
        first = await cam.read()
        assert cam.dropped_frames == 0
        ia = cam.image_acquirer
        assert ia is not None
        stream = ia.data_streams[0].module
        base = stream.num_underrun
        # the consumer falls behind: NewestOnly overwrites what it does not take
        await wait_for_async(lambda: stream.num_underrun >= base + 3, 5.0, "3 overwritten frames")
        second = await cam.read()
        gap = second.seq - first.seq - 1
        assert gap >= 3
        assert cam.dropped_frames == gap  # the frame ids' gap and the producer's count agree


async def test_waiting_for_frames_leaves_other_threads_running() -> None:
    # genicam's bindings hold the GIL inside EventGetData: a fetch that waited there would hold
    # up every other thread for its whole wait (measured: 1 ms sleeps took 7-10 ms at the
    # median). The driver polls, so another thread's 1 ms sleeps stay near what they take with
    # no camera at all, measured first in the same test (1.2 ms at the median on an idle 2-core
    # machine): the bound is that baseline plus 3 ms, below the blocking wait's 6 ms and more.
    system = GenicamSystem(backend(inline_fps=20.0), LoopClock())  # the worker mostly waits
    cam = system.camera("inline", INLINE)

    def start_sleeper() -> tuple[list[float], threading.Event, threading.Thread]:
        gaps_s: list[float] = []
        done = threading.Event()

        def sleeper() -> None:
            last = time.perf_counter()
            while not done.is_set():
                time.sleep(0.001)
                now = time.perf_counter()
                gaps_s.append(now - last)
                last = now

        thread = threading.Thread(target=sleeper)
        thread.start()
        return gaps_s, done, thread

    def median(xs: list[float]) -> float:
        return sorted(xs)[len(xs) // 2]

    base, done, thread = start_sleeper()  # the baseline: the same thread, no camera
    await wait_for_async(lambda: len(base) >= 200, 10.0, "200 baseline sleeps")
    done.set()
    thread.join(5.0)
    async with connected(cam):
        await cam.read()
        gaps_s, done, thread = start_sleeper()
        try:
            for _ in range(8):  # 0.4 s of waiting for frames
                await asyncio.wait_for(cam.read(), 5.0)
        finally:
            done.set()
            thread.join(5.0)
    assert len(gaps_s) > 20
    assert median(gaps_s) < median(base) + 3e-3


async def test_one_producer_one_system_per_process() -> None:
    first = GenicamSystem(backend(), LoopClock())
    second = GenicamSystem(backend(), LoopClock())
    cam = first.camera("inline", INLINE)
    async with connected(cam):
        text = await connect_fails(second.camera("offset", OFFSET))
        assert text.startswith(f"GenTL producer {CTI} is already loaded by another GenicamSystem")
    other = second.camera("offset", OFFSET)
    async with connected(other):  # released with the first system's last camera
        await other.read()


async def test_a_producer_without_timestamps_is_refused_where_they_are_required() -> None:
    system = GenicamSystem(backend(require_device_timestamps=True), LoopClock())
    cam = system.camera("inline", INLINE)
    async with connected(cam):
        with pytest.raises(DeviceFault, match=r"^pupil_inline \(serial 0\): its buffers carry no "):
            await asyncio.wait_for(cam.read(), 5.0)


async def test_check_reports_both_cameras() -> None:
    lines = await asyncio.wait_for(check(backend(), LoopClock()), 3 * CONNECT_S)
    assert len(lines) == 2
    assert lines[0].startswith("pupil camera inline (pupil_inline, serial 0, Viky): Mono8 ")
    assert lines[1].startswith("pupil camera offset (pupil_offset, serial 1, Viky): RGBa8 ")
    for line, fps in zip(lines, ("100", "50"), strict=True):
        assert f"frame rate {fps} fps" in line and "exposure: no node (not set)" in line
        assert "buffers NewestOnly; 10 frames at " in line and " dropped, " in line
        assert line.endswith("timestamps: host arrival (the producer gives none)")
    with pytest.raises(DeviceFault, match="no camera with serial '9'"):
        await asyncio.wait_for(check(backend(offset_serial="9"), LoopClock()), 3 * CONNECT_S)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"offset_serial": "0"}, "inline_serial and offset_serial are both '0'"),
        ({"trigger_source": "Line0"}, "a trigger_source needs apply_trigger = true"),
        (
            {"apply_exposure": True, "inline_exposure_us": 20_000.0},
            "inline_exposure_us = 20000 does not fit the frame period (10000 µs at 100 fps)",
        ),
        ({"inline_pixel_format": "Mono16"}, "inline_pixel_format' must be one of"),
    ],
)
def test_config_refuses(changes: dict[str, object], message: str) -> None:
    with pytest.raises(config.ConfigError, match=re.escape(message)):
        backend(**changes)
