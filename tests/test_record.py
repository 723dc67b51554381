"""The recorder: every message type round-trips; a truncated file reads back and recovers; a full
disk ends the recording, not the session; the re-run is exact; another schema version is refused
clearly; `serve --record` writes a file the mcap library opens, and a kill -9 keeps its data."""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from octbot import config
from octbot.control.controller import Controller
from octbot.control.loop import OperatorInputs, snapshot
from octbot.control.safety import SafetySupervisor
from octbot.experiments.rerun import rerun
from octbot.record import reader
from octbot.record.export import export_volumes
from octbot.record.recorder import Recorder
from octbot.record.schema import SCHEMA_VERSION, TOPICS, jsonable
from octbot.state import (
    BScanImage,
    ControlStatus,
    EyeEstimate,
    GalvoState,
    PupilEstimate,
    RobotFeedback,
    SharedState,
    StageState,
    VolumeImages,
    vec,
)
from virtual_rig import run_daemon, until
from waiting import wait_for

SRC = Path(__file__).resolve().parents[1] / "src"


class FixedClock:
    virtual = True
    thread_safe = False

    def __init__(self) -> None:
        self.t = 1.0

    def now(self) -> float:
        return self.t


def _filled_state() -> SharedState:
    st = SharedState()
    st.robot.put(RobotFeedback(1.0, vec(400.0, 1.0, 2.0), vec(0.5, 0.0, -0.25)), 1.001)
    st.eye_left.put(EyeEstimate(1.0, "left", vec(500.0, 30.0, 0.0), None), 1.0)
    st.eye_right.put(EyeEstimate(1.0, "right", vec(500.0, 30.0, 0.1), vec(500, -30, 0)), 1.0)
    st.pupil.put(PupilEstimate(1.0, True, vec(0.1, 0.2, 0.3)), 1.0)
    st.galvo.put(GalvoState(1.0, (0.25, -0.5)), 1.0)
    st.stage.put(StageState(1.0, 12.5), 1.0)
    rng = np.random.default_rng(0)
    for i in range(3):
        st.bscan.put(BScanImage(1.0 + i * 0.01, "raster", i,
                                rng.integers(0, 255, (40, 30), dtype=np.uint8), 12.0, 7.4,
                                (-25.0, 45.0)), 1.0)
    st.volume.put(VolumeImages(1.1, rng.integers(0, 255, (3, 30), dtype=np.uint8),
                               rng.integers(0, 255, (40, 30), dtype=np.uint8), 12.0, 9.0, 7.4,
                               {"apex_found": 1.0}), 1.1)
    st.device("robot").samples = 7
    return st


class _Iv:
    def __init__(self, t_s: float, what: str) -> None:
        self.t_s, self.what = t_s, what


def _record_one_of_each(tmp_path: Path, cfg: config.Config) -> tuple[Path, SharedState, Any]:
    st = _filled_state()
    clock = FixedClock()
    rec = Recorder(cfg, st, clock, tmp_path, cameras=[("eye_camera_left", "depth", "png")],
                   interventions=lambda: (1, [_Iv(1.0, "clamped x")]))
    path = rec.start()
    assert path is not None
    ctrl = Controller(cfg, SafetySupervisor(cfg))
    inp = snapshot(st, 1.0, OperatorInputs(armed=True, mode="pupil+aiming"))
    out = ctrl.run_step(inp)
    status = ControlStatus(1.0, out.state.value, out.mode, out.armed, out.aligned, None,
                           out.command.robot_mm, out.command.galvo_mm, out.command.stage_mm,
                           out.error_mm, 0, 0, planner_errors=1)
    st.faults.append("eye_camera_left failed: test")  # a fault while recording
    rec._poll()
    rec.step(inp, out, status, False)
    rec.event(1.0, "clear-fault")
    rec.command("arm", None, "console 127.0.0.1 token=yes", None)
    depth = (np.arange(20 * 30, dtype=np.uint16).reshape(20, 30) * 97)
    rec.frame("eye_camera_left", "depth", 1.0, depth)
    rec._health_message()
    rec.stop()
    assert rec.writer is not None and rec.writer.error is None
    return path, st, (inp, out, status, depth)


