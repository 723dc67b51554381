"""The console without a browser: its command path (the gate, and the button callbacks called as
viser calls them), and its snapshot → render pipeline on the real clock with synthetic images."""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from octbot import config
from octbot.clock import PreciseClock
from octbot.daemon import Daemon
from octbot.state import BScanImage, VolumeImages
from octbot.ui import bench, snapshot
from octbot.ui.commands import Caller, CommandGate
from octbot.ui.console import Console

LOCAL = Caller("127.0.0.1", token=True)  # a browser on this machine, opened with the token


def own_error(daemon: Daemon, name: str, value: str | None = None) -> str | None:
    """What the daemon itself says to `name` (None: it accepts it): the text the console shows."""
    try:
        daemon.command(name, value)
    except ValueError as exc:
        return str(exc)
    return None


@pytest.fixture
def manual_cfg() -> config.Config:
    """Armed by the operator, and without the OCT engine (where the daemon has one), so the
    images under test are the ones the test publishes."""
    cfg = config.replace(config.load(), control={"auto_arm": False})
    if hasattr(cfg.daemon, "oct"):
        cfg = config.replace(cfg, daemon={"oct": False})
    return cfg


@dataclass
class FakeClient:
    """Stands in for viser's ClientHandle: records the notifications it is sent."""

    notes: list[tuple[str, str]] = field(default_factory=list)

    def add_notification(self, title: str, body: str, **_: Any) -> None:
        self.notes.append((title, body))


@dataclass
class FakeEvent:
    client: FakeClient | None
    client_id: int = 12345  # no such connection: its address is unknown


async def test_gate_runs_commands_on_the_daemons_loop(manual_cfg: config.Config) -> None:
    clock = PreciseClock()
    daemon = Daemon(manual_cfg, clock)
    seen: list[str] = []

    def command(name: str, value: str | None) -> None:
        seen.append(threading.current_thread().name)
        daemon.command(name, value)

    gate = CommandGate(command, read_only_remote=True)
    assert gate.execute("arm", None, LOCAL) == "the daemon is not running"
    gate.attach(asyncio.get_running_loop())
    assert await asyncio.to_thread(gate.execute, "arm", None, LOCAL) is None
    assert daemon.ops.armed
    assert seen == [threading.current_thread().name]  # run here, on the loop, not in the caller
    assert await asyncio.to_thread(gate.execute, "mode", "pupil", LOCAL) is None
    assert daemon.ops.mode == "pupil"
    # bad input: the daemon's own ValueError text, for the operator to read
    assert await gate.submit("mode", "fast", LOCAL) == (
        "mode must be one of eye, pupil, pupil+aiming, pupil+aiming+compensated, predictive, "
        "got 'fast'"
    )
    assert await gate.submit("acquire", None, Caller("::1", True)) == own_error(daemon, "acquire")
    # a client elsewhere is refused before anything reaches the daemon
    refused = await gate.submit("mode", "eye", Caller("192.168.1.20", True))
    assert refused is not None and refused.startswith("read-only")
    refused = await gate.submit("mode", "eye", Caller("127.0.0.1", False))
    assert refused is not None and refused.startswith("watch-only")
    assert daemon.ops.mode == "pupil" and len(seen) == 4
    # but STOP comes through from anyone
    assert await gate.submit("stop", None, Caller("192.168.1.20", False)) is None
    assert daemon.ops.estop and not daemon.ops.armed
    assert "latched" in str(await gate.submit("arm", None, LOCAL))
    clock.close()


async def test_without_read_only_a_remote_client_may_command(manual_cfg: config.Config) -> None:
    daemon = Daemon(manual_cfg, PreciseClock())
    gate = CommandGate(daemon.command, read_only_remote=False)
    gate.attach(asyncio.get_running_loop())
    assert await gate.submit("arm", None, Caller("192.168.1.20", token=True)) is None
    assert daemon.ops.armed


