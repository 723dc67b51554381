"""The D415 eye-camera driver (`hw/realsense.py`) on librealsense itself: a software device
(tests/realsense_fakes.py) found by its serial number in a librealsense context, its frames
injected from another thread as a camera's arrive; `.db3` files written by librealsense's
recorder and played back through the driver. The headline: a rendered head fed live, tracked,
recorded while live, replayed and tracked again — the same estimates to the last bit."""

from __future__ import annotations

import asyncio
import gc
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyrealsense2 as rs
import pytest

from octbot import config
from octbot.camera import Camera, Intrinsics, Pose
from octbot.clock import LoopClock, PreciseClock
from octbot.config import RealSenseBackend
from octbot.hw import frames
from octbot.hw.protocols import DeviceFault
from octbot.hw.realsense import (
    WRAP_US,
    PlaybackEnded,
    RealSenseCamera,
    check,
    intrinsics_from_rs,
)
from realsense_fakes import SoftwareD415, flat_frame, record_db3, rs_intrinsics
from waiting import wait_for_async

pytestmark = pytest.mark.timeout(60)

K = Intrinsics(848, 480, 605.0, 604.0, 421.25, 238.75)  # a D415's 848 × 480 depth, roughly
TIMEOUT_S = 0.3
BACKEND = {
    "kind": "realsense",
    "serial_left": "L415",
    "serial_right": "R415",
    "fps": 30,
    "exposure_us": 8000.0,
    "emitter_enabled": True,
    "sync_mode_left": 1,
    "sync_mode_right": 2,
    "timeout_s": TIMEOUT_S,
    "playback_left": "",
    "playback_right": "",
}


def backend(**kw: Any) -> RealSenseBackend:
    b = config.replace(config.load(), rig={"eye_cameras": {**BACKEND, **kw}}).rig.eye_cameras
    assert isinstance(b, RealSenseBackend)
    return b


class ManualClock:
    """A daemon clock the test sets: host arrival times exactly as a scenario needs them."""

    thread_safe = True
    virtual = False

    def __init__(self, t_s: float = 0.0) -> None:
        self.t_s = t_s

    def now(self) -> float:
        return self.t_s

    async def sleep_until(self, deadline_s: float, precise: bool = False) -> None:
        raise NotImplementedError  # the driver never sleeps on the clock


@asynccontextmanager
async def live(
    fake_kw: dict[str, Any] | None = None,
    intrinsics: Intrinsics | None = K,
    clock: Any = None,
    min_delay_s: float | None = None,
    **backend_kw: Any,
) -> AsyncIterator[tuple[RealSenseCamera, SoftwareD415]]:
    ctx = rs.context()
    fake = SoftwareD415(ctx, "L415", K, **(fake_kw or {}))
    cam = RealSenseCamera(
        "eye_camera_left",
        backend(**backend_kw),
        "left",
        clock or PreciseClock(),
        intrinsics,
        context=ctx,
        min_delay_s=min_delay_s,
    )
    await cam.connect()
    try:
        yield cam, fake
    finally:
        await cam.close()


