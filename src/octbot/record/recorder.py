"""The daemon-side recorder: what the session did, into one MCAP file (writer.py).

Where each group comes from:
- control: the loop hands over every step — the `ControlInput` it consumed (the snapshot of the
  robot feedback, the trackers' estimates with their sequence numbers, the operator's inputs),
  the `ControlOutput` it computed and the `ControlStatus` it published — through `step()`, a
  deque append on the loop's thread (nothing waited on). So the file holds the controller's
  inputs exactly as the loop saw them, and a re-run is exact (experiments/rerun.py). Mode
  transitions, planner fallbacks and the aiming commands are derived from the steps on the
  writer's thread; safety interventions are read from the supervisor's list;
- robot feedback: every sample, handed over as it is put (`Slot.subscribe`), never lost to a
  stalled event loop; galvo and stage read-backs, tracker estimates: SharedState, read every
  `record.poll_period_s` on the event loop's thread;
- health: the devices' counters every `record.health_period_s`, each new fault, every operator
  command with who sent it (`command()`), and the recorder's own counters (its drops included);
- set-up: the config as loaded, first in the file (and as the `octbot` metadata record);
- OCT: every B-scan (live ones decimated by `record.bscan_every`) and each volume's MIP and middle
  B-scan, as PNG (lossless); cameras: `frame()`, decimated per camera, depth as 16-bit PNG.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import json
import logging
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np

from octbot.clock import Clock
from octbot.config import Config, to_dict
from octbot.record.schema import (
    SCHEMA_VERSION,
    camera_topic,
    compressed_image,
    jsonable,
)
from octbot.record.writer import Message, RecordWriter, open_file
from octbot.state import BScanImage, SharedState, Stamped, VolumeImages

log = logging.getLogger("octbot.record")


def session_path(folder: Path, wall_s: float | None = None) -> Path:
    """`octbot-YYYYmmddTHHMMSSZ.mcap` in `folder` (UTC start time), `-2`, `-3`… if taken."""
    t = datetime.datetime.fromtimestamp(time.time() if wall_s is None else wall_s, datetime.UTC)
    stem = f"octbot-{t:%Y%m%dT%H%M%SZ}"
    path = folder / f"{stem}.mcap"
    n = 2
    while path.exists():
        path = folder / f"{stem}-{n}.mcap"
        n += 1
    return path


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of {img.shape} {img.dtype}")
    return buf.tobytes()


def _encode_image(img: np.ndarray, fmt: str, quality: int) -> bytes:
    if fmt == "png" or img.dtype != np.uint8:  # depth (uint16) is always PNG: lossless
        return _png(img)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of {img.shape}")
    return buf.tobytes()


class Converter:
    """Queued samples into messages, on the writer's thread (it keeps what the derived topics
    need: the last state for transitions, the planner's count)."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg.record
        self._last_state: str | None = None
        self._last_mode: str | None = None
        self._planner_errors = 0
        self._robot_n = 0
        self._last_aim: tuple[Any, Any] | None = None

    def __call__(self, item: tuple[Any, ...]) -> Iterable[Message]:
        kind = item[0]
        if kind == "step":
            return self._step(*item[1:])
        if kind == "robot":
            return self._robot(item[1])
        if kind == "slot":
            _, topic, stamped = item
            body = jsonable(stamped.sample)
            body["seq"] = stamped.seq
            return [(topic, stamped.sample.t_s, body)]
        if kind == "bscan":
            return self._bscan(item[1])
        if kind == "volume":
            return self._volume(item[1])
        if kind == "frame":
            _, topic, camera, fmt, t_s, img = item
            data = _encode_image(img, fmt, self.cfg.jpeg_quality)
            return [(topic, t_s, compressed_image(t_s, camera, "png" if img.dtype != np.uint8
                                                  else fmt, data))]
        if kind == "message":  # already a message: (topic, t_s, body)
            return [item[1]]
        raise ValueError(f"unknown recorder item {kind!r}")

    def _step(self, k: int, inp: Any, out: Any, status: Any, held: bool) -> list[Message]:
        t = inp.t_s
        out_j = None if out is None else jsonable(out)
        # the status repeats the output; only its own counters are kept
        st_j = None if status is None else {
            "interventions": status.interventions, "overruns": status.overruns,
            "planner_errors": status.planner_errors}
        msgs: list[Message] = [("/control/step", t, {
            "k": k, "input": jsonable(inp), "output": out_j, "held": held, "status": st_j})]
        if out is not None and out_j is not None:
            cmd = out_j["command"]
            aim = (cmd["galvo_mm"], cmd["stage_mm"])
            if aim != self._last_aim:  # the aiming commands when they change
                self._last_aim = aim
                msgs.append(("/aiming/command", t, {"t_s": t, "galvo_mm": cmd["galvo_mm"],
                                                    "stage_mm": cmd["stage_mm"]}))
            state = out_j["state"]
            if state != self._last_state or out.mode != self._last_mode:
                msgs.append(("/control/transition", t, {
                    "t_s": t, "from": self._last_state, "to": state, "mode": out.mode,
                    "armed": bool(out.armed)}))
                self._last_state, self._last_mode = state, out.mode
        if status is not None and status.planner_errors != self._planner_errors:
            self._planner_errors = status.planner_errors
            msgs.append(("/control/planner", t, {"t_s": t, "planner_errors": status.planner_errors,
                                                 "hold": status.hold}))
        return msgs

    def _robot(self, stamped: Stamped[Any]) -> list[Message]:
        fb = stamped.sample
        body = jsonable(fb)
        body["seq"] = stamped.seq
        body["t_received_s"] = stamped.t_received_s
        msgs: list[Message] = [("/robot/feedback", fb.t_s, body)]
        self._robot_n += 1
        if self._robot_n % self.cfg.tf_every == 1 or self.cfg.tf_every == 1:
            p = fb.position_mm
            msgs.append(("/tf", fb.t_s, {
                "timestamp": _stamp(fb.t_s), "parent_frame_id": "robot",
                "child_frame_id": "scanner",
                "translation": {"x": p[0] * 1e-3, "y": p[1] * 1e-3, "z": p[2] * 1e-3},  # metres
                "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}))
        return msgs

    def _bscan(self, stamped: Stamped[BScanImage]) -> list[Message]:
        b = stamped.sample
        rows, cols = b.image_u8.shape[:2]
        # a volume's B-scans losslessly (export.py stacks them); live ones as configured
        fmt = "png" if b.kind == "raster" else self.cfg.bscan_format
        data = _encode_image(b.image_u8, fmt, self.cfg.jpeg_quality)
        return [
            ("/oct/bscan", b.t_s, compressed_image(b.t_s, f"oct/{b.kind}", fmt, data)),
            ("/oct/bscan_info", b.t_s, {"t_s": b.t_s, "seq": stamped.seq, "kind": b.kind,
                                        "index": b.index, "rows": rows, "cols": cols,
                                        "width_mm": b.width_mm, "depth_mm": b.depth_mm,
                                        "db_range": list(b.db_range)}),
        ]

    def _volume(self, stamped: Stamped[VolumeImages]) -> list[Message]:
        v = stamped.sample
        return [
            ("/oct/mip", v.t_s, compressed_image(v.t_s, "oct/mip", "png", _png(v.mip_u8))),
            ("/oct/volume_bscan", v.t_s, compressed_image(v.t_s, "oct/middle", "png",
                                                          _png(v.middle_bscan_u8))),
            ("/oct/volume_info", v.t_s, {"t_s": v.t_s, "seq": stamped.seq,
                                         "width_mm": v.width_mm, "height_mm": v.height_mm,
                                         "depth_mm": v.depth_mm,
                                         "metrics": jsonable(v.metrics)}),
        ]


def _stamp(t_s: float) -> dict[str, int]:
    from octbot.record.schema import stamp

    return stamp(t_s)


class Recorder:
    """One recording: `start()` opens the file; the loop's `step()` and the daemon's `command()`,
    `fault()`, `event()` feed it; `run()` (a task) reads SharedState; `stop()` closes it."""

    def __init__(
        self,
        cfg: Config,
        state: SharedState,
        clock: Clock,
        folder: Path,
        cameras: Iterable[tuple[str, str, str]] = (),  # (camera, what, format) image streams
        interventions: Callable[[], tuple[int, list[Any]]] = lambda: (0, []),
        opener: Callable[[Path], IO[bytes]] = open_file,
        quiet: Callable[[], None] = lambda: None,
        metadata: dict[str, str] | None = None,
        realtime: bool = False,
    ) -> None:
        self.realtime = realtime
        self.cfg = cfg
        self.extra_metadata = dict(metadata or {})
        self.state = state
        self.clock = clock
        self.folder = folder
        self.cameras = {(c, w): fmt for c, w, fmt in cameras}
        self._camera_n: dict[tuple[str, str], int] = {}
        self.interventions = interventions
        self.opener = opener
        self.quiet = quiet
        self.writer: RecordWriter | None = None
        self.error: str | None = None  # why it could not start (the writer's own: writer.error)
        self._k = 0
        self._seqs: dict[str, int] = {}
        self._interventions_seen = 0
        self._faults_seen = 0
        self._bscans_live = 0
        self._last_health_s = -1e18

    @property
    def path(self) -> Path | None:
        return None if self.writer is None else self.writer.path

    @property
    def active(self) -> bool:
        return self.writer is not None and self.writer.accepting

    def start(self) -> Path | None:
        """Open the session's file; an OSError (no permission, a read-only folder) is reported
        (`status()["error"]`, the health) and the session goes on unrecorded: None."""
        rc = self.cfg.record
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            path = session_path(self.folder)
            extra = [camera_topic(c, w) for c, w in self.cameras]
            t0 = self.clock.now()
            meta = {"started_utc": datetime.datetime.now(datetime.UTC).isoformat(),
                    "clock_t0_s": repr(t0), "config_source": self.cfg.source,
                    "config": json.dumps(to_dict(self.cfg)), **self.extra_metadata}
            self.writer = RecordWriter(path, rc, Converter(self.cfg), meta, extra,
                                       opener=self.opener, quiet=self.quiet,
                                       realtime=self.realtime)
            self._faults_seen = len(self.state.faults)
            self._seqs = {}
            self.writer.start([("/setup/config", t0, {"config": jsonable(to_dict(self.cfg)),
                                                      "source": self.cfg.source})])
            # every feedback sample as it is put (see `_robot_put`), the current one first
            latest = self.state.robot.subscribe(self._robot_put)
            if latest is not None:
                self.writer.control(("robot", latest))
        except OSError as exc:
            self.error = f"cannot record into {self.folder}: {exc.strerror or exc}"
            log.error("%s; the session goes on unrecorded", self.error)
            self.writer = None
            self._health()
            return None
        self.error = None
        log.info("recording to %s (schema v%d)", path, SCHEMA_VERSION)
        return path

    def stop(self, wait: bool = True) -> None:
        """End the recording; `wait`: until the file is closed (see RecordWriter.stop)."""
        w = self.writer
        if w is None:
            return
        self.state.robot.subscribe(None)
        if w.accepting:
            self._poll()  # the last samples, and the final counters
            self._health_message()
        w.stop(wait)
        self._health()

    # ------------------------------------------------------------------------- the feeds
    def step(self, inp: Any, out: Any, status: Any, held: bool) -> None:
        """(The control loop's thread, every step) the step's input, output and status."""
        w = self.writer
        if w is not None and w.accepting:
            self._k += 1
            w.control(("step", self._k, inp, out, status, held))

    def event(self, t_s: float, what: str) -> None:
        """An operator action on the controller between steps (clear-fault): the re-run applies
        it at the same place in the sequence of steps."""
        self._message("/control/event", t_s, {"t_s": t_s, "what": what})

    def command(self, name: str, value: str | None, source: str, error: str | None) -> None:
        t = self.clock.now()
        self._message("/health/command", t, {"t_s": t, "name": name, "value": value,
                                             "source": source, "error": error})

    def frame(self, camera: str, what: str, t_s: float, img: np.ndarray) -> None:
        """(A camera task) a frame; every Nth is queued (`record.*_camera_every`), the others
        skipped; a full queue drops it (counted)."""
        key = (camera, what)
        w = self.writer
        if w is None or not w.accepting or key not in self.cameras:
            return
        n = self._camera_n.get(key, 0)
        self._camera_n[key] = n + 1
        every = (self.cfg.record.eye_camera_every if camera.startswith("eye")
                 else self.cfg.record.pupil_camera_every)
        if n % every:
            return
        topic = f"/camera/{camera}/{what}"
        w.image(topic, ("frame", topic, camera, self.cameras[key], t_s, img))

    def _robot_put(self, stamped: Stamped[Any]) -> None:
        """(The thread that puts the feedback, under its slot's lock) every EGM sample, queued
        as it arrives: polling the slot's 0.5 s history lost samples whenever the event loop
        stalled longer (1,099 of 1,439 recorded in one 4 s run)."""
        w = self.writer
        if w is not None and w.accepting:
            w.control(("robot", stamped))

    def _message(self, topic: str, t_s: float, body: dict[str, Any]) -> None:
        w = self.writer
        if w is not None and w.accepting:
            w.control(("message", (topic, t_s, body)))

    # ---------------------------------------------------------------- the event loop's task
    async def run(self) -> None:
        period = self.cfg.record.poll_period_s
        while True:
            await self.clock.sleep_until(self.clock.now() + period)
            try:
                self._poll()
                if self.clock.now() - self._last_health_s >= self.cfg.record.health_period_s:
                    self._health_message()
                    self._health()
            except Exception:  # a sample the recorder cannot read must not end the session
                log.exception("the recorder's poll failed")

    def _new(self, name: str, slot: Any) -> list[Stamped[Any]]:
        items, seq = slot.since(self._seqs.get(name, 0))
        self._seqs[name] = seq
        return items

    def _latest(self, name: str, slot: Any) -> Stamped[Any] | None:
        latest = slot.latest
        if latest is None or latest.seq == self._seqs.get(name):
            return None
        self._seqs[name] = latest.seq
        return latest

    def _poll(self) -> None:
        w = self.writer
        if w is None or not w.accepting:
            return
        st = self.state
        for name, topic in (("eye_left", "/tracking/eye_left"),
                            ("eye_right", "/tracking/eye_right"),
                            ("pupil", "/tracking/pupil"), ("galvo", "/aiming/galvo"),
                            ("stage", "/aiming/stage")):
            latest = self._latest(name, getattr(st, name))
            if latest is not None:
                w.control(("slot", topic, latest))
        for b in self._new("bscan", st.bscan):
            live = b.sample.kind != "raster"
            if live:
                self._bscans_live += 1
                if (self._bscans_live - 1) % self.cfg.record.bscan_every:
                    continue
            w.image("/oct/bscan", ("bscan", b))
        for v in self._new("volume", st.volume):
            w.image("/oct/mip", ("volume", v))
        count, last = self.interventions()
        new = count - self._interventions_seen
        if new > 0:
            for i, iv in enumerate(last[-min(new, len(last)):]):
                w.control(("message", ("/control/safety", iv.t_s, {
                    "t_s": iv.t_s, "what": iv.what,
                    "count": count - min(new, len(last)) + i + 1})))
            self._interventions_seen = count
        faults = st.faults
        while self._faults_seen < len(faults):
            t = self.clock.now()
            w.control(("message", ("/health/fault", t, {"t_s": t,
                                                         "message": faults[self._faults_seen]})))
            self._faults_seen += 1

    def _health_message(self) -> None:
        w = self.writer
        if w is None or not w.accepting:
            return
        t = self.clock.now()
        self._last_health_s = t
        devices = {name: jsonable(h) for name, h in list(self.state.health.items())}
        w.control(("message", ("/health/devices", t, {"t_s": t, "devices": devices,
                                                      "faults": list(self.state.faults)})))
        s = w.status()
        w.control(("message", ("/health/recorder", t, {
            "t_s": t, "messages": s["messages"], "bytes": s["bytes"], "dropped": s["dropped"],
            "error": s["error"]})))

    def _health(self) -> None:
        """The recorder as a device in the health table: link up while it writes, its last
        error; never a `fault` (that would withdraw the scanner: the rig goes on unrecorded)."""
        h = self.state.device("recorder")
        w = self.writer
        error = self.error or (None if w is None else w.error)
        h.link = "up" if self.active else "down"
        if w is not None:
            h.samples = w.messages
            h.dropped = sum(w.dropped.values())
        if error is not None and h.last_error != error:
            h.errors += 1
            h.last_error = error
        h.last_t_s = self.clock.now()

    def status(self) -> dict[str, Any]:
        """For `serve --json` and the console: file, messages, bytes, drops per stream, error."""
        w = self.writer
        if w is None:
            return {"path": None, "recording": False, "messages": 0, "bytes": 0, "dropped": {},
                    "error": self.error}
        s = w.status()
        s["error"] = self.error or s["error"]
        return s


async def cancel(task: asyncio.Task[None] | None) -> None:
    if task is None:
        return
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
