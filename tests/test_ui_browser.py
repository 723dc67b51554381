"""The console in a real headless browser (Debian's chromium, driven by Playwright): the page loads
with its B-scan panel and 3D scene, Align arms the simulated rig into TrackPupil, Stop withdraws,
commands that do not exist yet show their error, and several browsers may come and go. The door:
a page from another origin cannot open the console's websocket, and a browser without the
session's token watches, and may STOP and Withdraw, but not arm.

The daemon runs on the real clock in a thread of its own (as `octbot serve` runs it), with
auto-arm off so the click is what arms it. Screenshots are kept under test-output/ui/."""

from __future__ import annotations

import asyncio
import http.server
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import viser

from octbot import config
from octbot.clock import PreciseClock
from octbot.daemon import Daemon
from octbot.state import BScanImage, VolumeImages
from octbot.ui import bench
from octbot.ui.commands import is_loopback
from octbot.ui.console import Console
from waiting import stall_tolerant, wait_for

sync_api = pytest.importorskip("playwright.sync_api", reason="needs the 'playwright' package")
if shutil.which(bench.CHROMIUM) is None:
    pytest.skip(f"needs Debian's chromium at {bench.CHROMIUM}", allow_module_level=True)

# viser draws its logo as an <img> too; the console's images are blobs, the live B-scan first
LIVE_BSCAN = 'img[src^="blob:"]'
OUT = Path(__file__).resolve().parents[1] / "test-output" / "ui"


class LiveRig:
    """Daemon + console on the real clock, in a thread with its own asyncio loop."""

    def __init__(self, cfg: config.Config) -> None:
        self.cfg = cfg
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="live-rig", daemon=True)
        self._thread.start()
        if not self._ready.wait(20.0):
            raise RuntimeError("the daemon did not start")
        if self._error is not None:
            raise self._error

    def _main(self) -> None:
        try:
            asyncio.run(self._amain())
        except BaseException as exc:  # surfaced to the test thread
            self._error = exc
            self._ready.set()

    async def _amain(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        clock = PreciseClock()
        self.daemon = Daemon(self.cfg, clock)
        self.console = Console(self.daemon, "127.0.0.1", bench.free_port(), read_only_remote=True)
        await self.daemon.start()
        task = asyncio.create_task(self.console.run())
        self._ready.set()
        try:
            await self._stop.wait()
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            self.console.close()
            await self.daemon.stop()
            clock.close()

    def call(self, fn: Callable[[], Any]) -> Any:
        """Run `fn` on the daemon's loop (where SharedState is written) and return its result."""

        async def run() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(5.0)

    def state(self) -> str | None:
        s = self.daemon.state.control.get()
        return None if s is None else s.state

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)


@pytest.fixture(scope="module")
def rig() -> Iterator[LiveRig]:
    # the console, not a stall of the shared machine, is under test (waiting.stall_tolerant)
    cfg = config.replace(stall_tolerant(config.load()), control={"auto_arm": False})
    if hasattr(cfg.daemon, "oct"):  # the images under test are the ones the test publishes
        cfg = config.replace(cfg, daemon={"oct": False})
    live = LiveRig(cfg)
    yield live
    live.stop()


@pytest.fixture(scope="module")
def browser(rig: LiveRig) -> Iterator[Any]:
    OUT.mkdir(parents=True, exist_ok=True)
    with sync_api.sync_playwright() as pw, tempfile.TemporaryDirectory(prefix="octbot-ui-") as prof:
        context = pw.chromium.launch_persistent_context(
            prof,
            executable_path=bench.CHROMIUM,
            args=bench.CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1400, "height": 900},
        )
        yield context
        context.close()


@pytest.fixture(scope="module")
def page(rig: LiveRig, browser: Any) -> Any:
    page = browser.pages[0] if browser.pages else browser.new_page()
    page.goto(rig.console.url)
    wait_for(lambda: len(rig.console.server.get_clients()) >= 1, 30.0, "the browser to connect")
    page.get_by_test_id("octbot-state").wait_for(timeout=20_000)
    return page


def badge(page: Any, test_id: str) -> str:
    return str(page.get_by_test_id(test_id).first.inner_text(timeout=5_000))


def bscan_src(page: Any) -> str:
    """The src of the live B-scan's <img> (it changes with every new image)."""
    return str(page.locator(LIVE_BSCAN).first.get_attribute("src") or "")


