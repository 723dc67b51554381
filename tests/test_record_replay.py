"""The replay view (`octbot replay FILE`): the replay source gives, at any t, the recorded message
at or before t, whichever way t was reached; the player advances in virtual time at its speed;
the replay console renders with the live panels and refuses commands; the command line serves a
recording and says clearly what is wrong with a file it cannot replay."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.writer import Writer

from octbot import config
from octbot.record import reader
from octbot.record.schema import SCHEMA_VERSION
from octbot.state import BScanImage
from octbot.ui import bench
from octbot.ui.commands import Caller
from octbot.ui.panels import status_html
from octbot.ui.replay import Player, ReplaySource
from octbot.ui.replay_console import REPLAY_REFUSAL, ReplayConsole
from virtual_rig import run_daemon, until
from waiting import wait_for

SRC = Path(__file__).resolve().parents[1] / "src"
OUT = Path(__file__).resolve().parents[1] / "test-output" / "ui"
SECONDS = 3.0


async def _publish_bscans(d: Any) -> None:
    """A B-scan every 0.25 s, each a different image (the rig's OCT is off here)."""
    frames = bench.synthetic_bscans(2)
    k = 0
    while True:
        t = d.clock.now()
        img = np.roll(frames[k % 2], 7 * k, axis=1)
        d.state.bscan.put(BScanImage(t, "cross-y", k, img, 12.0, 7.4, (-25.0, 45.0)), t)
        k += 1
        await d.clock.sleep_until(t + 0.25)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 s of the simulated rig aligning (Recovery → TrackEye → TrackPupil), recorded."""
    import asyncio

    folder = tmp_path_factory.mktemp("rec")
    cfg = config.replace(config.load(), record={"bscan_every": 1})

    async def script(d: Any) -> Path:
        path = d.start_recording(folder)
        task = asyncio.create_task(_publish_bscans(d))
        await until(d, SECONDS)
        task.cancel()
        return path

    return Path(run_daemon(cfg, script))


@pytest.fixture(scope="module")
def rec(recording: Path) -> reader.Recording:
    return reader.read(recording)


def _at_or_before(rec: reader.Recording, topic: str, t_s: float) -> reader.Recorded:
    before = [m for m in rec.topic(topic) if m.t_s <= t_s + 1e-12]
    return max(before, key=lambda m: m.log_time_ns)


def test_the_state_at_t_is_the_recorded_message_at_or_before_t(rec: reader.Recording) -> None:
    src = ReplaySource(rec)
    assert src.span_s == pytest.approx(SECONDS, abs=0.01)
    # forwards, then backwards, then forwards again: a seek depends on t only
    times = [0.5, 1.0, 1.5, 2.2, 2.9, 2.2, 0.3, 1.7, 0.5]
    seen: dict[float, tuple[Any, ...]] = {}
    for t in times:
        snap = src.snapshot(t)
        step = _at_or_before(rec, "/control/step", t).message
        assert snap.control is not None and snap.control.state == step["output"]["state"]
        assert snap.control.t_s == step["input"]["t_s"] and snap.cycles == step["k"]
        np.testing.assert_array_equal(snap.control.robot_command_mm,
                                      step["output"]["command"]["robot_mm"])
        fb = _at_or_before(rec, "/robot/feedback", t).message
        assert snap.robot is not None
        np.testing.assert_array_equal(snap.robot.position_mm, fb["position_mm"])
        pupil = _at_or_before(rec, "/tracking/pupil", t).message
        assert snap.pupil is not None and snap.pupil.t_s == pupil["t_s"]
        eye = _at_or_before(rec, "/tracking/eye_left", t).message
        assert snap.eye_left is not None and snap.eye_left.t_s == eye["t_s"]
        info = _at_or_before(rec, "/oct/bscan_info", t).message
        assert snap.bscan is not None and snap.bscan.sample.index == info["index"]
        health = _at_or_before(rec, "/health/devices", t).message
        assert {d.name for d in snap.devices} == set(health["devices"])
        key = (snap.control.state, snap.cycles, snap.bscan.sample.index,
               snap.bscan.sample.image_u8.tobytes())
        assert seen.setdefault(t, key) == key  # the same t, reached again, the same view
    # the session's states, each where the recording has it
    assert src.snapshot(1.0).control.state == "TrackEye"  # type: ignore[union-attr]
    assert src.snapshot(2.5).control.state == "TrackPupil"  # type: ignore[union-attr]
    # before any message: nothing shown yet; past the end: the last
    assert src.snapshot(src.t0_s - 1.0).control is None
    assert src.snapshot(src.t1_s + 5.0).cycles == rec.topic("/control/step")[-1].message["k"]


def test_what_is_new_since_the_previous_snapshot(rec: reader.Recording) -> None:
    src = ReplaySource(rec)
    snap = src.snapshot(2.0, since_s=1.0)
    steps = [m for m in rec.topic("/control/step") if 1.0 < m.t_s <= 2.0]
    assert [s.t_s for s in snap.control_new] == [m.message["input"]["t_s"] for m in steps]
    assert len(snap.control_new) == 250  # 1 s of the 4 ms loop
    assert src.snapshot(2.0).control_new == []  # a seek: nothing "new"


def test_play_advances_in_virtual_time_at_its_speed() -> None:
    p = Player(10.0, 20.0, speed=2.0)
    assert p.t_s == 10.0 and not p.playing
    assert p.tick(100.0) == 10.0  # paused: wall time does not move it
    p.play(100.0)
    assert p.tick(101.5) == pytest.approx(13.0)  # 1.5 s at 2×
    p.set_speed(0.25, 102.0)  # 0.5 s more at 2×, then at 0.25×
    assert p.tick(106.0) == pytest.approx(14.0 + 4.0 * 0.25)
    p.seek(12.0, 106.0)
    assert p.tick(107.0) == pytest.approx(12.25)
    p.seek(5.0, 107.0)
    assert p.t_s == 10.0  # clamped to the session
    p.pause()
    assert p.tick(200.0) == 10.0
    p.play(200.0)
    p.set_speed(4.0, 200.0)
    assert p.tick(203.0) == 20.0 and not p.playing  # the end pauses it
    p.play(203.0)
    assert p.t_s == 10.0  # Play at the end starts over
    with pytest.raises(ValueError):
        Player(0.0, 1.0, speed=0.0)


def test_the_replay_console_renders_the_live_panels_and_refuses_commands(
    rec: reader.Recording,
) -> None:
    cfg = config.from_dict(rec.config)
    console = ReplayConsole(rec, cfg, "127.0.0.1", bench.free_port(), autoplay=False)
    try:
        t0 = console.source.t0_s

        def seek(rel_s: float) -> None:
            console.seek(rel_s)
            wait_for(lambda: console.rendered_t_s == t0 + rel_s, 10.0, f"t={rel_s} drawn")

        seek(1.0)
        assert "TrackEye" in console.panels._status_text
        assert 'data-testid="octbot-replay"' in console.panels._status_text
        t1, e1 = console.panels.history.error.ordered()
        seek(2.5)
        assert "TrackPupil" in console.panels._status_text
        # the plots at t hold the window before t, whichever way t was reached
        seek(1.0)
        t2, e2 = console.panels.history.error.ordered()
        np.testing.assert_array_equal(t1, t2)
        np.testing.assert_array_equal(e1, e2)
        assert len(t1) == 250  # every status of the first second (the window is 10 s)
        assert all(b.disabled for b in console.panels.buttons.values())
        assert console.panels.mode.disabled and console.panels.acquire.disabled
        assert console.panels.motion is None  # no simulation controls
        import asyncio

        nobody = Caller("127.0.0.1", True)
        assert asyncio.run(console.panels.gate.submit("arm", None, nobody)) == REPLAY_REFUSAL
    finally:
        console.close()


def test_the_replay_console_plays_at_its_speed_in_virtual_time(rec: reader.Recording) -> None:
    wall = [100.0]  # the console's wall clock, moved by the test only
    console = ReplayConsole(rec, config.from_dict(rec.config), "127.0.0.1", bench.free_port(),
                            speed=2.0, start_s=0.5, autoplay=False, wall=lambda: wall[0])
    t0 = console.source.t0_s
    try:
        wait_for(lambda: console.rendered_t_s == t0 + 0.5, 10.0, "the start drawn")
        wall[0] += 1.0  # paused: nothing moves
        console.toggle_play()
        wait_for(lambda: console.player.playing, 5.0, "playing")
        assert console.play_button.label == "Pause"
        wall[0] += 0.25
        wait_for(lambda: console.rendered_t_s == pytest.approx(t0 + 1.0), 10.0, "0.25 s at 2×")
        assert "TrackEye" in console.panels._status_text
        console.set_speed(0.5)
        wall[0] += 1.0
        wait_for(lambda: console.rendered_t_s == pytest.approx(t0 + 1.5), 10.0, "1 s at 0.5×")
        assert "TrackPupil" in console.panels._status_text  # aligned at ≈ 1.38 s
        assert "t = 1.50 s of 3.00 s · 0.5× · playing" in console.readout.content
        wall[0] += 10.0  # past the end: it stops there
        wait_for(lambda: not console.player.playing, 10.0, "the end to pause it")
        wait_for(lambda: console.rendered_t_s == console.source.t1_s, 10.0, "the end drawn")
        assert "TrackPupil" in console.panels._status_text
        wait_for(lambda: console.play_button.label == "Play", 5.0, "the button to say Play")
    finally:
        console.close()


def test_status_banner_says_replay_only_in_a_replay(rec: reader.Recording) -> None:
    snap = ReplaySource(rec).snapshot(1.0)
    assert "REPLAY" in status_html(snap, replay=True)
    assert "REPLAY" not in status_html(snap)


def _octbot(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "octbot", *args], capture_output=True,
                          text=True, timeout=timeout, env={"PYTHONPATH": str(SRC)})


def test_replay_serves_a_recording_and_refuses_bad_files_in_one_line(
    recording: Path, tmp_path: Path
) -> None:
    ok = _octbot("replay", str(recording), "--port", "0", "--duration", "1", "--speed", "2")
    assert ok.returncode == 0, ok.stderr
    assert "in the console on http://127.0.0.1:" in ok.stdout and "?token=" in ok.stdout

    missing = _octbot("replay", str(tmp_path / "none.mcap"))
    assert missing.returncode == 2
    assert missing.stderr.strip().splitlines() == [
        f"octbot: error: {tmp_path / 'none.mcap'}: No such file or directory"]
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    wrong = _octbot("replay", str(text))
    assert wrong.returncode == 2 and wrong.stderr.strip().splitlines() == [
        f"octbot: error: {text} is not an MCAP file"]

    newer = tmp_path / "newer.mcap"
    with open(newer, "wb") as f:
        w = Writer(f)
        w.start(profile="octbot")
        w.add_metadata("octbot", {"schema_version": str(SCHEMA_VERSION + 1), "config": "{}"})
        w.finish()
    other = _octbot("replay", str(newer))
    assert other.returncode == 2 and len(other.stderr.strip().splitlines()) == 1
    assert "newer than this octbot's" in other.stderr

    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    short = _octbot("replay", str(cut), "--port", "0", "--duration", "0.5")
    assert short.returncode == 0, short.stderr
    assert "was cut short" in short.stderr and "in the console on" in short.stdout


def test_seeking_the_timeline_in_the_browser_moves_the_panels(rec: reader.Recording) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs the 'playwright' package")
    if shutil.which(bench.CHROMIUM) is None:
        pytest.skip(f"needs Debian's chromium at {bench.CHROMIUM}")
    console = ReplayConsole(rec, config.from_dict(rec.config), "127.0.0.1", bench.free_port(),
                            start_s=1.0, autoplay=False)
    OUT.mkdir(parents=True, exist_ok=True)
    try:
        with (sync_api.sync_playwright() as pw,
              tempfile.TemporaryDirectory(prefix="octbot-replay-") as prof):
            context = pw.chromium.launch_persistent_context(
                prof, executable_path=bench.CHROMIUM, args=bench.CHROMIUM_ARGS, headless=True,
                viewport={"width": 1400, "height": 900})
            page = context.pages[0] if context.pages else context.new_page()
            page.goto(console.url)
            state = page.get_by_test_id("octbot-state")
            state.wait_for(timeout=20_000)
            page.get_by_test_id("octbot-replay").wait_for(timeout=20_000)
            page.get_by_test_id("octbot-replay-time").wait_for(timeout=20_000)

            def shown() -> tuple[str, str, str]:
                """The state badge, the timeline's readout, the live B-scan's src ("" for one
                not found in time: on a loaded 2-core machine the page's renderer, drawing the
                3D scene in software, stalled for over 5 s once while the banner was replaced)."""
                try:
                    return (
                        state.first.inner_text(timeout=5_000),
                        page.get_by_test_id("octbot-replay-time").inner_text(timeout=5_000),
                        page.locator('img[src^="blob:"]').first.get_attribute(
                            "src", timeout=5_000) or "",
                    )
                except sync_api.TimeoutError:
                    return "", "", ""

            def settle(state_text: str, what: str) -> tuple[str, str, str]:
                """What the page shows once its state badge reads `state_text`."""
                seen: list[tuple[str, str, str]] = []

                def done() -> bool:
                    seen[:] = [shown()]
                    return all(seen[0]) and seen[0][0] == state_text

                wait_for(done, 45.0, what)
                return seen[0]

            before = settle("TrackEye", "TrackEye at t = 1 s")
            assert before[1].startswith("t = 1.00 s of 3.00 s")
            # the commands are there, and disabled
            assert page.get_by_role("button", name="Align (arm)").is_disabled()
            page.screenshot(path=str(OUT / "replay-1s.png"))
            # seek: type the time into the slider's number box, as an operator may
            # (a Mantine slider is a div: its <label for=…> names it, but is no accessible label)
            uuid = page.locator("label", has_text="Replay t (s)").first.get_attribute("for")
            box = page.locator(f'[id="{uuid}"]').locator("xpath=..").locator(
                "input.mantine-NumberInput-input")
            box.fill("2.5")
            after = settle("TrackPupil", "TrackPupil after the seek")
            assert after[1].startswith("t = 2.50 s of 3.00 s")
            assert after[2] != before[2]  # another B-scan
            page.screenshot(path=str(OUT / "replay-2.5s.png"))
            box.fill("1")
            back = settle("TrackEye", "TrackEye after seeking back")
            assert back[1].startswith("t = 1.00 s of 3.00 s")
            context.close()
    finally:
        console.close()
