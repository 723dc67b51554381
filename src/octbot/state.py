"""SharedState: the latest sample of every stream, each with its timestamp and a sequence number.

Drivers (real or simulated) write here; the control loop, the recorder and the console read here.
All positions are in millimetres. Frames: "robot" = the robot base frame (+x toward the patient
along the optical axis, +y lateral, +z up); "scanner" = the robot frame translated to the scanner's
focal point (the robot holds the scanner's orientation fixed). Times: seconds, daemon's clock.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]

S = TypeVar("S")

log = logging.getLogger("octbot.state")


def vec(x: float, y: float, z: float) -> Vec:
    return np.array((x, y, z), dtype=np.float64)


@dataclass(frozen=True)
class RobotFeedback:
    """The robot's measured tool position (robot frame) at `t_s`, as EGM reports it: the
    encoders' reading (not the tool's true position, which the arm's repeatability blurs), taken
    at `t_s` and arriving some milliseconds later."""

    t_s: float
    position_mm: Vec
    velocity_mm_s: Vec


@dataclass(frozen=True)
class EyeEstimate:
    """One eye camera's estimate of both corneal apices (robot frame) from a frame taken at `t_s`.
    An eye the camera cannot see is None."""

    t_s: float
    camera: str
    left_mm: Vec | None
    right_mm: Vec | None

    def eye(self, which: str) -> Vec | None:
        return self.left_mm if which == "left" else self.right_mm


@dataclass(frozen=True)
class PupilEstimate:
    """The pupil tracker's estimate from the inline frame whose mid-exposure the host puts at
    `t_s` (the camera's clock as the host maps it, not the true time): the pupil centre in the
    scanner frame (relative to the focal point). `found` is False when no pupil is in view."""

    t_s: float
    found: bool
    position_mm: Vec


@dataclass(frozen=True)
class ApexMeasurement:
    """The OCT's axial measurement of the corneal apex from one live B-scan (oct/apex.py): `t_s` is
    the B-scan's acquisition mid-time; `distance_mm` the axial distance from the scanner (the
    robot's tool point, as the OCT sees it: the true one) to the apex, from the apex's depth in the
    window (`depth_mm`) and the reference arm's read-back at `t_s` (`stage_mm`). `found` is False
    when the B-scan shows no usable surface (out of the window, no eye, a blink): then the other
    fields are nan."""

    t_s: float
    found: bool
    distance_mm: float
    depth_mm: float
    stage_mm: float
    # how far the stage moved between the read-backs it was interpolated from: between two polls
    # it moves in a burst after each command, so it lay anywhere within that span at `t_s`
    stage_span_mm: float = 0.0


@dataclass(frozen=True)
class GalvoState:
    """Lateral aiming offset (y, z) at the focal plane that the galvos apply, in mm."""

    t_s: float
    offset_mm: tuple[float, float]


@dataclass(frozen=True)
class StageState:
    """Reference-arm stage position along its travel, in mm."""

    t_s: float
    position_mm: float


@dataclass(frozen=True)
class ControlStatus:
    """What the control loop decided in its last cycle (published every cycle)."""

    t_s: float
    state: str
    mode: str
    armed: bool
    aligned: bool
    fault: str | None
    robot_command_mm: Vec
    galvo_offset_mm: tuple[float, float]
    stage_mm: float
    error_mm: Vec | None
    interventions: int
    overruns: int
    planner_errors: int = 0  # cycles the trajectory planner failed and braking took over
    hold: str | None = None  # why the approach holds this cycle (stand-off cross-check, a blink)
    withdrawal: str | None = None  # why the scanner withdraws (a head turn, the face gone, ...)


@dataclass(frozen=True)
class BScanImage:
    """A processed B-scan for display: `image_u8` is depth × lateral (rows = depth from the top of
    the OCT window), log magnitude mapped to 0..255 over `db_range`."""

    t_s: float
    kind: str  # "raster" | "cross-y" | "cross-z"
    index: int  # B-scan number within its volume or cross
    image_u8: NDArray[np.uint8]
    width_mm: float
    depth_mm: float
    db_range: tuple[float, float]


@dataclass(frozen=True)
class VolumeImages:
    """The last acquired volume's en-face maximum-intensity projection and its middle B-scan."""

    t_s: float
    mip_u8: NDArray[np.uint8]  # slow axis × fast axis
    middle_bscan_u8: NDArray[np.uint8]  # depth × lateral
    width_mm: float
    height_mm: float
    depth_mm: float
    metrics: dict[str, float]


@dataclass
class Stamped(Generic[S]):
    seq: int
    t_received_s: float
    sample: S


class Slot(Generic[S]):
    """The latest sample of one stream, plus a short history for the recorder and the console.

    Threads: a slot may be put from one thread and read from others (the control loop's thread
    puts `control` and `galvo`; the event loop's thread reads them). `latest` is one reference,
    read whole; a sample once put is never changed; `put` and `since` hold the slot's lock, so a
    reader of the history sees seq and history agree."""

    def __init__(self, name: str, history: int = 0) -> None:
        self.name = name
        self.seq = 0
        self.latest: Stamped[S] | None = None
        self.history: deque[Stamped[S]] = deque(maxlen=history)  # maxlen 0: keeps nothing
        self._lock = threading.Lock()
        # called with every sample as it is put (the recorder: a reader that polls the short
        # history loses samples whenever the event loop stalls longer than the history lasts)
        self._on_put: Callable[[Stamped[S]], None] | None = None

    def put(self, sample: S, t_received_s: float) -> Stamped[S]:
        with self._lock:
            self.seq += 1
            stamped = Stamped(self.seq, t_received_s, sample)
            self.history.append(stamped)
            self.latest = stamped
            if self._on_put is not None:  # under the lock: in the order put (a deque append)
                try:
                    self._on_put(stamped)
                except Exception:  # a subscriber (the recorder) must not fail a driver's put
                    self._on_put = None
                    log.exception("a subscriber of a slot failed and was removed")
            return stamped

    def subscribe(self, hook: Callable[[Stamped[S]], None] | None) -> Stamped[S] | None:
        """Call `hook` (cheap, thread-safe: it runs on the putting thread, under the slot's lock)
        with every sample put from now on; None unsubscribes. Returns the latest sample, read
        in the same step, so a subscriber misses none and sees none twice. A slot has one
        subscriber: a second one is an error, not a silent replacement of the first."""
        with self._lock:
            if hook is not None and self._on_put is not None and self._on_put != hook:
                raise RuntimeError("this slot already has a subscriber")
            self._on_put = hook
            return self.latest

    def get(self) -> S | None:
        latest = self.latest
        return None if latest is None else latest.sample

    def since(self, seq: int) -> tuple[list[Stamped[S]], int]:
        """The samples of the history put after `seq` (oldest first; those the history no longer
        holds are gone) and the slot's seq now, as one consistent reading."""
        with self._lock:
            hist = self.history
            n_new = min(self.seq - seq, len(hist))
            # indexing a deque from its right end is O(k): only the few new samples are touched
            return [hist[-i] for i in range(n_new, 0, -1)], self.seq

    def recent(self) -> list[Stamped[S]]:
        """The history, oldest first, as one consistent reading."""
        with self._lock:
            return list(self.history)


@dataclass
class DeviceHealth:
    """Per-device counters the daemon keeps for the status line and the console."""

    name: str
    samples: int = 0
    errors: int = 0
    last_t_s: float | None = None
    link: str = "down"
    last_error: str | None = None
    # a condition the device reports while it lasts and that makes it unusable (EGM: motors
    # off, RAPID stopped; a stage that rejects its moves): the control loop latches it as a
    # fault, and clear-fault is refused until the driver clears it
    fault: str | None = None
    # cameras: frames the host never got or the tracker skipped as late (tracking/frame_checks.py)
    dropped: int = 0
    late: int = 0


@dataclass
class SharedState:
    # 0.5 s of EGM feedback (250 Hz): the eye trackers place the scanner where the robot was when
    # their frame was exposed, which is up to [tracking] eye_frame_max_age_s before it arrives
    robot: Slot[RobotFeedback] = field(default_factory=lambda: Slot("robot", history=125))
    eye_left: Slot[EyeEstimate] = field(default_factory=lambda: Slot("eye_left"))
    eye_right: Slot[EyeEstimate] = field(default_factory=lambda: Slot("eye_right"))
    pupil: Slot[PupilEstimate] = field(default_factory=lambda: Slot("pupil"))
    galvo: Slot[GalvoState] = field(default_factory=lambda: Slot("galvo"))
    # a short history: the OCT's apex measurement takes the stage's read-back at its B-scan's time
    stage: Slot[StageState] = field(default_factory=lambda: Slot("stage", history=8))
    apex: Slot[ApexMeasurement] = field(default_factory=lambda: Slot("apex"))
    control: Slot[ControlStatus] = field(default_factory=lambda: Slot("control", history=2500))
    # a short history for the recorder, which reads it every record.poll_period_s: a volume's
    # B-scans come faster than one per poll, and each one is kept
    bscan: Slot[BScanImage] = field(default_factory=lambda: Slot("bscan", history=64))
    volume: Slot[VolumeImages] = field(default_factory=lambda: Slot("volume", history=4))
    health: dict[str, DeviceHealth] = field(default_factory=dict)
    faults: list[str] = field(default_factory=list)

    def device(self, name: str) -> DeviceHealth:
        if name not in self.health:
            self.health[name] = DeviceHealth(name)
        return self.health[name]