def test_page_shows_bscan_panel_and_3d_scene(rig: LiveRig, page: Any) -> None:
    assert page.get_by_text("latest B-scan").first.is_visible()
    # the 3D scene is the largest canvas on the page (uPlot's plots are canvases too)
    sizes = page.eval_on_selector_all(
        "canvas",
        "cs => cs.map(c => { const r = c.getBoundingClientRect(); return r.width * r.height })",
    )
    assert max(sizes) > 300 * 300
    assert "latest" not in rig.console.panels._shown  # no B-scan yet: the placeholder shows
    page.screenshot(path=str(OUT / "console-no-bscan.png"))

    before = bscan_src(page)
    frames = bench.synthetic_bscans(2)

    def publish() -> None:
        t = rig.daemon.clock.now()
        rig.daemon.state.bscan.put(
            BScanImage(t, "raster", 17, frames[0], 12.0, 7.4, (-25.0, 45.0)), t
        )
        rig.daemon.state.volume.put(
            VolumeImages(t, frames[1][:512], frames[1], 12.0, 12.0, 7.4, {"lateral_rms_um": 21.0}),
            t,
        )

    rig.call(publish)
    wait_for(lambda: bscan_src(page) != before, 10.0, "the published B-scan in the page")
    size = page.locator(LIVE_BSCAN).first.evaluate("i => [i.naturalWidth, i.naturalHeight]")
    assert size == [480, 296]  # 12 × 7.4 mm at its true aspect
    page.screenshot(path=str(OUT / "console-bscan.png"))
    page.get_by_role("tab", name="Volume").click()
    page.get_by_text("lateral_rms_um").first.wait_for(timeout=5_000)
    page.screenshot(path=str(OUT / "console-volume.png"))
    page.get_by_role("tab", name="Live").click()


def test_align_tracks_the_pupil_and_stop_withdraws(rig: LiveRig, page: Any) -> None:
    assert rig.state() == "Recovery" and not rig.daemon.ops.armed  # auto-arm is off
    page.get_by_role("button", name="Align (arm)").click()
    wait_for(lambda: rig.state() == "TrackPupil", 20.0, "TrackPupil after Align")
    wait_for(lambda: badge(page, "octbot-state") == "TrackPupil", 5.0, "the badge to say so")
    assert badge(page, "octbot-armed") == "armed"
    time.sleep(1.0)  # the plots fill
    page.screenshot(path=str(OUT / "console-tracking.png"))
    page.get_by_role("tab", name="Health").click()
    page.get_by_test_id("octbot-health").wait_for(timeout=5_000)
    assert "robot" in page.get_by_test_id("octbot-health").inner_text()
    page.screenshot(path=str(OUT / "console-health.png"))
    page.get_by_role("tab", name="Tracking").click()

    page.get_by_role("button", name="STOP (emergency)").click()
    wait_for(lambda: rig.daemon.ops.estop, 5.0, "the emergency stop to latch")
    wait_for(lambda: rig.state() == "Recovery", 5.0, "Recovery after Stop")
    recovery = np.array(rig.cfg.control.recovery_mm)
    # the scanner heads back to the recovery pose (at ≤ 100 mm/s)
    wait_for(
        lambda: np.linalg.norm(rig.daemon.state.robot.get().position_mm - recovery) < 1.0,
        10.0,
        "the scanner at the recovery pose",
    )
    wait_for(lambda: "EMERGENCY STOP" in badge(page, "octbot-estop"), 5.0, "the e-stop badge")
    page.screenshot(path=str(OUT / "console-stopped.png"))

    # arming is refused while the stop is latched; Reset releases it
    page.get_by_role("button", name="Align (arm)").click()
    page.get_by_text("emergency stop is latched").first.wait_for(timeout=5_000)
    page.get_by_role("button", name="Reset emergency stop").click()
    wait_for(lambda: not rig.daemon.ops.estop, 5.0, "the latch to reset")
    assert not rig.daemon.ops.armed  # a reset does not re-arm


def test_commands_not_built_yet_show_their_error(rig: LiveRig, page: Any) -> None:
    def own_error(name: str, value: str | None = None) -> str | None:
        def attempt() -> str | None:
            try:
                rig.daemon.command(name, value)
            except ValueError as exc:
                return str(exc)
            return None

        return rig.call(attempt)  # type: ignore[no-any-return]

    acquire = own_error("acquire")  # without an OCT engine, the daemon refuses it
    assert acquire is not None
    page.get_by_role("button", name="Acquire volume").click()
    page.get_by_text(acquire).first.wait_for(timeout=5_000)
    # the Record toggle is there (record/: the session into record.dir)
    assert page.get_by_text("Record session", exact=False).count() >= 1
    assert page.get_by_role("button", name="Clear fault").is_visible()
    page.screenshot(path=str(OUT / "console-error.png"))


def test_mode_and_motion_controls_reach_the_daemon(rig: LiveRig, page: Any) -> None:
    page.get_by_role("combobox", name="Mode", exact=True).click()
    page.get_by_role("option", name="pupil", exact=True).click()
    wait_for(lambda: rig.daemon.ops.mode == "pupil", 5.0, "mode pupil")
    wait_for(lambda: badge(page, "octbot-mode") == "mode pupil", 5.0, "the mode badge")
    page.get_by_role("button", name="Patient leaves").click()
    wait_for(lambda: not rig.daemon.rig.world.head.present, 5.0, "the patient to leave")
    page.get_by_role("button", name="Patient returns").click()
    wait_for(lambda: rig.daemon.rig.world.head.present, 5.0, "the patient to return")