async def feed(
    fake: SoftwareD415, n: int, t_hw_s: float | None = None, value: int | None = None, **kw: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Inject frame `n` from another thread (librealsense's callback then runs there)."""
    ir, depth = flat_frame(K, n if value is None else value)
    await asyncio.to_thread(
        fake.inject, ir, depth, n, 100.0 + n / 30 if t_hw_s is None else t_hw_s, **kw
    )
    return ir, depth


# ------------------------------------------------------------------------------- discovery
async def test_found_by_serial_configured_and_frames_copied_whole() -> None:
    async with live() as (cam, fake):
        assert isinstance(cam, frames.Camera)
        # set and read back through the library
        assert fake.option(rs.option.enable_auto_exposure) == 0.0
        assert fake.option(rs.option.exposure) == 8000.0
        assert fake.option(rs.option.emitter_enabled) == 1.0
        assert fake.option(rs.option.inter_cam_sync_mode) == 1.0
        assert cam.warnings == []
        assert cam.device_name == "Intel RealSense D415" and cam.depth_unit_mm == 1.0
        for n in (1, 2):
            ir, depth = await feed(fake, n)
            f = await cam.read()
            assert f.camera == "eye_camera_left" and f.seq == n
            assert f.pixels.dtype == np.uint8 and f.pixels.shape == (480, 848)
            assert f.depth is not None and f.depth.dtype == np.uint16
            assert np.array_equal(f.pixels, ir) and np.array_equal(f.depth, depth)
            assert f.intrinsics == K and f.depth_unit_mm == 1.0
            assert f.t_hw_s == pytest.approx(100.0 + n / 30, abs=1e-6)
        assert cam.timestamp_source.startswith("sensor_timestamp")
        assert cam.dropped_frames == 0


async def test_right_side_takes_its_own_serial_and_sync_mode() -> None:
    ctx = rs.context()
    fake = SoftwareD415(ctx, "R415", K)
    cam = RealSenseCamera(
        "eye_camera_right", backend(exposure_us=0), "right", PreciseClock(), K, context=ctx
    )
    async with cam:
        assert fake.option(rs.option.inter_cam_sync_mode) == 2.0
        assert fake.option(rs.option.enable_auto_exposure) == 1.0  # exposure_us = 0: auto


async def test_unknown_serial_is_one_line_listing_the_serials_found() -> None:
    ctx = rs.context()
    _a = SoftwareD415(ctx, "111", K)
    _b = SoftwareD415(ctx, "222", K)
    cam = RealSenseCamera("eye_camera_left", backend(), "left", PreciseClock(), K, context=ctx)
    with pytest.raises(DeviceFault) as e:
        await cam.connect()
    assert str(e.value) == (
        "eye_camera_left: no RealSense camera with serial L415 (connected: 111, 222)"
    )
    await cam.close()


async def test_no_camera_at_all() -> None:
    cam = RealSenseCamera(
        "eye_camera_left", backend(), "left", PreciseClock(), K, context=rs.context()
    )
    with pytest.raises(DeviceFault, match=r"serial L415 \(connected: none\)$"):
        await cam.connect()


async def test_wrong_resolution_refused_in_one_line() -> None:
    with pytest.raises(DeviceFault) as e:
        async with live(intrinsics=Intrinsics(640, 480, 605.0, 604.0, 319.5, 239.5)):
            pass
    assert str(e.value) == (
        "eye_camera_left: configured intrinsics are 640x480, the camera's depth stream is 848x480"
    )


async def test_intrinsics_beyond_tolerance_refused() -> None:
    off = Intrinsics(848, 480, 605.0 + 2.5, 604.0, 421.25, 238.75 - 1.0)
    with pytest.raises(DeviceFault, match=r"more than 2 px: fx_px 607.50 vs 605.00"):
        async with live(intrinsics=off):
            pass
    near = Intrinsics(848, 480, 605.0 + 1.5, 604.0 - 1.5, 421.25 + 1.9, 238.75)
    async with live(intrinsics=near) as (cam, _):
        assert cam.intrinsics == near  # within tolerance: the configured ones are used


async def test_distorted_stream_refused() -> None:
    with pytest.raises(DeviceFault, match="distorted"):
        async with live(fake_kw={"coeffs": (0.1, 0.0, 0.0, 0.0, 0.0)}):
            pass


async def test_no_mode_at_the_configured_rate() -> None:
    with pytest.raises(DeviceFault) as e:
        async with live(fake_kw={"stream_fps": (15, 30)}, fps=60):
            pass
    assert str(e.value) == (
        "eye_camera_left: serial L415 (Intel RealSense D415) has no 848x480 "
        "z16 depth + y8 IR(1) at 60 fps (848x480 depth at: 15, 30 fps)"
    )
    async with live(fake_kw={"stream_fps": (15, 30, 60)}, fps=60) as (cam, fake):
        await feed(fake, 1)
        assert (await cam.read()).seq == 1


async def test_missing_emitter_and_sync_are_warnings_missing_exposure_a_fault() -> None:
    async with live(fake_kw={"options": ("exposure",)}) as (cam, fake):
        assert [w.split(" has no ")[1] for w in cam.warnings] == [
            "emitter_enabled option; emitter_enabled = 1 not set",
            "inter_cam_sync_mode option; inter_cam_sync_mode = 1 not set",
        ]
        await feed(fake, 1)
        assert (await cam.read()).seq == 1  # and the frames flow
    with pytest.raises(DeviceFault, match="has no enable_auto_exposure option$"):
        async with live(fake_kw={"options": ("emitter", "sync")}):
            pass


async def test_refused_option_value_is_a_fault() -> None:
    with pytest.raises(DeviceFault, match=r"^eye_camera_left: exposure = 8000\.5 refused: "):
        async with live(exposure_us=8000.5):  # the D415's exposure step is 1 µs
            pass


# ------------------------------------------------------------------------------- frames
async def test_stops_delivering_is_a_fault_within_the_timeout() -> None:
    async with live() as (cam, fake):
        await feed(fake, 1)
        await cam.read()
        t0 = time.monotonic()
        with pytest.raises(DeviceFault) as e:
            await cam.read()
        elapsed_s = time.monotonic() - t0
        assert str(e.value) == "eye_camera_left: no frame for 0.3 s (disconnected?)"
        assert TIMEOUT_S - 0.01 <= elapsed_s < TIMEOUT_S + 1.0


async def test_frame_number_gaps_are_dropped_frames() -> None:
    async with live() as (cam, fake):
        seqs = []
        for n in (1, 2, 5, 6, 9):
            await feed(fake, n)
            seqs.append((await cam.read()).seq)
        assert seqs == [1, 2, 5, 6, 9]
        assert cam.dropped_frames == 4


async def test_slow_consumer_gets_the_newest_and_the_rest_count_as_dropped() -> None:
    async with live() as (cam, fake):
        for n in (1, 2, 3):
            await feed(fake, n)
        await wait_for_async(lambda: cam.frames_received == 3, 5.0, "three frames")
        f = await cam.read()
        assert f.seq == 3 and cam.dropped_frames == 2


async def test_half_without_its_mate_is_a_gap_and_either_order_pairs() -> None:
    async with live() as (cam, fake):
        ir1, _ = await feed(fake, 1, ir_first=True)
        f = await cam.read()
        assert f.seq == 1 and np.array_equal(f.pixels, ir1)
        await asyncio.to_thread(_inject_depth_only, fake, 2)  # frame 2's IR never comes
        _, depth3 = await feed(fake, 3)
        f = await cam.read()
        assert f.seq == 3 and np.array_equal(f.depth, depth3)
        assert cam.dropped_frames == 1


def _inject_depth_only(fake: SoftwareD415, n: int) -> None:
    _, depth = flat_frame(K, n)
    f = rs.software_video_frame()
    f.pixels, f.bpp, f.stride = depth, 2, depth.shape[1] * 2
    f.timestamp, f.domain, f.frame_number = 1.0, rs.timestamp_domain.hardware_clock, n
    f.profile = fake._profiles[(True, fake.fps)]
    f.depth_units = fake.depth_units_m
    fake.sensor.on_video_frame(f)


async def test_frozen_frames_are_delivered_and_not_counted_as_dropped() -> None:
    """A camera repeating a frame number (firmware stuck on one exposure): each repeat is
    delivered — tracking/frame_checks.py decides what a frozen frame means — and no frame was
    lost, so none is dropped, even when a repeat overwrites its own unread predecessor."""
    async with live() as (cam, fake):
        got = []
        for n in (1, 2, 2, 2, 3):
            await feed(fake, n, t_hw_s=100.0 + n / 30)
            got.append((await cam.read()).seq)
        assert got == [1, 2, 2, 2, 3] and cam.dropped_frames == 0
        for _ in range(2):
            await feed(fake, 3, t_hw_s=100.0 + 3 / 30)
        await wait_for_async(lambda: cam.frames_received == 7, 5.0, "the repeats")
        assert (await cam.read()).seq == 3 and cam.dropped_frames == 0


async def test_late_frame_is_stamped_with_its_exposure_not_its_arrival() -> None:
    clock = ManualClock()
    d = 1 / 30  # the default min_delay_s: one frame period
    async with live(clock=clock) as (cam, fake):
        assert cam.min_delay_s == pytest.approx(d)
        for n in range(1, 6):  # on time: arrival = exposure (+ the camera clock's offset 100 s)
            clock.t_s = n / 30
            await feed(fake, n, t_hw_s=100.0 + n / 30)
            f = await cam.read()
            assert f.t_s == pytest.approx(n / 30 - d, abs=1e-6)
        clock.t_s = 6 / 30 + 0.5  # frame 6 arrives half a second late
        await feed(fake, 6, t_hw_s=100.0 + 6 / 30)
        f = await cam.read()
        assert f.t_host_s == 6 / 30 + 0.5
        assert f.t_s == pytest.approx(6 / 30 - d, abs=1e-6)  # still its exposure
        assert f.age_s == pytest.approx(0.5 + d, abs=1e-6)


async def test_a_loop_clock_stamps_arrival_on_the_loop_thread() -> None:
    """LoopClock.now() needs the running loop: the driver reads it when the loop takes the pair,
    not on librealsense's thread. A given min_delay_s is the whole age of an on-time frame."""
    loop = asyncio.get_running_loop()
    async with live(clock=LoopClock(), min_delay_s=0.005) as (cam, fake):
        t0 = loop.time()
        await feed(fake, 1)
        f = await cam.read()
        assert t0 <= f.t_host_s <= loop.time()
        assert f.age_s == pytest.approx(0.005, abs=1e-9)


async def test_timestamps_without_metadata_use_the_frame_timestamp() -> None:
    async with live(fake_kw={"metadata": False}) as (cam, fake):
        await feed(fake, 1, t_hw_s=12.345678)
        f = await cam.read()
        assert cam.timestamp_source == "get_timestamp (hardware_clock)"
        assert f.t_hw_s == pytest.approx(12.345678, abs=1e-6)


async def test_the_32_bit_microsecond_counter_is_unwrapped() -> None:
    top_s = WRAP_US * 1e-6
    async with live() as (cam, fake):
        stamps = []
        for n, t in enumerate((top_s - 2 / 30, top_s - 1 / 30, top_s, top_s + 1 / 30), 1):
            await feed(fake, n, t_hw_s=t)  # the fake sends t mod 2³² µs, as a D415
            stamps.append((await cam.read()).t_hw_s)
        assert np.diff(stamps) == pytest.approx([1 / 30] * 3, abs=2e-6)
        assert stamps[-1] == pytest.approx(top_s + 1 / 30, abs=1e-6)


async def test_read_before_connect_and_after_close() -> None:
    cam = RealSenseCamera("eye_camera_left", backend(), "left", PreciseClock(), K)
    with pytest.raises(DeviceFault, match="not connected"):
        await cam.read()
    async with live() as (cam, _fake):
        pass
    with pytest.raises(DeviceFault, match="^eye_camera_left: closed$"):
        await cam.read()


# ------------------------------------------------------------------------------- geometry
@pytest.mark.parametrize(
    "model", [rs.distortion.brown_conrady, rs.distortion.none, rs.distortion.inverse_brown_conrady]
)
def test_deprojection_agrees_with_librealsense(model: rs.distortion) -> None:
    ri = rs_intrinsics(K, model)
    cam = Camera(intrinsics_from_rs(ri), Pose(np.eye(3), np.zeros(3)))
    rng = np.random.default_rng(3)
    uv = rng.uniform([0, 0], [847, 479], size=(50, 2))
    z_mm = rng.uniform(300, 1500, size=50)
    ours = cam.deproject(uv, z_mm)
    theirs = np.array(
        [
            rs.rs2_deproject_pixel_to_point(ri, list(p), float(z))
            for p, z in zip(uv, z_mm, strict=True)
        ]
    )
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-3)  # float32 inside librealsense


async def test_deprojection_on_the_stream_intrinsics_the_driver_reads() -> None:
    async with live(intrinsics=None) as (cam, fake):
        ri = fake._profiles[(True, 30)].get_intrinsics()
        assert cam.intrinsics == intrinsics_from_rs(ri)
        c = Camera(cam.intrinsics, Pose(np.eye(3), np.zeros(3)))
        for u, v, z in ((0.0, 0.0, 400.0), (847.0, 479.0, 350.0), (421.25, 238.75, 1000.0)):
            np.testing.assert_allclose(
                c.deproject(np.array([[u, v]]), np.array([z]))[0],
                rs.rs2_deproject_pixel_to_point(ri, [u, v], z),
                atol=1e-3,
            )


# ------------------------------------------------------------------------------- playback
def _rendered_head(frames: int, seed: int) -> tuple[Camera, list[Any]]:
    """The left eye camera as configured and `frames` renders of the head drifting 1 mm a frame
    sideways and 0.5 mm up (IR and depth, as a D415 delivers them)."""
    from octbot.sim.calibration_sim import eye_camera
    from octbot.sim.render_eye import EyeCameraRenderer

    cfg = config.load()
    eye_cam = eye_camera(cfg, "left", cfg.sim.image)
    renderer = EyeCameraRenderer(eye_cam, cfg.sim.image, np.random.default_rng(seed))
    head = np.array(cfg.sim.head.position_mm)
    return eye_cam, [renderer.render(head + np.array([0.0, 1.0 * n, 0.5 * n]))
                     for n in range(frames)]


async def test_rendered_head_live_recorded_replayed_tracks_the_same(tmp_path: Path) -> None:
    from octbot.tracking.eye import EyeTracker

    eye_cam, shots = _rendered_head(4, seed=0)
    k = eye_cam.intrinsics
    path = str(tmp_path / "left.db3")

    ctx = rs.context()
    fake = SoftwareD415(ctx, "L415", k)
    recorder = rs.recorder(path, fake.device)  # records what the driver streams
    cam = RealSenseCamera("eye_camera_left", backend(), "left", PreciseClock(), k, context=ctx)
    live_frames, live_tracks = [], []
    async with cam:
        tracker = EyeTracker(eye_cam, "left", depth_unit_mm=cam.depth_unit_mm)
        for n, shot in enumerate(shots, 1):
            await asyncio.to_thread(fake.inject, shot.ir, shot.depth_mm, n, 100.0 + n / 30)
            f = await cam.read()
            assert np.array_equal(f.pixels, shot.ir) and np.array_equal(f.depth, shot.depth_mm)
            live_frames.append(f)
            live_tracks.append(tracker.track(f.pixels, f.depth, None))
    del recorder, fake
    gc.collect()  # the recorder writes the file out when it goes
    assert all(t.status == "found" for t in live_tracks)

    replay = RealSenseCamera(
        "eye_camera_left", backend(serial_left="", playback_left=path), "left", PreciseClock(), k
    )
    async with replay:
        tracker = EyeTracker(eye_cam, "left", depth_unit_mm=replay.depth_unit_mm)
        for lf, lt in zip(live_frames, live_tracks, strict=True):
            f = await replay.read()
            assert f.seq == lf.seq and f.t_hw_s == lf.t_hw_s
            assert np.array_equal(f.pixels, lf.pixels) and np.array_equal(f.depth, lf.depth)
            assert f.depth_unit_mm == lf.depth_unit_mm
            t = tracker.track(f.pixels, f.depth, None)
            assert t.status == "found"
            assert t.position_mm is not None and lt.position_mm is not None
            assert np.array_equal(t.position_mm, lt.position_mm)  # to the last bit
        with pytest.raises(PlaybackEnded, match="ended after 4 frames$"):
            await replay.read()
        assert replay.dropped_frames == 0


async def test_replay_delivers_every_frame_at_the_consumers_pace(tmp_path: Path) -> None:
    path = str(tmp_path / "r.db3")
    record_db3(path, "R415", K, frames=6)
    cam = RealSenseCamera(
        "eye_camera_right",
        backend(serial_right="", playback_right=path),
        "right",
        PreciseClock(),
        K,
    )
    async with cam:
        got = []
        for _ in range(6):
            await wait_for_async(lambda: cam.frames_received > len(got), 5.0, "the next frame")
            f = await cam.read()
            got.append(f)
            # the replay waits for the reader: never more than the one frame in hand
            assert cam.frames_received == len(got)
        assert [f.seq for f in got] == [1, 2, 3, 4, 5, 6]
        assert np.array_equal(got[2].pixels, flat_frame(K, 3)[0])
        # the recorded spacing, on the daemon's clock
        np.testing.assert_allclose(np.diff([f.t_s for f in got]), 1 / 30, atol=2e-6)
        assert cam.dropped_frames == 0 and cam.device_serial == "R415"
        with pytest.raises(PlaybackEnded):
            await cam.read()
        with pytest.raises(PlaybackEnded):  # and stays ended
            await cam.read()


async def test_playback_of_another_cameras_recording_refused(tmp_path: Path) -> None:
    path = str(tmp_path / "x.db3")
    record_db3(path, "OTHER", K, frames=1)
    cam = RealSenseCamera("eye_camera_left", backend(playback_left=path), "left", PreciseClock(), K)
    with pytest.raises(DeviceFault) as e:
        await cam.connect()
    assert str(e.value) == (
        f"eye_camera_left: {path} was recorded from serial OTHER, not serial_left = L415"
    )


async def test_playback_file_missing(tmp_path: Path) -> None:
    path = tmp_path / "none.db3"
    cam = RealSenseCamera(
        "eye_camera_left", backend(playback_left=str(path)), "left", PreciseClock(), K
    )
    with pytest.raises(DeviceFault, match=f"^eye_camera_left: playback file {path} not found$"):
        await cam.connect()


async def test_device_removed_is_a_fault_at_the_next_read(tmp_path: Path) -> None:
    """librealsense has no way to unplug a software device; a playback device is removed from
    its context by `unload_device`, which raises the same devices-changed event as a D415 pulled
    from its USB port."""
    path = str(tmp_path / "gone.db3")
    record_db3(path, "L415", K, frames=3)
    ctx = rs.context()
    # a long frame timeout: the removal must end the read at once, not the timeout
    cam = RealSenseCamera(
        "eye_camera_left", backend(playback_left=path, timeout_s=5.0), "left", PreciseClock(), K,
        context=ctx,
    )
    async with cam:
        assert (await cam.read()).seq == 1
        ctx.unload_device(path)
        t0 = time.monotonic()
        with pytest.raises(DeviceFault) as e:
            while True:  # a frame already handed over may still come first
                await cam.read()
        assert not isinstance(e.value, PlaybackEnded)
        assert str(e.value) == (f"eye_camera_left: playback {path} (Intel RealSense D415) removed")
        assert time.monotonic() - t0 < 5.0  # at once, not after the timeout


# ------------------------------------------------------------------------------- check
async def test_check_reads_each_camera_alone(tmp_path: Path) -> None:
    left, right = str(tmp_path / "l.db3"), str(tmp_path / "r.db3")
    record_db3(left, "L415", K, frames=5)
    record_db3(right, "R415", K, frames=5)
    lines = await check(backend(playback_left=left, playback_right=right), PreciseClock(), frames=4)
    assert len(lines) == 6
    assert lines[0].startswith(
        f"eye camera left (playback {left}, serial L415, Intel RealSense D415): 848x480 "
        "depth+IR at 30 fps (30.0 measured), 4 frames, 0 dropped; depth unit 1 mm; fx 605.00 "
        "fy 604.00 cx 421.25 cy 238.75 px; timestamps: sensor_timestamp metadata"
    )
    # a replay cannot set options: where the recording's differ from the config, it says so
    assert lines[1:3] == [
        f"eye camera left: {left} was recorded with enable_auto_exposure = 1, the config says 0",
        f"eye camera left: {left} was recorded with exposure = 33000, the config says 8000",
    ]
    assert lines[3].startswith(f"eye camera right (playback {right}, serial R415,")


async def test_check_refuses_a_short_recording(tmp_path: Path) -> None:
    path = str(tmp_path / "short.db3")
    record_db3(path, "L415", K, frames=2)
    with pytest.raises(DeviceFault, match=r"holds only 2 of the 4 frames checked$"):
        await check(backend(playback_left=path, playback_right=path), PreciseClock(), frames=4)


def test_config_needs_a_serial_or_a_recording_per_side() -> None:
    with pytest.raises(config.ConfigError, match="serial_left or playback_left must name"):
        backend(serial_left="")
    assert backend(serial_left="", playback_left="l.db3").playback_left == "l.db3"


async def test_the_daemons_eye_camera_task_tracks_a_replay_as_it_tracked_live(
    tmp_path: Path,
) -> None:
    """The daemon's path end to end: rendered frames of a head through a software D415 into
    `RealSenseCamera` and the eye camera's tracker task (both eyes, frame checks, the worker
    thread), recorded while live; the recording played back through a new camera and task
    publishes the same estimates, to the last bit, with the same timestamps."""
    from octbot.state import SharedState
    from octbot.tracking.camera_tasks import EyeCameraTask, eye_camera_pose

    cfg = config.load()
    eye_cam, shots = _rendered_head(5, seed=1)
    k = eye_cam.intrinsics
    path = str(tmp_path / "left.db3")
    clock = LoopClock()

    async def run(cam: RealSenseCamera, inject=None) -> tuple[list, BaseException | None]:
        task = EyeCameraTask(cam, eye_camera_pose(cfg, "left"), "left", cfg, clock)
        task.log = []
        async with task:
            job = asyncio.ensure_future(task.run(SharedState()))
            for n, shot in enumerate(shots, 1):
                if inject is not None:  # the camera's clock: the host's, as a D415's is mapped
                    await asyncio.to_thread(inject, shot.ir, shot.depth_mm, n, time.monotonic())
                await wait_for_async(lambda n=n: len(task.log) >= n or job.done(), 30.0,
                                     f"estimate {n}")
            if inject is not None:
                job.cancel()
            ended = (await asyncio.gather(job, return_exceptions=True))[0]
        return [e for e, _ in task.log], ended if isinstance(ended, BaseException) else None

    ctx = rs.context()
    fake = SoftwareD415(ctx, "L415", k)
    recorder = rs.recorder(path, fake.device)
    live_est, _ = await run(RealSenseCamera("eye_camera_left", backend(), "left", clock, k,
                                            context=ctx), fake.inject)
    del recorder, fake
    gc.collect()  # the recorder writes the file out when it goes
    assert len(live_est) == len(shots)
    assert sum(e.left_mm is not None for e in live_est) >= len(shots) - 1  # video mode settles

    replay_est, ended = await run(RealSenseCamera(
        "eye_camera_left", backend(serial_left="", playback_left=path), "left", clock, k))
    assert isinstance(ended, PlaybackEnded)  # the recording's end ends the device
    assert len(replay_est) == len(live_est)
    for a, b in zip(live_est, replay_est, strict=True):
        for eye in ("left", "right"):
            pa, pb = a.eye(eye), b.eye(eye)
            assert (pa is None) == (pb is None)
            assert pa is None or np.array_equal(pa, pb)  # the same estimate, to the last bit
