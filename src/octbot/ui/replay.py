"""The replay view: a recorded session (record/reader.py) as the `Snapshot`s the live console's
panels read, at any time t of the recording.

`ReplaySource` indexes the recording once, by topic and time (sorted times per topic, so the
message at or before t is one bisect); `snapshot(t, since)` rebuilds the view-model from the
latest message of each topic at or before t: the controller's status from `/control/step`
(its output plus the status' counters), the robot's feedback, the trackers' estimates, the
aiming read-backs, the B-scan and volume images (decoded when shown, the latest few kept), the
health table, faults, safety interventions, and the e-stop from the operator commands journal.
Not recorded, so never shown: the simulated world's ground truth, the devices' latencies other
than the robot's (its receipt time is recorded).

`Player` is the timeline's clock: a time in the recording that advances at `speed` × the wall
clock while playing; pure arithmetic on the times it is given, so a test drives it in virtual
time. The console itself (`ReplayConsole`, replay_console.py) renders with the live panels.
"""

from __future__ import annotations

import bisect
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from octbot.record.export import decode_image
from octbot.record.reader import Recorded, Recording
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
from octbot.ui.snapshot import DeviceRow, Snapshot

SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0)


def _f(v: Any) -> float:
    return float(v)  # a non-finite float is written as its repr ("nan"): float() reads both


def _vec(v: Any) -> Vec:
    return np.array([_f(x) for x in v], dtype=np.float64)


def _opt_vec(v: Any) -> Vec | None:
    return None if v is None else _vec(v)


class _Track:
    """One topic's messages sorted by time (stable: equal times keep file order)."""

    def __init__(self, messages: list[Recorded]) -> None:
        self.messages = sorted(messages, key=lambda m: m.log_time_ns)
        self.t_ns = [m.log_time_ns for m in self.messages]

    def index(self, t_ns: int) -> int:
        """The index of the last message at or before `t_ns` (-1: none yet)."""
        return bisect.bisect_right(self.t_ns, t_ns) - 1

    def at(self, t_ns: int) -> Recorded | None:
        i = self.index(t_ns)
        return None if i < 0 else self.messages[i]

    def between(self, after_ns: int, upto_ns: int) -> list[Recorded]:
        """The messages in (after, upto]."""
        return self.messages[self.index(after_ns) + 1 : self.index(upto_ns) + 1]


def _ns(t_s: float) -> int:
    return round(t_s * 1e9)


def status_of(step: dict[str, Any]) -> ControlStatus | None:
    """The ControlStatus the loop published for a recorded `/control/step` (None: no output)."""
    out, counters = step["output"], step["status"] or {}
    if out is None:
        return None
    cmd = out["command"]
    return ControlStatus(
        _f(step["input"]["t_s"]),
        out["state"],
        out["mode"],
        bool(out["armed"]),
        bool(out["aligned"]),
        out["fault"],
        _vec(cmd["robot_mm"]),
        (_f(cmd["galvo_mm"][0]), _f(cmd["galvo_mm"][1])),
        _f(cmd["stage_mm"]),
        _opt_vec(out["error_mm"]),
        int(counters.get("interventions", 0)),
        int(counters.get("overruns", 0)),
        planner_errors=int(counters.get("planner_errors", 0)),
        hold=out.get("hold"),
        withdrawal=out.get("withdrawal"),
    )


def _robot(m: dict[str, Any]) -> Stamped[RobotFeedback]:
    fb = RobotFeedback(_f(m["t_s"]), _vec(m["position_mm"]), _vec(m["velocity_mm_s"]))
    return Stamped(int(m["seq"]), _f(m["t_received_s"]), fb)


def _eye(m: dict[str, Any]) -> EyeEstimate:
    return EyeEstimate(_f(m["t_s"]), m["camera"], _opt_vec(m["left_mm"]), _opt_vec(m["right_mm"]))


def _pupil(m: dict[str, Any]) -> PupilEstimate:
    return PupilEstimate(_f(m["t_s"]), bool(m["found"]), _vec(m["position_mm"]))


def _galvo(m: dict[str, Any]) -> GalvoState:
    return GalvoState(_f(m["t_s"]), (_f(m["offset_mm"][0]), _f(m["offset_mm"][1])))


def _stage(m: dict[str, Any]) -> StageState:
    return StageState(_f(m["t_s"]), _f(m["position_mm"]))


def _device(d: dict[str, Any], latency_s: float | None) -> DeviceRow:
    last = d.get("last_t_s")
    return DeviceRow(
        d["name"], int(d["samples"]), int(d["errors"]), None if last is None else _f(last),
        d["link"], d.get("last_error"), latency_s, int(d.get("dropped", 0)), int(d.get("late", 0)),
    )


@dataclass(frozen=True)
class _Image:
    """A recorded image and what describes it (its info message, written just after it)."""

    image: Recorded
    info: dict[str, Any]
    middle: Recorded | None = None  # a volume's middle B-scan (its MIP is `image`)