def test_several_browsers_and_a_closed_one_changes_nothing(
    rig: LiveRig, page: Any, browser: Any
) -> None:
    second = browser.new_page()
    second.goto(rig.console.url)
    wait_for(lambda: len(rig.console.server.get_clients()) >= 2, 30.0, "a second browser")
    second.get_by_test_id("octbot-state").wait_for(timeout=20_000)
    for client_id in rig.console.server.get_clients():
        # the door still tells who a client is (a viser upgrade would make it NOBODY)
        caller = rig.console.door.caller(client_id)
        assert is_loopback(caller.address) and caller.token
    assert badge(second, "octbot-state") == badge(page, "octbot-state")
    second.close()
    wait_for(lambda: len(rig.console.server.get_clients()) == 1, 10.0, "the closed one to go")
    cycles, frames = rig.daemon.loop.stats.cycles, rig.console.frames
    time.sleep(0.5)
    assert rig.daemon.loop.stats.cycles > cycles + 50  # the loop runs on
    assert rig.console.frames > frames  # and so does the console
    assert rig.console.render_errors == 0
    assert not rig.daemon.state.faults
    # the remaining browser still follows the daemon
    page.get_by_role("button", name="Align (arm)").click()
    wait_for(lambda: badge(page, "octbot-armed") == "armed", 5.0, "the first page to follow")
    page.get_by_role("button", name="Withdraw").click()
    wait_for(lambda: not rig.daemon.ops.armed, 5.0, "withdraw")


# ------------------------------------------------------------------------------------ the door
FOREIGN_PAGE = """<!doctype html><title>elsewhere</title><script>
window.result = null;
const ws = new WebSocket("ws://127.0.0.1:%(port)d/", ["%(protocol)s"]);
ws.onopen = () => { window.result = {opened: true}; };
ws.onclose = (e) => { window.result = window.result || {opened: false, code: e.code}; };
</script>"""


@pytest.fixture
def foreign_site(rig: LiveRig) -> Iterator[str]:
    """Another origin on this machine (127.0.0.1, another port): a page whose script opens a
    websocket to the console, as any page a browser on the rig's machine visits could."""
    body = FOREIGN_PAGE % {"port": rig.console.port, "protocol": f"viser-v{viser.__version__}"}

    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            data = body.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *_: Any) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    thread = threading.Thread(target=server.serve_forever, name="foreign-site", daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()
    server.server_close()
    thread.join(5.0)


def test_a_page_from_another_origin_cannot_open_the_console(
    rig: LiveRig, page: Any, browser: Any, foreign_site: str
) -> None:
    # `page` has the token's cookie; the foreign page is same-site (127.0.0.1), so the browser
    # sends that cookie with its handshake too: the origin check alone is what refuses it
    clients, refused = len(rig.console.server.get_clients()), rig.console.door.refused
    evil = browser.new_page()
    try:
        evil.goto(foreign_site)
        evil.wait_for_function("window.result !== null", timeout=10_000)
        result = evil.evaluate("window.result")
        assert result == {"opened": False, "code": 1006}  # the handshake failed (403)
        assert rig.console.door.refused == refused + 1
        assert rig.console.door.last_refused == foreign_site.rstrip("/")
        assert len(rig.console.server.get_clients()) == clients
    finally:
        evil.close()


def test_a_browser_without_the_token_watches_and_may_stop_and_withdraw(
    rig: LiveRig, page: Any, browser: Any
) -> None:
    # `localhost` is another host for cookies than 127.0.0.1: this page has no token
    assert not rig.daemon.ops.armed and not rig.daemon.ops.estop
    stranger = browser.new_page()
    try:
        stranger.goto(rig.console.watch_url.replace("127.0.0.1", "localhost"))
        stranger.get_by_test_id("octbot-state").wait_for(timeout=20_000)
        stranger.get_by_text("Watching only").first.wait_for(timeout=10_000)
        stranger.get_by_role("button", name="Align (arm)").click()
        stranger.get_by_text("'arm' refused").first.wait_for(timeout=5_000)
        assert not rig.daemon.ops.armed

        page.get_by_role("button", name="Align (arm)").click()  # the token's browser may
        wait_for(lambda: rig.daemon.ops.armed, 5.0, "Align from the browser with the token")
        stranger.get_by_role("button", name="Withdraw").click()
        wait_for(lambda: not rig.daemon.ops.armed, 5.0, "Withdraw from the one without")

        page.get_by_role("button", name="Align (arm)").click()
        wait_for(lambda: rig.daemon.ops.armed, 5.0, "Align again")
        stranger.get_by_role("button", name="STOP (emergency)").click()
        wait_for(lambda: rig.daemon.ops.estop, 5.0, "STOP from the one without")
        assert not rig.daemon.ops.armed
        stranger.get_by_role("button", name="Reset emergency stop").click()
        stranger.get_by_text("'reset' refused").first.wait_for(timeout=5_000)
        assert rig.daemon.ops.estop  # releasing the latch is control: refused
        assert stranger.get_by_text("'stop' refused").count() == 0
        assert stranger.get_by_text("'withdraw' refused").count() == 0
        stranger.screenshot(path=str(OUT / "console-watch-only.png"))
    finally:
        stranger.close()
    page.get_by_role("button", name="Reset emergency stop").click()
    wait_for(lambda: not rig.daemon.ops.estop, 5.0, "the latch reset from the token's browser")
