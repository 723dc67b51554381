"""The tracker tasks on rendered cameras: they publish estimates at the cameras' rates with capture
timestamps, turn bad frames into "lost" without stopping, and report a camera that freezes, drops
or delivers late frames, or disconnects."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np

from octbot import config
from octbot.clock import LoopClock, run_virtual
from octbot.hw.frames import Frame
from octbot.hw.protocols import DeviceFault
from octbot.sim import image_config
from octbot.sim.devices import SimRobot
from octbot.sim.plants import RobotPlant
from octbot.sim.rendered_cameras import RenderedEyeCamera, blink_closure, rendered_pupil_cameras
from octbot.sim.world import SimWorld
from octbot.state import SharedState
from octbot.tracking.camera_tasks import (
    EyeCameraTask,
    PupilCamerasTask,
    eye_camera_pose,
    pupil_tracker,
)
from octbot.tracking.eye import ScannerVolume

# the robot starts with the focal point on the left pupil (440 + 3 mm): the pupil is in view
CFG = config.replace(
    config.load(),
    control={"recovery_mm": [350.0, -31.5, 400.0]},
    sim={"pupil_camera": {"clock_jitter_ms": 0.0}},
)


def _eye(w: SimWorld, c: LoopClock, side: str = "left", cfg=CFG) -> EyeCameraTask:
    """The daemon's image-mode eye camera: a rendered D415 read by the tracker task."""
    cam = RenderedEyeCamera(w, c, side, 2 if side == "left" else 3)
    return EyeCameraTask(cam, eye_camera_pose(cfg, side), side, cfg, c,
                         virtual_processing_s=cfg.sim.eye_camera.processing_ms * 1e-3)


def _pupil(w: SimWorld, c: LoopClock, cfg=CFG) -> PupilCamerasTask:
    _, inline, offset = rendered_pupil_cameras(w, c, 4)
    return PupilCamerasTask(inline, offset, pupil_tracker(cfg), cfg, c,
                            virtual_processing_s=cfg.sim.pupil_camera.processing_ms * 1e-3)


def _run(devices_of, seconds: float, cfg=CFG, during=None):
    async def main():
        world = SimWorld(cfg)
        clock = LoopClock()
        state = SharedState()
        devs = devices_of(world, clock)
        for d in devs:
            await d.connect()
        tasks = [asyncio.ensure_future(d.run(state)) for d in devs]
        if during is not None:
            await during(clock, state, devs)
        await clock.sleep_until(seconds)
        alive = [not t.done() for t in tasks]
        for t in tasks:
            t.cancel()
        results = await asyncio.gather(*tasks, return_exceptions=True)
        for d in devs:
            await d.close()
        return world, state, devs, alive, results

    return run_virtual(main)


def test_image_pupil_cameras_publish_the_pupil() -> None:
    world, state, _, alive, _ = _run(lambda w, c: [_pupil(w, c)], 0.06)
    assert all(alive)
    est = state.pupil.get()
    assert est is not None and est.found
    truth = world.head.pupil_mm("left", est.t_s) - world.focal_point_mm()
    assert np.linalg.norm(est.position_mm - truth) < 0.2
    # timestamps at mid-exposure of the inline camera's 230 fps frames (as the host maps the
    # camera's clock: offset; no jitter here), delivered after readout, transfer and processing
    pc = CFG.sim.pupil_camera
    t_start = est.t_s - (pc.clock_offset_ms + 0.5 * pc.inline_exposure_ms) * 1e-3
    k = t_start * pc.inline_fps
    assert abs(k - round(k)) < 1e-6
    after_s = (pc.inline_exposure_ms + pc.inline_delivery_ms) * 1e-3
    assert state.pupil.latest.t_received_s - t_start >= after_s - 1e-9


def test_image_eye_camera_publishes_its_eye() -> None:
    """From the recovery pose (scanner withdrawn), then the scanner aligned on the eye: the
    tracker keeps the eye while the scanner hides part of the face."""

    def make(w, c):
        cam = _eye(w, c)
        # withdrawn at first, then commanded onto the eye (CFG's recovery pose): there after the
        # 50 ms lag and the servo's settling, before the third frame (exposed from 105 ms)
        w.robot = RobotPlant(CFG.sim.robot, np.array([220.0, 0.0, 400.0]), w.rng(1))
        w.robot.command(0.0, np.array(CFG.control.recovery_mm))
        return [cam]

    # the third frame reaches the host 78 ms after its exposure began (exposure, readout,
    # transfer, tracking: sim.eye_camera)
    world, state, _, alive, _ = _run(make, 0.19)
    assert all(alive)
    est = state.eye_left.get()
    assert est is not None and est.right_mm is None
    assert np.linalg.norm(est.left_mm - world.head.apex_mm("left", est.t_s)) < 1.5