def _pairs(rec: Recording, image_topic: str, info_topic: str) -> list[tuple[int, _Image]]:
    """Images and their infos, paired in file order (the recorder writes the image first)."""
    out: list[tuple[int, _Image]] = []
    pending: Recorded | None = None
    middle: Recorded | None = None
    for m in rec.messages:
        if m.topic == image_topic:
            pending, middle = m, None
        elif m.topic == "/oct/volume_bscan" and image_topic == "/oct/mip":
            middle = m
        elif m.topic == info_topic and pending is not None:
            out.append((m.log_time_ns, _Image(pending, m.message, middle)))
            pending = None
    out.sort(key=lambda p: p[0])
    return out


class ReplaySource:
    """A recording, indexed by topic and time: the console's `Snapshot` at any time in it."""

    DECODED_KEPT = 16  # decoded images kept (a seek back and forth does not re-decode)

    def __init__(self, rec: Recording) -> None:
        self.recording = rec
        by_topic: dict[str, list[Recorded]] = {}
        for m in rec.messages:
            by_topic.setdefault(m.topic, []).append(m)
        self._tracks = {name: _Track(ms) for name, ms in by_topic.items()}
        self._empty = _Track([])
        times = [m.log_time_ns for m in rec.messages]
        self.t0_s = min(times) * 1e-9 if times else 0.0
        self.t1_s = max(times) * 1e-9 if times else 0.0
        self._bscans = _pairs(rec, "/oct/bscan", "/oct/bscan_info")
        self._bscan_t = [t for t, _ in self._bscans]
        self._volumes = _pairs(rec, "/oct/mip", "/oct/volume_info")
        self._volume_t = [t for t, _ in self._volumes]
        self._decoded: OrderedDict[int, np.ndarray] = OrderedDict()
        self._estop = self._estop_changes()

    @property
    def span_s(self) -> float:
        return self.t1_s - self.t0_s

    def track(self, topic: str) -> _Track:
        return self._tracks.get(topic, self._empty)

    def clamp(self, t_s: float) -> float:
        return min(max(t_s, self.t0_s), self.t1_s)

    def _estop_changes(self) -> tuple[list[int], list[bool]]:
        """When the e-stop latched and was reset (accepted `stop` / `reset` commands): it is no
        input of the controller's steps, only of the operator's journal."""
        t, on = [], []
        for m in self.track("/health/command").messages:
            if m.message.get("error") is None and m.message["name"] in ("stop", "reset"):
                t.append(m.log_time_ns)
                on.append(m.message["name"] == "stop")
        return t, on

    def _image(self, rec: Recorded) -> np.ndarray:
        key = id(rec)
        img = self._decoded.get(key)
        if img is None:
            img = decode_image(rec.message)
            self._decoded[key] = img
            while len(self._decoded) > self.DECODED_KEPT:
                self._decoded.popitem(last=False)
        else:
            self._decoded.move_to_end(key)
        return img

    def _bscan(self, t_ns: int) -> Stamped[BScanImage] | None:
        i = bisect.bisect_right(self._bscan_t, t_ns) - 1
        if i < 0:
            return None
        pair = self._bscans[i][1]
        info = pair.info
        b = BScanImage(_f(info["t_s"]), info["kind"], int(info["index"]), self._image(pair.image),
                       _f(info["width_mm"]), _f(info["depth_mm"]),
                       (_f(info["db_range"][0]), _f(info["db_range"][1])))
        return Stamped(int(info["seq"]), b.t_s, b)

    def _volume(self, t_ns: int) -> Stamped[VolumeImages] | None:
        i = bisect.bisect_right(self._volume_t, t_ns) - 1
        if i < 0:
            return None
        pair = self._volumes[i][1]
        info = pair.info
        mip = self._image(pair.image)
        middle = self._image(pair.middle) if pair.middle is not None else np.zeros_like(mip)
        metrics = {str(k): _f(v) for k, v in (info.get("metrics") or {}).items()}
        v = VolumeImages(_f(info["t_s"]), mip, middle, _f(info["width_mm"]),
                         _f(info["height_mm"]), _f(info["depth_mm"]), metrics)
        return Stamped(int(info["seq"]), v.t_s, v)

    def statuses(self, after_s: float, upto_s: float) -> list[ControlStatus]:
        """The controller's statuses published in (after, upto], oldest first."""
        out = []
        for m in self.track("/control/step").between(_ns(after_s), _ns(upto_s)):
            st = status_of(m.message)
            if st is not None:
                out.append(st)
        return out

    def positions(self, after_s: float, upto_s: float, hz: float) -> list[tuple[float, Vec]]:
        """The robot's position in (after, upto] at ≤ `hz` (what the live console's position plot
        samples once per tick)."""
        out: list[tuple[float, Vec]] = []
        last = -math.inf
        for m in self.track("/robot/feedback").between(_ns(after_s), _ns(upto_s)):
            if m.t_s - last >= 1.0 / hz:
                last = m.t_s
                out.append((m.t_s, _vec(m.message["position_mm"])))
        return out

    def faults(self, upto_s: float) -> list[str]:
        """Every fault recorded up to `upto_s`, oldest first."""
        track = self.track("/health/fault")
        return [m.message["message"] for m in track.messages[: track.index(_ns(upto_s)) + 1]]

    def snapshot(self, t_s: float, since_s: float | None = None) -> Snapshot:
        """The view at `t_s`; `since_s`: the previous snapshot's time, so `control_new` and
        `faults_new` hold what was published after it (None: nothing is new)."""
        t = _ns(t_s)
        prev = t if since_s is None else _ns(since_s)
        steps = self.track("/control/step")
        i = steps.index(t)
        step = None if i < 0 else steps.messages[i].message
        control = None if step is None else status_of(step)
        new = [] if since_s is None else self.statuses(since_s, t_s)
        robot_m = self.track("/robot/feedback").at(t)
        robot = None if robot_m is None else _robot(robot_m.message)

        def latest(topic: str, make: Any) -> Any:
            m = self.track(topic).at(t)
            return None if m is None else make(m.message)

        faults = self.track("/health/fault")
        n_faults = faults.index(t) + 1
        faults_new = [] if since_s is None else [
            m.message["message"] for m in faults.between(prev, t)]
        health = self.track("/health/devices").at(t)
        devices: list[DeviceRow] = []
        if health is not None:
            for name, d in health.message["devices"].items():
                latency = None
                if name == "robot" and robot is not None:
                    latency = robot.t_received_s - robot.sample.t_s
                devices.append(_device({"name": name, **d}, latency))
        safety = self.track("/control/safety")
        interventions = [(_f(m.message["t_s"]), m.message["what"])
                         for m in safety.messages[max(0, safety.index(t) - 7):
                                                  safety.index(t) + 1]]
        if step is not None and step["output"] is not None:
            armed, mode = bool(step["output"]["armed"]), str(step["output"]["mode"])
        elif step is not None:
            armed, mode = bool(step["input"]["armed"]), str(step["input"]["mode"])
        else:
            cfg = self.recording.config
            armed = bool(cfg.get("control", {}).get("auto_arm", False))
            mode = str(cfg.get("control", {}).get("mode", "pupil"))
        e = bisect.bisect_right(self._estop[0], t) - 1
        return Snapshot(
            t_s=t_s,
            control=control,
            control_new=new,
            control_seq=0 if step is None else int(step["k"]),
            robot=None if robot is None else robot.sample,
            eye_left=latest("/tracking/eye_left", _eye),
            eye_right=latest("/tracking/eye_right", _eye),
            pupil=latest("/tracking/pupil", _pupil),
            galvo=latest("/aiming/galvo", _galvo),
            stage=latest("/aiming/stage", _stage),
            bscan=self._bscan(t),
            volume=self._volume(t),
            devices=devices,
            faults_new=faults_new,
            faults_seen=n_faults,
            interventions=interventions,
            cycles=0 if step is None else int(step["k"]),
            missed=0 if control is None else control.overruns,
            armed=armed,
            estop=e >= 0 and self._estop[1][e],
            mode=mode,
            truth=None,
            extra={"replay": True},
        )


