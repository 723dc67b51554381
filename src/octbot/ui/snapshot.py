"""What the console reads, taken on the daemon's loop between control cycles.

`take` copies references and a few numbers (the samples in SharedState are frozen dataclasses, so
the worker thread may read them at leisure); it never copies an image nor walks a long history,
so it costs tens of microseconds. Everything heavier happens in the console's worker thread.

The replay view (ui/replay.py) produces the same `Snapshot`s from a recorded session, and the
console's panels render them unchanged (with commands disabled).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from octbot.state import (
    BScanImage,
    ControlStatus,
    EyeEstimate,
    GalvoState,
    PupilEstimate,
    RobotFeedback,
    StageState,
    Stamped,
    Vec,
    VolumeImages,
)

if TYPE_CHECKING:
    from octbot.daemon import Daemon


@dataclass(frozen=True)
class DeviceRow:
    """One device's health counters, copied (DeviceHealth itself is mutated in place)."""

    name: str
    samples: int
    errors: int
    last_t_s: float | None
    link: str
    last_error: str | None
    latency_s: float | None  # receipt minus capture of its latest sample, where it has one
    dropped: int = 0  # a camera's frames never delivered, and those skipped as late
    late: int = 0


@dataclass(frozen=True)
class Truth:
    """The simulated world's ground truth (None on a real rig)."""

    present: bool
    apex_left_mm: Vec
    apex_right_mm: Vec
    pupil_offset_mm: float  # apparent pupil behind the apex, along +x


@dataclass(frozen=True)
class Snapshot:
    t_s: float
    control: ControlStatus | None
    control_new: list[ControlStatus]  # published since the previous snapshot, oldest first
    control_seq: int
    robot: RobotFeedback | None
    eye_left: EyeEstimate | None
    eye_right: EyeEstimate | None
    pupil: PupilEstimate | None
    galvo: GalvoState | None
    stage: StageState | None
    bscan: Stamped[BScanImage] | None
    volume: Stamped[VolumeImages] | None
    devices: list[DeviceRow]
    faults_new: list[str]
    faults_seen: int
    interventions: list[tuple[float, str]]
    cycles: int
    missed: int
    armed: bool
    estop: bool
    mode: str
    truth: Truth | None
    extra: dict[str, Any] = field(default_factory=dict)


# device name → the SharedState slot whose latest sample tells that device's latency
_LATENCY_SLOT = {
    "robot": "robot",
    "eye_camera_left": "eye_left",
    "eye_camera_right": "eye_right",
    "pupil_cameras": "pupil",
    "ref_arm": "stage",
    "galvo": "galvo",
}


def _latency(daemon: Daemon, device: str) -> float | None:
    slot = _LATENCY_SLOT.get(device)
    if slot is None:
        return None
    latest = getattr(daemon.state, slot).latest
    if latest is None:
        return None
    return float(latest.t_received_s - latest.sample.t_s)


def take(daemon: Daemon, control_seq: int, faults_seen: int) -> Snapshot:
    """A snapshot of `daemon` (call on the daemon's loop). `control_seq` and `faults_seen` are what
    the previous snapshot had, so only what is new is copied."""
    state = daemon.state
    ctl = state.control
    # the control loop puts from its own thread: new samples and seq in one reading
    new, ctl_seq = ctl.since(control_seq)
    control_new = [st.sample for st in new]
    faults = state.faults
    world = daemon.rig.world
    truth = None
    if world is not None:
        t = daemon.clock.now()
        head = world.head
        truth = Truth(
            head.present,
            head.apex_mm("left", t),
            head.apex_mm("right", t),
            head.apex_to_pupil_mm,
        )
    ops = daemon.ops
    armed, mode, _ = ops.read()
    return Snapshot(
        t_s=daemon.clock.now(),
        control=ctl.get(),
        control_new=control_new,
        control_seq=ctl_seq,
        robot=state.robot.get(),
        eye_left=state.eye_left.get(),
        eye_right=state.eye_right.get(),
        pupil=state.pupil.get(),
        galvo=state.galvo.get(),
        stage=state.stage.get(),
        bscan=state.bscan.latest,
        volume=state.volume.latest,
        devices=[
            DeviceRow(
                h.name,
                h.samples,
                h.errors,
                h.last_t_s,
                h.link,
                h.last_error,
                _latency(daemon, h.name),
                h.dropped,
                h.late,
            )
            for h in list(state.health.values())
        ],
        faults_new=list(faults[faults_seen:]),
        faults_seen=len(faults),
        interventions=[(i.t_s, i.what) for i in daemon.supervisor.last[-8:]],
        cycles=daemon.loop.stats.cycles,
        missed=daemon.loop.stats.missed,
        armed=armed,
        estop=ops.estop,
        mode=mode,
        truth=truth,
    )


def scanner_focal_mm(robot_mm: Vec, working_distance_mm: float) -> Vec:
    """The scanner's focal point (robot frame) for the objective at `robot_mm`."""
    return np.asarray(robot_mm, dtype=float) + np.array((working_distance_mm, 0.0, 0.0))
