"""The daemon: assembles the rig from the config, runs a task per device and the 4 ms control loop
in one asyncio process, supervises them and shuts down cleanly.

On the real clock the control loop wakes and steps on a thread of its own, and the event loop's
thread steps aside (blocks, the GIL released) for each of its cycles (`control/loop.py`, which
also says what each thread may touch). With `daemon.realtime`, where the OS permits, the daemon's
threads that take the GIL run under SCHED_FIFO: the loop's (50), the watchdog's (45), the event
loop's and the OCT engine's pipe threads (40), so that no other process on the machine preempts
one of them while it holds the GIL; the OCT engine's process and worker threads keep the normal
priority. The objects built at start-up are frozen out of the garbage collector's reach
(`gc.freeze`), so a collection walks only what was allocated since.

A device task that fails does not take the process down: the failure is recorded, reported, and
latched as the controller's `fault` input, which disarms and withdraws the scanner to the recovery
pose. A latched fault stays until `clear-fault`, which is refused while its cause persists. The
control loop cannot die of its controller (see `control/loop.py`); if its task ends anyway, or its
thread stalls for `daemon.watchdog_cycles` cycles, the robot is halted (`control/watchdog.py`) and
the daemon says why; a dead loop ends the daemon with a non-zero exit.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, TextIO

import numpy as np

from octbot.clock import DAEMON_PRIORITY, Clock, enter_realtime, restore_policy, thread_policy
from octbot.config import (
    MODES,
    PREDICTIVE_MODE,
    AlazarBackend,
    Config,
    DaqmxGalvoBackend,
    EgmRobotBackend,
    GenicamBackend,
    RealSenseBackend,
    SimBackend,
    ZaberStageBackend,
)
from octbot.control.controller import Controller
from octbot.control.loop import ControlLoop, OperatorInputs
from octbot.control.safety import SafetySupervisor
from octbot.control.watchdog import LoopWatchdog
from octbot.hw.protocols import Device, GalvoOffsets, ReferenceArm, Robot
from octbot.record.recorder import Recorder
from octbot.state import SharedState

if TYPE_CHECKING:
    from octbot.oct.service import OctService
    from octbot.sim.world import SimWorld

log = logging.getLogger("octbot.daemon")

# operator commands that take no argument (Daemon.command)
NO_ARGUMENT = frozenset(
    {"arm", "withdraw", "stop", "reset", "clear-fault", "acquire", "leave", "return"}
)
RECORD_VALUES = ("on", "off")


@dataclass
class Rig:
    robot: Robot
    galvo: GalvoOffsets
    stage: ReferenceArm
    sensors: list[Device]
    world: SimWorld | None = None  # the simulated world, when any part of the rig is simulated
    oct: OctService | None = None  # the OCT engine (real time only)
    helpers: list[Device] = field(default_factory=list)  # e.g. the digitizer's geometry feed
    first: list[Device] = field(default_factory=list)  # connected before the drivers
    # the simulated mannequin's commands (motion, leave, return): (t_s, name, value)
    mannequin: Callable[[float, str, str | None], None] | None = None

    @property
    def devices(self) -> list[Device]:
        extra: list[Device] = [] if self.oct is None else [self.oct]  # type: ignore[list-item]
        return [*self.first, self.robot, self.galvo, self.stage, *self.sensors, *self.helpers,
                *extra]


def build_cameras(cfg: Config, clock: Clock, sim_world: Callable[[], SimWorld]) -> list[Device]:
    """The eye cameras and the pupil cameras with their trackers (`[rig.eye_cameras]`,
    `[rig.pupil_cameras]`). Every camera, real or rendered, is read by the same tracker tasks
    (tracking/camera_tasks.py); only `sim.sensors = "measurement"` skips the images and gives
    estimates at the measurement level."""
    from octbot.tracking.camera_tasks import (
        EyeCameraTask,
        PupilCamerasTask,
        eye_camera_pose,
        pupil_tracker,
    )

    sides: tuple[Literal["left"], Literal["right"]] = ("left", "right")
    sensors: list[Device] = []
    match cfg.rig.eye_cameras:
        case SimBackend() if cfg.sim.sensors == "measurement":
            from octbot.sim.devices import SimEyeCamera

            sensors += [SimEyeCamera(sim_world(), clock, side, rng_index=2 + i)
                        for i, side in enumerate(sides)]
        case SimBackend():
            # rendered D415s; the trackers' processing time is slept in virtual time
            from octbot.sim.rendered_cameras import RenderedEyeCamera

            proc_s = cfg.sim.eye_camera.processing_ms * 1e-3
            sensors += [
                EyeCameraTask(RenderedEyeCamera(sim_world(), clock, side, rng_index=2 + i),
                              eye_camera_pose(cfg, side), side, cfg, clock,
                              virtual_processing_s=proc_s)
                for i, side in enumerate(sides)
            ]
        case RealSenseBackend() as rsb:
            # the D415s by serial (or their recordings); their frames bring the units' factory
            # intrinsics, the poses are the calibrated ones ([tracking] eye_camera_*)
            from octbot.hw.realsense import RealSenseCamera

            sensors += [
                EyeCameraTask(RealSenseCamera(f"eye_camera_{side}", rsb, side, clock, None),
                              eye_camera_pose(cfg, side), side, cfg, clock)
                for side in sides
            ]
    match cfg.rig.pupil_cameras:
        case SimBackend() if cfg.sim.sensors == "measurement":
            from octbot.sim.devices import SimPupilCameras

            sensors.append(SimPupilCameras(sim_world(), clock, rng_index=4))
        case SimBackend():
            from octbot.sim.rendered_cameras import rendered_pupil_cameras

            _, inline, offset = rendered_pupil_cameras(sim_world(), clock, rng_index=4)
            sensors.append(PupilCamerasTask(
                inline, offset, pupil_tracker(cfg), cfg, clock,
                virtual_processing_s=cfg.sim.pupil_camera.processing_ms * 1e-3,
            ))
        case GenicamBackend() as gc_backend:
            # both FLIR cameras through one Harvester on the GenTL producer (Spinnaker's); their
            # sizes and focal lengths are the calibrated geometry's ([tracking] pupil_*)
            from octbot.hw.genicam import GenicamSystem

            tracker = pupil_tracker(cfg)
            system = GenicamSystem(gc_backend, clock)
            sensors.append(PupilCamerasTask(
                system.camera("inline", tracker.inline.intrinsics),
                system.camera("offset", tracker.offset.intrinsics), tracker, cfg, clock,
            ))
    return sensors


def _build_oct(cfg: Config, clock: Clock, state: SharedState, rig: Rig,
               sim_world: Callable[[], SimWorld]) -> object:
    """The OCT engine with its digitizer (`[rig.digitizer]`): the simulated one synthesises
    spectra from the world's geometry, fed from the event loop (`GeometryFeed`); the AlazarTech
    card's come from the card. In its own process (`daemon.oct_process`) or in this one."""
    realtime = cfg.daemon.realtime and clock.thread_safe
    # issue 14 item 3: the engine re-acquires the B-scans a blink spoils where `[behaviour]`
    # applies to the mode (the paper's modes: one pass, volumes as before)
    rescan = cfg.behaviour.applies(cfg.control.mode)
    spoil = None  # the engine's own, in this process (in its own, the child makes it)
    if rescan and not cfg.daemon.oct_process:
        from octbot.oct.spoil import tracker_for

        spoil = tracker_for(cfg.oct, cfg.behaviour)
    # the live cross's apex into state.apex (oct/apex.py): the distances it is measured from
    axial = (cfg.control.working_distance_mm, cfg.control.stage_neutral_mm)
    match cfg.rig.digitizer:
        case SimBackend():
            from octbot.sim.digitizer import GeometryFeed

            if cfg.daemon.oct_process:
                from octbot.oct.process import OctProcess
                from octbot.sim.digitizer import process_digitizer

                proc = OctProcess(cfg, state, process_digitizer, live=cfg.daemon.oct_live,
                                  realtime=realtime, rescan=rescan)
                rig.helpers.append(GeometryFeed(sim_world(), clock, proc.feed))  # type: ignore[arg-type]
                return proc
            from octbot.oct.service import OctService
            from octbot.sim.digitizer import GeometryRecorder, RigOptics, SimDigitizer

            recorder = GeometryRecorder()
            digitizer = SimDigitizer(cfg.oct, recorder, RigOptics.from_config(cfg),
                                     seed=cfg.sim.seed)
            rig.helpers.append(
                GeometryFeed(sim_world(), clock, recorder.record)  # type: ignore[arg-type]
            )
            return OctService(cfg.oct, digitizer, state, live=cfg.daemon.oct_live,
                              ready=lambda: not recorder.empty, axial=axial, spoil=spoil)
        case AlazarBackend() as card:
            from octbot.oct.digitizer_source import alazar_process_digitizer

            if cfg.daemon.oct_process:
                from octbot.oct.process import OctProcess

                return OctProcess(cfg, state, alazar_process_digitizer,
                                  live=cfg.daemon.oct_live, realtime=realtime, rescan=rescan)
            from octbot.hw.alazar import AlazarDigitizer
            from octbot.oct.digitizer_source import DigitizerSource
            from octbot.oct.service import OctService

            # the daemon's own clock: the engine's thread reads it (real time only, so it is
            # PreciseClock, readable from any thread)
            source = DigitizerSource(AlazarDigitizer(card, clock), card.timeout_s,
                                     samples_per_ascan=cfg.oct.samples_per_ascan)
            return OctService(cfg.oct, source, state, live=cfg.daemon.oct_live, axial=axial,
                              spoil=spoil)