class Player:
    """The timeline: a time in [t0, t1] that, while playing, advances at `speed` × the wall
    time passed to `tick`. It pauses by itself at the end."""

    def __init__(self, t0_s: float, t1_s: float, speed: float = 1.0,
                 start_s: float | None = None) -> None:
        if speed <= 0 or not math.isfinite(speed):
            raise ValueError(f"replay speed must be a positive number, not {speed}")
        self.t0_s, self.t1_s = t0_s, t1_s
        self.speed = speed
        self.t_s = t0_s if start_s is None else min(max(start_s, t0_s), t1_s)
        self.playing = False
        self._wall: float | None = None

    def play(self, wall_s: float) -> None:
        if self.t_s >= self.t1_s:  # at the end: play from the start again
            self.t_s = self.t0_s
        self.playing = True
        self._wall = wall_s

    def pause(self) -> None:
        self.playing = False
        self._wall = None

    def seek(self, t_s: float, wall_s: float | None = None) -> None:
        self.t_s = min(max(t_s, self.t0_s), self.t1_s)
        if self.playing:
            self._wall = wall_s

    def set_speed(self, speed: float, wall_s: float) -> None:
        self.tick(wall_s)  # the time played so far at the old speed
        self.speed = speed

    def tick(self, wall_s: float) -> float:
        """Advance to wall time `wall_s`; the recording's time now."""
        if self.playing:
            if self._wall is not None:
                self.t_s = min(self.t_s + (wall_s - self._wall) * self.speed, self.t1_s)
            self._wall = wall_s
            if self.t_s >= self.t1_s:
                self.pause()
        return self.t_s
