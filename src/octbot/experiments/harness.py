"""An experiment session: the whole daemon on the simulated rig, in virtual time, with a recorder
that samples the ground truth for scoring. The protocols drive it like an operator would (wait,
arm, withdraw) and move the mannequin; the controller only ever sees the sensors.

On a rig whose robot or stage is a protocol twin (configs/sim-protocols.toml: the real EGM and
Zaber drivers against `octbot sim-robot` and `octbot sim-zaber`, separate processes on the real
clock), the session runs on the real clock instead (`real_time`): the same protocol, the same
scoring, through the network and serial code paths."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from octbot.clock import LoopClock, PreciseClock
from octbot.config import Config, SimBackend
from octbot.daemon import Daemon
from octbot.sim.world import SimWorld, scan_errors
from octbot.state import ControlStatus

STATES = ("Recovery", "TrackEye", "TrackPupil", "BlinkHold")


@dataclass
class Trace:
    """Ground truth and scan state sampled at a fixed rate (robot frame, mm)."""

    t_s: list[float] = field(default_factory=list)
    lateral_mm: list[np.ndarray] = field(default_factory=list)  # true pupil − scan centre (y, z)
    axial_mm: list[float] = field(default_factory=list)  # apex depth − target depth
    robot_mm: list[np.ndarray] = field(default_factory=list)  # actual tool position
    nominal_mm: list[np.ndarray] = field(default_factory=list)  # without repeatability wander
    galvo_mm: list[np.ndarray] = field(default_factory=list)
    stage_mm: list[float] = field(default_factory=list)
    pupil_mm: list[np.ndarray] = field(default_factory=list)  # true pupil centre of the target eye
    apex_mm: list[np.ndarray] = field(default_factory=list)  # true corneal apex of the target eye
    standoff_mm: list[float] = field(default_factory=list)
    nearest_apex_x_mm: list[float] = field(default_factory=list)  # the nearer cornea's apex (x)
    state: list[int] = field(default_factory=list)
    planner_errors: list[int] = field(default_factory=list)  # the controller's running counts
    interventions: list[int] = field(default_factory=list)
    # the patient's behaviour (sim/behaviour.py): truth, a B-scan then images no cornea (the lid,
    # a turned head, no face); and the controller's status: withdrawn for it
    spoiled: list[bool] = field(default_factory=list)
    withdrawn: list[bool] = field(default_factory=list)

    # where the robot is simulated in another process (sim-robot): its truth, and the geometry
    # that turns it into the errors (set by the Session; not a trace column)
    remote: RemoteTruth | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        a = {k: np.asarray(v) for k, v in self.__dict__.items() if k != "remote"}
        if self.remote is not None:
            self.remote.correct(a)
        return a


@dataclass
class RemoteTruth:
    """Ground truth from a robot simulated in another process arrives over a socket, read by the
    event loop, some milliseconds to (when the loop is held up) tens of milliseconds late: a
    sample taken online may use a robot position older than its time. Once the truth for a time
    has arrived it is exact, so the robot's columns, and the errors made from them, are
    recomputed from the truth's whole record at the samples' own times (the head and the galvo
    were sampled exactly, in this process; the stage is its driver's read-back, ≤ one poll old).
    Samples newer than the newest truth received are left out until it arrives."""

    archive: list[tuple[float, np.ndarray, np.ndarray]]  # (t_s, true, nominal) as received
    cfg: Config

    def correct(self, a: dict[str, np.ndarray]) -> None:
        if len(self.archive) < 2 or not len(a["t_s"]):
            return
        tt = np.array([x[0] for x in self.archive])
        true = np.array([x[1] for x in self.archive])
        nominal = np.array([x[2] for x in self.archive])
        # the newest samples, past the truth received so far, are not exact yet: left out
        covered = a["t_s"] <= tt[-1]
        for k in a:
            a[k] = a[k][covered]
        t = a["t_s"]
        m = t >= tt[0]  # before the twin's first cycle the robot is at its start (as sampled)
        robot = np.column_stack([np.interp(t[m], tt, true[:, i]) for i in range(3)])
        nom = np.column_stack([np.interp(t[m], tt, nominal[:, i]) for i in range(3)])
        a["robot_mm"][m] = robot
        a["nominal_mm"][m] = nom
        # as SimWorld.errors and standoff_mm, with the robot at its true place
        lateral, axial = scan_errors(
            a["pupil_mm"][m].T, a["apex_mm"][m].T, robot.T, a["galvo_mm"][m].T,
            a["stage_mm"][m], self.cfg,
        )
        a["lateral_mm"][m] = lateral.T
        a["axial_mm"][m] = axial
        a["standoff_mm"][m] = a["nearest_apex_x_mm"][m] - nom[:, 0]


def real_time(cfg: Config) -> bool:
    """Whether a session of `cfg` must run on the real clock: a device is driven by its real
    driver (a protocol twin in another process keeps real time; virtual time cannot reach it)."""
    r = cfg.rig
    backends = (r.robot, r.ref_arm, r.galvo, r.eye_cameras, r.pupil_cameras, r.digitizer)
    return not all(isinstance(b, SimBackend) for b in backends)


class Session:
    def __init__(self, cfg: Config, *, progress: tqdm | None = None) -> None:
        self.cfg = cfg
        self._real_time = real_time(cfg)
        self.clock: LoopClock = PreciseClock() if self._real_time else LoopClock()
        self.daemon = Daemon(cfg, self.clock)
        world = self.daemon.rig.world
        assert world is not None, "experiments need the simulated rig"
        self.world: SimWorld = world
        self.trace = Trace()
        truth = getattr(self.world.robot, "truth", None)  # sim-robot's (sim/remote_plants.py)
        if truth is not None:
            truth.archive = []
            self.trace.remote = RemoteTruth(truth.archive, cfg)
        self.progress = progress
        self._dt = 1.0 / cfg.experiments.sample_hz

    async def __aenter__(self) -> Session:
        await self.daemon.start()
        self._recorder = asyncio.create_task(self._record(), name="recorder")
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._recorder.cancel()
        await asyncio.gather(self._recorder, return_exceptions=True)
        try:
            await self.daemon.stop()
        finally:
            if isinstance(self.clock, PreciseClock):
                self.clock.close()

    @property
    def now(self) -> float:
        return self.clock.now()

    @property
    def status(self) -> ControlStatus | None:
        return self.daemon.state.control.get()

    def aligned(self) -> bool:
        s = self.status
        return s is not None and s.aligned

    async def _record(self) -> None:
        w, tr = self.world, self.trace
        eye = w.target_eye
        t0 = self.clock.now()
        k = 0
        last_progress = t0
        while True:
            t = t0 + k * self._dt
            await self.clock.sleep_until(t)
            k += 1
            with w.lock:  # on the real clock the loop's thread writes the plants meanwhile
                if self._real_time:
                    # it may wake late: the sample is of now, read under the lock, so that no
                    # plant has been advanced past it (they integrate forward only)
                    t = self.clock.now()
                # each quantity once, and the errors and the stand-off made from them as
                # SimWorld.errors and standoff_mm make them (the head is the costly part)
                w.advance(t)
                robot, nominal = w.robot.position_mm, w.robot.nominal_mm
                galvo, stage = w.galvo.offset_mm, w.stage.position_mm
                pupil = w.head.pupil_mm(eye, t)
                apexes = {e: w.head.apex_mm(e, t) for e in ("left", "right")}
                lateral, axial = scan_errors(pupil, apexes[eye], robot, galvo, stage, w.cfg)
                nearest_x = min(apexes["left"][0], apexes["right"][0])
                tr.t_s.append(t)
                tr.lateral_mm.append(lateral)
                tr.axial_mm.append(axial)
                tr.robot_mm.append(robot)
                tr.nominal_mm.append(nominal)
                tr.galvo_mm.append(galvo)
                tr.stage_mm.append(stage)
                tr.pupil_mm.append(pupil)
                tr.apex_mm.append(apexes[eye])
                tr.standoff_mm.append(float(nearest_x - nominal[0]))
                tr.nearest_apex_x_mm.append(float(nearest_x))
                tr.spoiled.append(w.head.behaviour.spoiled(t))
            s = self.status
            tr.state.append(STATES.index(s.state) if s is not None else 0)
            tr.planner_errors.append(s.planner_errors if s is not None else 0)
            tr.interventions.append(s.interventions if s is not None else 0)
            tr.withdrawn.append(s is not None and s.withdrawal is not None)
            if self.progress is not None and t - last_progress >= 0.1:
                self.progress.update(t - last_progress)
                last_progress = t

    def _check_alive(self) -> None:
        """An experiment on a dead control loop would score a scanner that never moved: fail."""
        t = self.daemon.loop_task
        if t.done() and not t.cancelled() and t.exception() is not None:
            raise RuntimeError(f"the control loop failed: {t.exception()!r}") from t.exception()

    async def sleep(self, dt_s: float) -> None:
        await self.clock.sleep_until(self.now + dt_s)
        self._check_alive()

    async def wait_for(
        self, predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.004
    ) -> float | None:
        """Wait until `predicate()` holds; the time it first held, or None on timeout."""
        end = self.now + timeout_s
        while self.now < end:
            if predicate():
                return self.now
            await self.sleep(poll_s)
        return None

    def at_recovery(self, tol_mm: float = 1.0) -> bool:
        fb = self.daemon.state.robot.get()
        if fb is None:
            return False
        d = fb.position_mm - np.array(self.cfg.control.recovery_mm)
        return bool(np.linalg.norm(d) <= tol_mm and np.linalg.norm(fb.velocity_mm_s) < 1.0)

    def window(self, t_start_s: float, t_end_s: float) -> dict[str, np.ndarray]:
        """The trace between two times, as arrays."""
        a = self.trace.arrays()
        m = (a["t_s"] >= t_start_s) & (a["t_s"] < t_end_s)
        return {k: v[m] for k, v in a.items()}


def volume_duration_s(cfg: Config) -> float:
    return cfg.scan.bscan_s * cfg.scan.bscans_per_volume


def progress_bar(total: float, desc: str, unit: str = "sim-s") -> tqdm:
    """A bar over `total` units (virtual seconds by default; the sweep counts its points)."""
    # disable=None: shown on a terminal, silent in logs and CI
    return tqdm(
        total=math.ceil(total),
        desc=desc,
        unit=unit,
        disable=None,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} " + unit,
    )