def build_rig(cfg: Config, clock: Clock, state: SharedState) -> Rig:
    """The one place where backends are chosen from the config (`[rig]`, one tagged table per
    device). `sim/` is imported only in the branches that build a simulated part: on the
    real-hardware path it is never loaded."""
    world: SimWorld | None = None

    def sim_world() -> SimWorld:
        nonlocal world
        if world is None:
            from octbot.sim.world import SimWorld

            world = SimWorld(cfg)
        return world

    sensors = build_cameras(cfg, clock, sim_world)

    # the protocol twins and their side channels: `first` connect before the drivers (a pty the
    # stage driver opens), `after` once the drivers are up (a port the robot driver bound)
    first: list[Device] = []
    after: list[Device] = []
    robot: Robot
    match cfg.rig.robot:
        case SimBackend():
            from octbot.sim.devices import SimRobot

            robot = SimRobot(sim_world(), clock)
        case EgmRobotBackend() as egm:
            from octbot.hw.egm import EgmRobot

            robot = EgmRobot(egm, cfg, clock)
            if egm.spawn_twin:  # `octbot sim-robot` as a child: the robot simulated outside
                from octbot.sim.remote_plants import RemoteRobotPlant, TruthLink
                from octbot.sim.twins import TwinProcess

                link = TruthLink()  # where it tells the simulated cameras the tool truly is
                sim_world().robot = RemoteRobotPlant(  # type: ignore[assignment]
                    link.truth, np.array(cfg.control.recovery_mm)
                )
                egm_robot = robot
                first.append(link)

                def twin_args() -> list[str]:  # once the driver is bound (port 0: a free one)
                    port = (egm_robot.address or ("", egm.port))[1]
                    return ["sim-robot", "--host", "127.0.0.1", "--port", str(port),
                            "--truth-port", str(link.port),
                            "--parent-pid", str(os.getpid())]  # it ends if we die

                after.append(TwinProcess("sim_robot", cfg, twin_args))
            elif world is not None:  # a real robot beside simulated cameras: they see it
                from octbot.sim.remote_plants import FollowedRobotPlant

                world.robot = FollowedRobotPlant(state, cfg)  # type: ignore[assignment]

    galvo: GalvoOffsets
    match cfg.rig.galvo:
        case SimBackend():
            from octbot.sim.devices import SimGalvo

            galvo = SimGalvo(sim_world(), clock)
        case DaqmxGalvoBackend() as daq:
            from octbot.hw.daqmx import DaqmxGalvo

            scan = None
            if daq.scan_waveform:  # the driver outputs the raster itself, offsets added in
                from octbot.oct.scan import raster

                scan = raster(cfg.oct)
            galvo = DaqmxGalvo(daq, cfg, clock, scan=scan)

    stage: ReferenceArm
    match cfg.rig.ref_arm:
        case SimBackend():
            from octbot.sim.devices import SimRefArm

            stage = SimRefArm(sim_world(), clock)
        case ZaberStageBackend() as zaber:
            from octbot.hw.zaber import ZaberStage

            zaber_stage = ZaberStage(zaber, cfg, clock)
            stage = zaber_stage
            if zaber.spawn_twin:  # `octbot sim-zaber` as a child, on its pseudo-terminal
                from octbot.sim.twins import TwinProcess

                def on_pty(path: str) -> None:
                    zaber_stage.port = path

                first.append(TwinProcess("sim_zaber", cfg, lambda: ["sim-zaber"], on_pty))
            if world is not None:  # the simulated cameras and OCT see the stage's read-back
                from octbot.sim.remote_plants import FollowedStagePlant

                world.stage = FollowedStagePlant(  # type: ignore[assignment]
                    state, cfg.control.stage_neutral_mm
                )

    rig = Rig(robot, galvo, stage, sensors, world, first=first, helpers=after)
    if world is not None:
        from octbot.sim import mannequin_commands

        w = world
        rig.mannequin = lambda t, name, value: mannequin_commands.apply(w, t, name, value)
    if cfg.daemon.oct and not clock.virtual:
        # The engine paces itself on the real clock; in virtual time (experiments, tests) the
        # experiments synthesise their volumes from the recorded run instead.
        rig.oct = _build_oct(cfg, clock, state, rig, sim_world)  # type: ignore[assignment]
    elif _sim_apex(cfg, clock):
        # virtual time has no OCT engine: the apex measurement of its live cross is made in the
        # loop (sim/oct_apex.py), for mode predictive's axial fusion only (costly in wall time)
        from octbot.sim.oct_apex import SimApexSource

        rig.helpers.append(SimApexSource(sim_world(), clock))
    return rig