def test_every_message_type_round_trips(tmp_path: Path) -> None:
    cfg = config.load()
    path, st, (inp, out, _status, depth) = _record_one_of_each(tmp_path, cfg)
    r = reader.read(path)
    assert not r.truncated and r.schema_version == SCHEMA_VERSION
    topics = {m.topic for m in r.messages}
    missing = set(TOPICS) - topics
    assert not missing, f"never written: {missing}"
    assert "/camera/eye_camera_left/depth" in topics
    (step,) = r.topic("/control/step")
    assert step.message["input"] == jsonable(inp)
    assert step.message["output"] == jsonable(out)
    assert step.message["status"] == {"interventions": 0, "overruns": 0, "planner_errors": 1}
    (fb,) = r.topic("/robot/feedback")
    assert fb.message["position_mm"] == [400.0, 1.0, 2.0] and fb.message["seq"] == 1
    assert r.topic("/tracking/eye_left")[0].message["right_mm"] is None
    assert r.topic("/aiming/stage")[0].message["position_mm"] == 12.5
    assert r.topic("/health/command")[0].message["source"] == "console 127.0.0.1 token=yes"
    assert r.topic("/health/fault")[0].message["message"] == "eye_camera_left failed: test"
    assert r.topic("/control/safety")[0].message == {"t_s": 1.0, "what": "clamped x", "count": 1}
    assert r.topic("/control/planner")[0].message["planner_errors"] == 1
    assert r.config == config.to_dict(cfg)
    from octbot.record.export import decode_image

    assert np.array_equal(decode_image(r.topic("/camera/eye_camera_left/depth")[0].message), depth)
    # the B-scans of the volume come back as one volume with its voxel sizes
    written = export_volumes(r, tmp_path / "vols")
    vol = np.load(written[0])
    side = json.loads(written[0].with_suffix(".json").read_text())
    assert vol.shape == (3, 40, 30)
    assert np.array_equal(vol[2], st.bscan.latest.sample.image_u8)  # type: ignore[union-attr]
    assert side["voxel_mm"] == pytest.approx([9.0 / 3, 7.4 / 40, 12.0 / 30])
    # the library's own reader opens it, summary and all (what `mcap info` shows)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(r.messages)


def _recorded_daemon(tmp_path: Path, seconds: float, cfg: config.Config | None = None) -> Path:
    cfg = cfg or config.load()

    async def script(d: Any) -> Path:
        path = d.start_recording(tmp_path)
        await until(d, seconds)
        return path

    return run_daemon(cfg, script)


def test_rerun_is_exact_and_finds_a_difference(tmp_path: Path) -> None:
    path = _recorded_daemon(tmp_path, 2.5)
    rec = reader.read(path)
    res = rerun(rec)
    assert res.messages_compared > 500 and res.mismatches == 0, res.report()
    # a changed controller: reported where its commands first differ
    other = rerun(rec, config.replace(config.load(), control={"kp": 0.2}))
    assert other.mismatches > 0 and other.first is not None and other.max_robot_diff_mm > 0
    # a recorded output altered at one step: that step is found
    steps = [m for m in rec.messages if m.topic == "/control/step"]
    steps[300].message["output"]["command"]["stage_mm"] += 1e-9
    res = rerun(rec)
    assert res.mismatches >= 1 and res.first is not None
    assert res.first["k"] == steps[300].message["k"]
    assert res.first["field"] == "output.command.stage_mm"


def test_rerun_is_exact_in_mode_predictive_with_the_octs_apex(tmp_path: Path) -> None:
    # mode predictive's inputs include the OCT's axial measurement (state.apex): the re-run
    # must feed it back as the loop consumed it, or its commands differ
    cfg = config.replace(config.load(), control={"mode": "predictive"})
    rec = reader.read(_recorded_daemon(tmp_path, 3.0, cfg))
    steps = rec.topic("/control/step")
    assert any(s.message["input"]["apex"] is not None for s in steps)
    res = rerun(rec)
    assert res.messages_compared > 500 and res.mismatches == 0, res.report()