def test_image_eye_camera_masks_the_scanner_where_the_robot_feedback_puts_it() -> None:
    """The scanner between the eyes hides most of the right eye from the left camera. Without
    robot feedback (no robot device) some frames take the scanner for the right eye (measured:
    95 mm too near); with the robot's feedback the camera's trackers get the measured tool
    position with each frame and never publish the scanner's depth as an eye's."""
    tool = np.array([350.0, -8.0, 400.0])

    def make(with_robot: bool):
        def devices(w, c):
            cam = _eye(w, c)
            cam.log = []  # every frame's estimate with the tool position the trackers were given
            w.robot.command(0.0, tool)  # reached after the 50 ms lag
            return [cam, SimRobot(w, c)] if with_robot else [cam]

        return devices

    for with_robot in (False, True):
        world, _, devs, alive, _ = _run(make(with_robot), 0.5)
        assert all(alive)
        log = [(e, t) for e, t in devs[0].log if e.t_s >= 0.1]  # the tool at its pose
        assert len(log) >= 6
        errors = [
            e.right_mm[0] - world.head.apex_mm("right", e.t_s)[0]
            for e, _ in log
            if e.right_mm is not None
        ]
        if not with_robot:
            assert all(t is None for _, t in log)
            assert min(errors) <= -10.0  # the defect
            continue
        for e, t in log:
            assert t is not None and np.linalg.norm(t - tool) < 0.1  # the measured tool position
            assert e.left_mm is not None  # the designated eye is in clear view
            assert np.linalg.norm(e.left_mm - world.head.apex_mm("left", e.t_s)) < 1.5
        assert all(abs(x) <= 1.5 for x in errors)


def test_image_eye_camera_takes_the_scanner_from_the_tracking_config() -> None:
    """The trackers' scanner is the rig's CAD copy ([tracking]), not the box the renderer draws
    ([sim.image]): set apart, the camera follows [tracking]."""
    cfg = config.replace(
        CFG, tracking={"scanner_box_min_mm": [-100.0, -30.0, -50.0], "scanner_margin_mm": 2.0}
    )
    cam = _eye(SimWorld(cfg), LoopClock(), cfg=cfg)
    want = ScannerVolume((-100.0, -30.0, -50.0), cfg.tracking.scanner_box_max_mm, 2.0)
    assert cam.tracker.scanner == want and cam.other_tracker.scanner == want
    assert tuple(cfg.sim.image.scanner_box_min_mm) != want.box_min_mm


def _spoiled(frame: Frame, **changes) -> Frame:
    return dataclasses.replace(frame, **changes)


def test_bad_frames_give_lost_and_the_devices_keep_running() -> None:
    def make(w, c):
        p = _pupil(w, c)
        p.inline.frame_hook = lambda f: _spoiled(f, pixels=np.zeros((10, 10), np.uint8))
        p.offset.frame_hook = lambda f: _spoiled(f, pixels=np.zeros_like(f.pixels))
        e = _eye(w, c)
        # all black, but a new exposure each time (its sequence number advances)
        e.camera.frame_hook = lambda f: _spoiled(f, pixels=np.zeros_like(f.pixels))
        return [p, e]

    _, state, devs, alive, _ = _run(make, 0.12)
    assert all(alive)
    assert state.health["pupil_cameras"].samples > 10
    assert not state.pupil.get().found
    assert devs[0].last.reason.startswith("malformed frame")
    assert state.eye_left.get().left_mm is None
    assert devs[1].last is not None and devs[1].last.reason == "black frame"
    assert state.health["eye_camera_left"].fault is None  # black frames are not a frozen camera


def test_a_frozen_camera_is_a_fault_while_it_lasts() -> None:
    """A camera that delivers the same frame again and again (a stuck sensor or USB bridge): each
    repeat is "lost", and from the configured count on the device reports a fault (which the
    control loop latches: the rig withdraws) until a new frame comes."""
    n = CFG.tracking.frozen_after_frames
    seen = {}

    def make(w, c):
        e = _eye(w, c)
        w.robot = RobotPlant(CFG.sim.robot, np.array([220.0, 0.0, 400.0]), w.rng(1))  # withdrawn

        def freeze(f: Frame) -> Frame:
            if 0.2 <= f.t_host_s < 0.2 + (n + 2) / 19.0:
                seen.setdefault("first", f)
                return seen["first"]  # the same frame: same pixels and sequence number
            return f

        e.camera.frame_hook = freeze
        return [e]

    faults: list[tuple[float, str | None, bool]] = []

    async def during(clock, state, devs):
        while clock.now() < 1.0:
            await clock.sleep_until(clock.now() + 0.01)
            est = state.eye_left.get()
            faults.append((clock.now(), state.health["eye_camera_left"].fault,
                           est is not None and est.left_mm is not None))

    _, _state, devs, alive, _ = _run(make, 1.0, during=during)
    assert all(alive)
    frozen = [t for t, f, _ in faults if f is not None]
    assert frozen, "the frozen camera was never reported"
    assert "frozen" in next(f for _, f, _ in faults if f is not None)
    assert not any(found for t, f, found in faults if f is not None)  # no estimate while frozen
    assert faults[-1][1] is None and faults[-1][2]  # a new frame: fault gone, the eye back
    assert devs[0].checks.repeated >= n