@pytest.mark.parametrize(
    "caller", [LOCAL, Caller("192.168.1.20", token=True), Caller("127.0.0.1", token=False)]
)
async def test_button_callbacks_reach_the_daemon_or_say_why_not(
    manual_cfg: config.Config, monkeypatch: pytest.MonkeyPatch, caller: Caller
) -> None:
    clock = PreciseClock()
    daemon = Daemon(manual_cfg, clock)
    sent: list[tuple[str, str | None]] = []
    real_command = daemon.command

    def command(name: str, value: str | None = None) -> None:
        sent.append((name, value))
        if name != "clear-fault":  # the daemon's clear-fault is someone else's work
            real_command(name, value)

    monkeypatch.setattr(daemon, "command", command)
    console = Console(daemon, "127.0.0.1", bench.free_port(), read_only_remote=True)
    try:
        console.gate.attach(asyncio.get_running_loop())
        console.panels.who = lambda client_id: caller  # the door's answer for this client
        client = FakeClient()
        panels = console.panels
        await panels._send("arm")(FakeEvent(client))
        await panels._send("acquire")(FakeEvent(client))
        await panels._send("clear-fault")(FakeEvent(client))
        refusal = console.gate.standing(caller)
        if refusal is not None:  # no token, or remote under read_only_remote
            assert not daemon.ops.armed and sent == []
            assert [t for t, _ in client.notes] == [
                "'arm' refused",
                "'acquire' refused",
                "'clear-fault' refused",
            ]
            assert all(b == refusal for _, b in client.notes)
        else:
            assert daemon.ops.armed
            assert sent == [("arm", None), ("acquire", None), ("clear-fault", None)]
            assert client.notes == [("'acquire' refused", own_error(daemon, "acquire"))]
            panels.mode.value = "eye"  # the console's own sync (client None): no command
            assert daemon.ops.mode == manual_cfg.control.mode
            await panels._on_mode(FakeEvent(client))  # the operator picked "eye"
            assert daemon.ops.mode == "eye"
            assert panels.motion is not None and panels.speed is not None
            panels.motion.value = "pursuit"
            panels.speed.value = 20.0
            await panels._on_motion(FakeEvent(client))
            assert daemon.rig.world is not None
            assert type(daemon.rig.world.head.profile).__name__ == "Pursuit"
            assert daemon.rig.world.head.profile.velocity_mm_s == 20.0  # type: ignore[attr-defined]
        # STOP and Withdraw from anyone
        await panels._send("arm")(FakeEvent(client))
        await panels._send("withdraw")(FakeEvent(client))
        assert not daemon.ops.armed
        await panels._send("stop")(FakeEvent(client))
        assert daemon.ops.estop
        assert not any(t in ("'stop' refused", "'withdraw' refused") for t, _ in client.notes)
        # a change no client made (event.client None) commands nothing
        n = len(client.notes)
        await panels._send("reset")(FakeEvent(None))
        assert daemon.ops.estop and len(client.notes) == n
        # the Record toggle sends `record on|off` through the same gate; a bad value is refused
        assert panels.record.value is False
        assert await panels._run(FakeEvent(client), "record", "maybe") is not None
    finally:
        console.close()
        clock.close()


async def test_console_renders_snapshots_of_a_running_daemon(manual_cfg: config.Config) -> None:
    clock = PreciseClock()
    daemon = Daemon(manual_cfg, clock)
    console = Console(daemon, "127.0.0.1", bench.free_port(), read_only_remote=True)
    await daemon.start()
    task = asyncio.create_task(console.run())
    try:
        await asyncio.sleep(0.5)
        assert console.frames > 5 and console.render_errors == 0
        assert "latest" not in console.panels._shown  # nothing published: the placeholder stays
        frames = bench.synthetic_bscans(2)
        t = clock.now()
        daemon.state.bscan.put(BScanImage(t, "cross-y", 3, frames[0], 12.0, 7.4, (-25, 45)), t)
        daemon.state.volume.put(
            VolumeImages(t, frames[1][:512], frames[1], 12.0, 12.0, 7.4, {"usable": 1.0}), t
        )
        await asyncio.sleep(0.3)
        assert console.panels._shown["cross-y"][0] == daemon.state.bscan.seq
        assert console.panels._shown["latest"][0] == daemon.state.bscan.seq
        assert "volume" in console.panels._shown
        assert "usable" in console.panels.volume_metrics.content
        daemon.state.bscan.put(BScanImage(t, "raster", 4, frames[1], 12.0, 7.4, (-25, 45)), t)
        await asyncio.sleep(0.3)
        assert console.panels._shown["latest"][0] == daemon.state.bscan.seq
        assert "cross-z" not in console.panels._shown  # a raster B-scan is not a cross one
        # the contrast control re-draws the image it changes
        console.panels.contrast.value = (0.0, 30.0)
        await asyncio.sleep(0.3)
        assert console.panels._shown["latest"][1] == (0.0, 30.0)
        # the scene follows the robot's feedback
        robot = daemon.state.robot.get()
        assert robot is not None
        assert console.scene.focal.pos is not None
        np.testing.assert_allclose(console.scene.focal.pos[0], robot.position_mm[0] + 93.0, atol=2)
        # plots hold the scanner's path
        assert console.panels.history.position.n > 5
        assert console.render_errors == 0
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        console.close()
        console.close()  # idempotent
        await daemon.stop()
        clock.close()
    assert not console._worker.is_alive()
    assert console.gate.execute("arm", None, LOCAL) == "the daemon is not running"


async def test_snapshot_copies_only_what_is_new(manual_cfg: config.Config) -> None:
    clock = PreciseClock()
    daemon = Daemon(manual_cfg, clock)
    await daemon.start()
    try:
        await asyncio.sleep(0.1)
        first = snapshot.take(daemon, 0, 0)
        assert first.control is not None and first.control_new[-1] is first.control
        daemon.report_fault("test fault")
        await asyncio.sleep(0.05)
        second = snapshot.take(daemon, first.control_seq, first.faults_seen)
        assert 0 < len(second.control_new) < len(first.control_new) + 50
        assert second.control_new[0].t_s > first.control.t_s
        assert second.faults_new == ["test fault"]
        assert second.truth is not None and second.truth.present
        assert {d.name for d in second.devices} >= {"robot", "eye_camera_left", "pupil_cameras"}
    finally:
        await daemon.stop()
        clock.close()