def test_a_truncated_file_reads_back_and_recovers(tmp_path: Path) -> None:
    path = _recorded_daemon(tmp_path, 2.0)
    full = reader.read(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    part = reader.read(cut)
    assert part.truncated and not full.truncated
    assert 0 < len(part.messages) < len(full.messages)
    assert [m.message for m in part.messages] == [m.message for m in
                                                  full.messages[: len(part.messages)]]
    fixed = tmp_path / "fixed.mcap"
    n = reader.recover(cut, fixed)
    assert n == len(part.messages)
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == n  # type: ignore[union-attr]
    assert not reader.read(fixed).truncated


class FillingDisk:
    """The stream under the mcap writer, out of space after `room` bytes."""

    def __init__(self, room: int) -> None:
        self.room = room
        self.written = 0

    def write(self, data: bytes) -> int:
        if self.written + len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.written += len(data)
        return len(data)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_a_full_disk_ends_the_recording_not_the_session(tmp_path: Path) -> None:
    cfg = config.replace(config.load(), record={"flush_period_s": 0.05, "image_queue": 4})
    st = _filled_state()
    disk = FillingDisk(200_000)

    def opener(_path: Path) -> IO[bytes]:
        return disk  # type: ignore[return-value]

    rec = Recorder(cfg, st, FixedClock(), tmp_path, opener=opener)
    assert rec.start() is not None
    ctrl = Controller(cfg, SafetySupervisor(cfg))
    inp = snapshot(st, 1.0, OperatorInputs(armed=True, mode="pupil+aiming"))
    out = ctrl.run_step(inp)
    w = rec.writer
    assert w is not None

    def feed() -> bool:
        for _ in range(50):
            rec.step(inp, out, None, False)  # never raises, whatever the writer's state
        return w.error is not None

    wait_for(feed, 20.0, "the writer to hit the full disk")
    assert "No space left" in (w.error or "") and not w.accepting
    rec._health()
    h = st.device("recorder")
    assert h.link == "down" and "No space left" in (h.last_error or "") and h.fault is None
    assert rec.status()["error"] == w.error
    rec.step(inp, out, None, False)  # still nothing raised
    rec.stop()


def test_a_file_of_another_schema_version_is_refused_clearly(tmp_path: Path) -> None:
    for version, words in ((SCHEMA_VERSION + 1, "newer"), (0, "no migration")):
        p = tmp_path / f"v{version}.mcap"
        with open(p, "wb") as f:
            w = Writer(f)
            w.start(profile="octbot")
            w.add_metadata("octbot", {"schema_version": str(version), "config": "{}"})
            w.finish()
        with pytest.raises(reader.SchemaVersionError, match=words):
            reader.read(p)
    # a migration, where one is declared, is applied
    reader.MIGRATIONS[0] = lambda topic, msg: (topic, {**msg, "migrated": True})
    try:
        p = tmp_path / "v0m.mcap"
        with open(p, "wb") as f:
            w = Writer(f)
            w.start(profile="octbot")
            w.add_metadata("octbot", {"schema_version": "0", "config": "{}"})
            sid = w.register_schema("x", "jsonschema", b"{}")
            ch = w.register_channel("/health/fault", "json", sid)
            w.add_message(ch, 1, b'{"message": "old"}', 1)
            w.finish()
        assert reader.read(p).messages[0].message == {"message": "old", "migrated": True}
    finally:
        del reader.MIGRATIONS[0]
    not_ours = tmp_path / "plain.mcap"
    with open(not_ours, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(reader.RecordingError, match="not an octbot recording"):
        reader.read(not_ours)


def _serve(args: list[str], **kw: Any) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    return subprocess.Popen([sys.executable, "-m", "octbot", "serve", "--headless", *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


def test_serve_record_writes_a_file_that_mcap_reads(tmp_path: Path) -> None:
    p = _serve(["--record", str(tmp_path), "--duration", "3", "--json"])
    out, _ = p.communicate(timeout=90)
    assert p.returncode == 0, out
    summary = json.loads(out.strip().splitlines()[-1])
    (path,) = tmp_path.glob("octbot-*.mcap")
    assert summary["record"]["path"] == str(path) and summary["record"]["error"] is None
    # no mcap CLI binary here: the mcap library's seeking reader reads its summary
    with open(path, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert r.get_header().profile == "octbot"
    assert s is not None and s.statistics is not None and s.statistics.message_count > 1000
    assert {c.topic for c in s.channels.values()} >= set(TOPICS)
    res = rerun(reader.read(path))
    assert res.mismatches == 0 and res.messages_compared > 500


def test_kill_9_keeps_all_but_the_last_second(tmp_path: Path) -> None:
    """Killed once its own status lines say it has run N s of control steps, the file holds
    steps spanning all but the last second of them (flushed every 0.5 s). The daemon's own clock
    is the measure, not the test's: a slow start or a stalled host changes neither side."""
    n_s = 4.0
    p = _serve(["--record", str(tmp_path)], start_new_session=True)
    t_first = t_last = None
    try:
        assert p.stdout is not None
        end = time.monotonic() + 60 + n_s
        for line in p.stdout:  # a status line a second: "t=   1.23 s  TrackEye  ..."
            if time.monotonic() > end:
                break
            m = re.match(r"t=\s*([0-9.]+) s  (?!waiting)", line)
            if m is None:
                continue
            t_last = float(m.group(1))
            t_first = t_last if t_first is None else t_first
            if t_last - t_first >= n_s:
                break
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.kill()
        p.wait(timeout=10)
        if p.stdout is not None:
            p.stdout.close()
    assert t_first is not None and t_last is not None and t_last - t_first >= n_s, (
        "the daemon never reported N s of control steps")
    (path,) = tmp_path.glob("octbot-*.mcap")
    rec = reader.read(path)
    assert rec.truncated
    steps = rec.topic("/control/step")
    span = steps[-1].t_s - steps[0].t_s
    assert span >= (t_last - t_first) - 1.0, f"only {span:.2f} s of steps readable"


def test_the_record_command_starts_and_stops_a_recording(tmp_path: Path) -> None:
    cfg = config.replace(config.load(), record={"dir": str(tmp_path / "console")})

    async def script(d: Any) -> Any:
        d.command("record", "on")
        path = d.recorder.path
        d.journal_command("arm", None, "console 127.0.0.1 token=yes", None)
        await until(d, 1.0)
        d.command("record", "off")
        with pytest.raises(ValueError, match="on' or 'off"):
            d.command("record", "maybe")
        return path, d.recorder

    path, rec = run_daemon(cfg, script)
    assert path.parent == tmp_path / "console"
    wait_for(lambda: rec.writer.finished, 10.0, "the writer to close the file")
    r = reader.read(path)
    assert not r.truncated and len(r.topic("/control/step")) > 100
    assert r.topic("/health/command")[0].message["name"] == "arm"
    assert rerun(r).mismatches == 0


def test_every_robot_feedback_sample_is_recorded_through_a_stalled_loop(tmp_path: Path) -> None:
    """1,439 samples (4 s of EGM at 250 Hz, more than 10 times the slot's 0.5 s history) put while
    the recorder's poll never runs — an event loop stalled for the whole run — all reach the
    file, in order, after the one current when the recording started."""
    cfg = config.load()
    st = _filled_state()
    rec = Recorder(cfg, st, FixedClock(), tmp_path)
    path = rec.start()
    assert path is not None
    n = 1439
    assert n > 10 * (st.robot.history.maxlen or 0)
    for i in range(n):
        t = 2.0 + i * 0.004
        st.robot.put(RobotFeedback(t, vec(400.0 + i * 1e-3, 0.0, 0.0), vec(0.0, 0.0, 0.0)), t)
    rec.stop()
    seqs = [m.message["seq"] for m in reader.read(path).topic("/robot/feedback")]
    assert seqs == list(range(1, n + 2))
    assert st.robot._on_put is None  # after the recording, the slot calls nobody


def test_an_image_message_spliced_is_the_json_of_its_fields() -> None:
    """`schema.encode` splices an image's base64 in rather than passing it through json.dumps
    (the GIL): the bytes must read back as the plain JSON encoding would have them, for data of
    every length around the slice boundary."""
    import base64
    import json

    from octbot.record import schema

    for n in (0, 1, 2, 3, schema.B64_SLICE - 1, schema.B64_SLICE, schema.B64_SLICE + 1,
              3 * schema.B64_SLICE + 2):
        data = bytes(np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8))
        msg = schema.compressed_image(1.25, "eye_camera_left/depth", "png", data)
        plain = {"timestamp": schema.stamp(1.25), "frame_id": "eye_camera_left/depth",
                 "data": base64.b64encode(data).decode("ascii"), "format": "png"}
        assert json.loads(schema.encode(msg)) == plain, n
        assert schema.image_bytes(json.loads(schema.encode(msg))) == data