def test_late_frames_are_skipped_and_counted() -> None:
    """Frames that arrive later than [tracking] eye_frame_max_age_s after their exposure are not
    tracked (their eye has moved on)."""

    def make(w, c):
        e = _eye(w, c)

        def spoil(f: Frame) -> Frame:
            if f.seq % 4 == 1:
                return _spoiled(f, t_s=f.t_host_s - 0.3)  # 300 ms old on arrival
            return f

        e.camera.frame_hook = spoil
        return [e]

    _, state, _devs, alive, _ = _run(make, 1.0)
    assert all(alive)
    h = state.health["eye_camera_left"]
    frames = round(1.0 * CFG.sim.eye_camera.fps)
    assert h.late >= frames // 4 - 1
    assert h.samples <= frames - h.late + 1  # the late ones were never published


def test_a_slow_tracker_drops_frames_not_time() -> None:
    """A tracker slower than the frame rate reads the newest frames; the camera counts those it
    had to overwrite, and the estimates keep their exposures' timestamps."""

    def make(w, c):
        e = _eye(w, c)
        e.virtual_processing_s = 0.2  # four frame periods
        return [e]

    _, state, devs, alive, _ = _run(make, 1.5)
    assert all(alive)
    assert devs[0].camera.dropped_frames >= 10
    assert state.health["eye_camera_left"].dropped == devs[0].camera.dropped_frames
    latest = state.eye_left.latest
    assert latest.t_received_s - latest.sample.t_s < 0.2 + 0.1 + 0.06


def test_a_camera_that_fails_ends_its_task_with_a_device_fault() -> None:
    async def during(clock, state, devs):
        await clock.sleep_until(0.2)
        devs[0].camera.inject_fault("unplugged")
        devs[1].offset.inject_fault("cable")

    _, _state, _devs, alive, results = _run(lambda w, c: [_eye(w, c), _pupil(w, c)], 0.5,
                                          during=during)
    assert alive == [False, False]
    assert isinstance(results[0], DeviceFault) and "unplugged" in str(results[0])
    assert isinstance(results[1], DeviceFault) and "cable" in str(results[1])


def test_the_wrong_eye_guard_follows_the_control_config() -> None:
    """The pupil in view is the left one. With the control config's target eye the right one, the
    eye trackers put the target ≈ 63 mm away: the pupil is another eye ("far", published as not
    found)."""

    def make(cfg):
        def devices(w, c):
            return [_pupil(w, c, cfg), _eye(w, c, "left", cfg), _eye(w, c, "right", cfg),
                    SimRobot(w, c)]

        return devices

    # (with the left eye the target, the same pupil is found: the first test of this file; the
    # pupil cameras slowed down here: rendering them is this test's cost, not its subject)
    right = config.replace(CFG, control={"target_eye": "right"},
                           sim={"pupil_camera": {"inline_fps": 60.0, "offset_fps": 40.0}})
    _, _, devs, alive, _ = _run(make(right), 0.2, cfg=right)
    assert all(alive)
    assert devs[0].last.status == "far" and devs[0].last.reason == "another eye"


def test_blink_schedule() -> None:
    cfg = dataclasses.replace(image_config.default(), blink_interval_s=4.0, blink_duration_s=0.3)
    assert blink_closure(0.15, cfg) == 1.0
    assert blink_closure(1.0, cfg) == 0.0
    assert blink_closure(0.15, image_config.default()) == 0.0


def test_the_rig_puts_its_real_cameras_behind_the_same_tracker_tasks() -> None:
    """configs/rig.toml: the D415 drivers and the GenICam cameras, read by the tracker tasks the
    rendered cameras feed, with no simulated part built (nothing is connected here)."""
    from pathlib import Path

    from octbot.daemon import build_cameras
    from octbot.hw.genicam import GenicamCamera
    from octbot.hw.realsense import RealSenseCamera

    cfg = config.load(Path(__file__).parents[1] / "configs" / "rig.toml")

    def no_world() -> SimWorld:
        raise AssertionError("the real cameras need no simulated world")

    sensors = build_cameras(cfg, LoopClock(), no_world)
    eyes = [s for s in sensors if isinstance(s, EyeCameraTask)]
    pupils = [s for s in sensors if isinstance(s, PupilCamerasTask)]
    assert len(sensors) == 3 and len(eyes) == 2 and len(pupils) == 1
    assert all(isinstance(e.camera, RealSenseCamera) for e in eyes)
    assert [e.side for e in eyes] == ["left", "right"]
    p = pupils[0]
    assert isinstance(p.inline, GenicamCamera) and isinstance(p.offset, GenicamCamera)
    assert p.inline.intrinsics.shape == (540, 720) and p.offset.intrinsics.shape == (1024, 1280)