def _sim_apex(cfg: Config, clock: Clock) -> bool:
    c = cfg.control
    return (clock.virtual and cfg.sim.oct_apex.enabled and isinstance(cfg.rig.digitizer, SimBackend)
            and c.mode == PREDICTIVE_MODE and c.predictive_oct_axial)


@dataclass
class Daemon:
    cfg: Config
    clock: Clock
    out: TextIO | None = None  # where the headless status line goes (None: nowhere)
    state: SharedState = field(default_factory=SharedState)
    record: Path | None = None  # `serve --record DIR`: record the session into this folder

    def __post_init__(self) -> None:
        self.rig = build_rig(self.cfg, self.clock, self.state)
        self.ops = OperatorInputs(armed=self.cfg.control.auto_arm, mode=self.cfg.control.mode)
        self.supervisor = SafetySupervisor(self.cfg)
        self.controller = Controller(self.cfg, self.supervisor)
        self.loop = ControlLoop(
            self.clock,
            self.state,
            self.controller,
            self.ops,
            self.rig.robot,
            self.rig.galvo,
            self.rig.stage,
            realtime=self.cfg.daemon.realtime,
        )
        self.loop.on_fault = self.report_fault
        if self.rig.oct is not None and hasattr(self.rig.oct, "quiet"):
            self.rig.oct.quiet = self.loop.wait_clear  # its pipe threads hold back for a cycle
        self._active_faults: set[str] = set()  # reported since the last clear-fault
        self.watchdog: LoopWatchdog | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._device_tasks: dict[str, asyncio.Task[None]] = {}
        self.stopping = asyncio.Event()
        self.t_start_s = 0.0
        self._last_status = (0.0, 0)
        self._frozen = False
        self.realtime_event_loop = "off"  # the event loop's thread: SCHED_FIFO 40, or why not
        self._saved_policy: tuple[int, int] | None = None
        self.last_summary: dict[str, object] | None = None  # `summary()` as `run()` ended
        self.recorder: Recorder | None = None  # the recording in progress, or the last one
        self._recorder_task: asyncio.Task[None] | None = None

    # ------------------------------------------------------------------------------ commands
    def command(self, name: str, value: str | None = None) -> None:
        """The one validated path for operator commands (command line, console).

        arm · withdraw · stop (emergency: withdraw and disarm, latched) · reset (the latch) ·
        clear-fault (refused while the cause persists) · mode MODE · acquire (one OCT volume) ·
        live on|off (live B-scans) · and, on the simulated rig only, motion PROFILE (stationary |
        step | physiologic | pursuit:V with V in mm/s) · leave (the patient walks away) · return.
        A command that takes no argument refuses one: an ignored word could hide a typo."""
        if name in NO_ARGUMENT and value is not None:
            raise ValueError(f"'{name}' takes no argument, got {value!r}")
        match name:
            case "arm":
                self.ops.arm()
            case "withdraw":
                self.ops.withdraw()
            case "stop":
                self.ops.emergency_stop()
            case "reset":
                self.ops.reset_estop()
            case "clear-fault":
                self.clear_fault()
            case "mode":
                if value not in MODES:
                    raise ValueError(f"mode must be one of {', '.join(MODES)}, got {value!r}")
                self.ops.set_mode(value)
            case "acquire" | "live":
                self._oct_command(name, value)
            case "motion" | "leave" | "return":
                self._sim_command(name, value)
            case "record":
                if value not in RECORD_VALUES:
                    raise ValueError(f"record must be 'on' or 'off', got {value!r}")
                if value == "on":
                    self.start_recording()
                else:
                    self.stop_recording(wait=False)  # the writer closes the file on its own
            case _:
                raise ValueError(f"unknown command {name!r}")

    def journal_command(self, name: str, value: str | None, source: str,
                        error: str | None) -> None:
        """A command and who sent it (the console's gate), into the recording."""
        if self.recorder is not None:
            self.recorder.command(name, value, source, error)

    # ---------------------------------------------------------------------------- recording
    def start_recording(self, folder: Path | None = None) -> Path | None:
        """Start recording into `folder` (default: `record.dir`); a recording in progress goes
        on. None when it could not start: why is in `recorder.status()` and the health (the
        session goes on unrecorded)."""
        if self.recorder is not None and self.recorder.active:
            return self.recorder.path
        cameras = [(c, w, f) for dev in self.rig.sensors
                   for c, w, f in getattr(dev, "record_streams", lambda _cfg: [])(self.cfg)]
        sup = self.supervisor
        rec = Recorder(self.cfg, self.state, self.clock,
                       Path(folder if folder is not None else self.cfg.record.dir),
                       cameras=cameras, interventions=lambda: (sup.interventions, sup.last),
                       quiet=self.loop.wait_clear,
                       # a recording started mid-session cannot be re-run exactly (the
                       # controller's state at its first step is not in it): the re-run says so
                       metadata={"loop_cycles_at_start": str(self.loop.stats.cycles)},
                       realtime=self.cfg.daemon.realtime and self.clock.thread_safe)
        self.recorder = rec
        path = rec.start()
        if path is None:
            return None
        for dev in self.rig.sensors:
            if hasattr(dev, "on_frame"):
                dev.on_frame = rec.frame
        self.loop.tap = rec.step
        with contextlib.suppress(RuntimeError):  # no running loop: the poll starts in start()
            self._recorder_task = asyncio.get_running_loop().create_task(
                    rec.run(), name="recorder")
        if self.out is not None:
            print(f"recording to {path}", file=self.out, flush=True)
        return path

    def stop_recording(self, wait: bool = True) -> None:
        rec = self.recorder
        if rec is None:
            return
        self.loop.tap = None
        for dev in self.rig.sensors:
            if hasattr(dev, "on_frame"):
                dev.on_frame = None
        if self._recorder_task is not None:
            self._recorder_task.cancel()
            self._recorder_task = None
        rec.stop(wait)

    def _oct_command(self, name: str, value: str | None) -> None:
        oct_ = self.rig.oct
        if oct_ is None:
            raise ValueError(
                f"'{name}': the OCT engine is not running (daemon.oct is off, or virtual time)"
            )
        if name == "acquire":
            oct_.acquire_volume()
        elif value in ("on", "off"):
            oct_.live(value == "on")
        else:
            raise ValueError(f"live must be 'on' or 'off', got {value!r}")

    def _sim_command(self, name: str, value: str | None) -> None:
        if self.rig.mannequin is None:
            raise ValueError(f"'{name}' acts on the simulated mannequin; this rig is real")
        self.rig.mannequin(self.clock.now(), name, value)

    def report_fault(self, message: str) -> None:
        """Latch, record and report a fault (once per clear): the rig disarms and withdraws."""
        self.ops.latch_fault(message)
        if message in self._active_faults:
            return
        self._active_faults.add(message)
        self.state.faults.append(message)
        log.error("fault: %s — withdrawing to the recovery pose", message)
        if self.out is not None:
            print(f"ERROR {message} — withdrawing to the recovery pose", file=self.out, flush=True)

    def clear_fault(self) -> None:
        """Clear the latched fault, or say (ValueError) why it cannot be: a device whose task has
        ended, a halted robot, or a cause the controller still sees. It does not re-arm."""
        if self.ops.fault is None and not self._active_faults:
            raise ValueError("no fault is latched")
        halted = self.rig.robot.halted
        if halted is not None:
            wd = self.watchdog
            loop_alive = not self.loop_task.done()
            if wd is None or not loop_alive or not wd.healthy(time.monotonic()):
                raise ValueError(f"cannot clear the fault: {halted}, and the loop is not running")
        faulty = [f"{h.name}: {h.fault}" for h in self.state.health.values() if h.fault]
        if faulty:
            raise ValueError(f"cannot clear the fault: {'; '.join(faulty)}")
        down = [name for name, t in self._device_tasks.items() if t.done()]
        if down:
            raise ValueError(f"cannot clear the fault: {', '.join(down)} stopped; restart octbot")
        with self.loop.lock:  # the controller is the loop's: not in the middle of its step
            self.controller.clear_fault()  # raises while the robot's feedback is still bad
            if self.recorder is not None:  # between two steps: the re-run clears it there too
                self.recorder.event(self.clock.now(), "clear-fault")
            if halted is not None and self.watchdog is not None:
                # the loop commands again (the stall has passed): the robot may follow it again
                self.rig.robot.resume()
                self.watchdog.rearm()
            self.ops.clear_fault()
        self._active_faults.clear()
        log.warning("fault cleared by the operator; arm to resume")
        if self.out is not None:
            print("fault cleared; arm to resume", file=self.out, flush=True)

    def _device_done(self, device: Device, task: asyncio.Task[None]) -> None:
        if task.cancelled():
            return
        exc = task.exception()
        health = self.state.device(device.name)
        health.link = "down"
        if exc is not None:
            health.errors += 1
            health.last_error = f"{type(exc).__name__}: {exc}"
            self.report_fault(f"{device.name} failed: {exc}")
        else:
            self.report_fault(f"{device.name} stopped")

    # ---------------------------------------------------------------------------------- run
    async def start(self) -> None:
        self.t_start_s = self.clock.now()
        if self.clock.thread_safe and self.cfg.daemon.realtime:
            # restored at stop: the thread may go on (a test, the bench) after this daemon
            self._saved_policy = thread_policy()
            self.realtime_event_loop = enter_realtime(DAEMON_PRIORITY)
        try:
            await self._start()
        except BaseException:  # a device that would not connect: the ones before it (a twin
            # process, the OCT engine's) are closed again, and the thread restored
            await self.stop()
            raise

    async def _start(self) -> None:
        for dev in self.rig.devices:
            await dev.connect()
            task = asyncio.create_task(dev.run(self.state), name=f"device:{dev.name}")
            task.add_done_callback(lambda t, d=dev: self._device_done(d, t))
            self._tasks.append(task)
            self._device_tasks[dev.name] = task
        if not self.clock.virtual:
            # what start-up built (the rig, numpy, numba's caches) lives as long as the daemon:
            # out of the collector's generations, a collection walks only what came since
            gc.collect()
            gc.freeze()
            self._frozen = True
        if self.record is not None:
            self.start_recording(self.record)
        if self.recorder is not None and self.recorder.active and self._recorder_task is None:
            self._recorder_task = asyncio.create_task(self.recorder.run(), name="recorder")
        self.loop_task = asyncio.create_task(self.loop.run(), name="control-loop")
        self.loop_task.add_done_callback(self._loop_done)
        self._tasks.append(self.loop_task)
        if not self.clock.virtual:
            loop = asyncio.get_running_loop()
            self.watchdog = LoopWatchdog(
                lambda: self.loop.last_command_s,
                self.rig.robot,
                self.cfg.daemon.watchdog_cycles * self.cfg.control.period_s,
                lambda why: loop.call_soon_threadsafe(self.report_fault, why),
                realtime=self.cfg.daemon.realtime and self.clock.thread_safe,
            )
            self.watchdog.start()
        if self.out is not None:
            self._tasks.append(asyncio.create_task(self._status(), name="status"))

    def _loop_done(self, task: asyncio.Task[None]) -> None:
        """The loop's task ended: nothing commands the robot any more, so halt it (a cancel is
        the daemon's own shutdown, after which EGM's own timeout stops the robot)."""
        if task.cancelled():
            return
        exc = task.exception()
        why = f"control loop ended: {type(exc).__name__}: {exc}" if exc else "control loop ended"
        try:
            self.rig.robot.halt(why)
        except Exception as halt_exc:  # a driver that cannot halt: say so beside why it must
            why = f"{why}; halting the robot failed: {type(halt_exc).__name__}: {halt_exc}"
            log.exception("halting the robot failed")
        self.report_fault(why)

    async def stop(self) -> None:
        if self.watchdog is not None:
            self.watchdog.close()
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        try:
            self.stop_recording()  # the loop has stopped: every step it made is queued
        except Exception:  # closing the file must not keep the devices from closing
            log.exception("closing the recording failed")
        for dev in reversed(self.rig.devices):  # the reverse of the start's order
            with contextlib.suppress(Exception):
                await dev.close()
        self._restore_thread()

    def _restore_thread(self) -> None:
        """Undo what start did to the process and this thread (gc.freeze, SCHED_FIFO)."""
        if self._frozen:
            gc.unfreeze()  # a process that goes on (tests, the bench) collects them again
            self._frozen = False
        if self._saved_policy is not None:
            restore_policy(self._saved_policy)
            self._saved_policy = None

    async def run(self, duration_s: float | None = None) -> int:
        """Run until `duration_s` passes, `stopping` is set, or the control loop dies."""
        await self.start()
        try:
            waiters: list[asyncio.Future[object]] = [
                asyncio.ensure_future(self.stopping.wait()),
                self.loop_task,  # type: ignore[list-item]
            ]
            timeout = None if duration_s is None else max(0.0, duration_s)
            done, _ = await asyncio.wait(
                waiters, timeout=timeout, return_when=asyncio.FIRST_COMPLETED
            )
            for w in waiters[:1]:
                w.cancel()
            if self.loop_task in done and not self.loop_task.cancelled():
                exc = self.loop_task.exception()
                msg = f"control loop failed: {type(exc).__name__}: {exc}"
                log.error(msg)
                print(f"ERROR {msg}", file=self.out or sys.stderr, flush=True)
                return 1
            return 0
        finally:
            try:
                self.last_summary = self.summary()  # while the devices are still up
            except Exception:  # a driver's figures must not keep the rig from shutting down
                log.exception("the run's summary failed")
            finally:
                await self.stop()

    def summary(self) -> dict[str, object]:
        """The run in figures (`octbot serve --json` prints it at exit): the loop's cycles and
        misses, the faults, each device's counters, and the robot link's figures where the
        driver has them (EGM)."""
        stats = self.loop.stats
        s = self.state.control.get()
        duration_s = max(self.clock.now() - self.t_start_s, 1e-9)
        out: dict[str, object] = {
            "serve": "summary",
            "config": self.cfg.source,
            "duration_s": round(duration_s, 3),
            "cycles": stats.cycles,
            "missed": stats.missed,
            "aligned": bool(s is not None and s.aligned),
            "faults": list(self.state.faults),
            "devices": {
                name: {"link": h.link, "samples": h.samples,
                       "rate_hz": round(h.samples / duration_s, 1), "errors": h.errors,
                       "fault": h.fault, "last_error": h.last_error,
                       **({"dropped": h.dropped, "late": h.late}
                          if h.dropped or h.late else {})}
                for name, h in self.state.health.items()
            },
        }
        link_stats = getattr(self.rig.robot, "link_stats", None)
        if callable(link_stats):
            out["egm"] = link_stats()
        if self.recorder is not None:
            out["record"] = self.recorder.status()
        return out

    def status_line(self) -> str:
        s = self.state.control.get()
        stats = self.loop.stats
        if s is None:
            return f"t={self.clock.now() - self.t_start_s:7.2f} s  waiting for robot feedback"
        err = s.error_mm
        if err is None:
            lat, ax = "--", "--"
        else:
            lat, ax = f"{math.hypot(err[1], err[2]):.3f}", f"{abs(err[0]):.3f}"
        fault = f"  fault: {s.fault}" if s.fault else ""
        oct_ = ""
        if self.rig.oct is not None:
            n = self.state.bscan.seq
            dt = max(self.clock.now() - self._last_status[0], 1e-9)
            rate = (n - self._last_status[1]) / dt
            self._last_status = (self.clock.now(), n)
            st = self.rig.oct.stats()
            oct_ = f"  oct={rate:4.1f} B-scans/s dropped={int(st.get('dropped', 0))}"
        rate_hz = getattr(self.rig.robot, "rate_hz", None)  # a link with a rate of its own (EGM)
        if callable(rate_hz):
            link = getattr(self.state.health.get(self.rig.robot.name), "link", "down")
            oct_ += f"  egm={rate_hz():5.1f} Hz {link}"
        return (
            f"t={s.t_s - self.t_start_s:7.2f} s  {s.state:<10}  mode={s.mode:<12}  "
            f"{'armed' if s.armed else 'disarmed':<8}  {'aligned' if s.aligned else '':<7}  "
            f"err lat={lat} mm ax={ax} mm  overruns={stats.missed}  "
            f"interventions={s.interventions}  planner_errors={s.planner_errors}{oct_}"
            f"  rt={self.realtime_short}{fault}"
        )

    @property
    def realtime(self) -> str:
        """What the control loop runs under: "SCHED_FIFO 50", "off", "not in effect: why",
        "asyncio task" (virtual time)."""
        return self.loop.realtime

    @property
    def realtime_short(self) -> str:
        rt = self.loop.realtime
        if rt.startswith("SCHED_FIFO"):
            return "fifo" + rt.split()[-1]
        return "no" if rt.startswith("not in effect") else rt.split()[0]

    async def _status(self) -> None:
        period = self.cfg.daemon.status_period_s
        t0 = self.clock.now()
        k = 1
        while True:
            await self.clock.sleep_until(t0 + k * period)
            k += 1
            try:
                line = self.status_line()
            except Exception:  # a driver's figures failing must not silence the status for good
                log.exception("the status line failed")
                continue
            print(line, file=self.out, flush=True)
