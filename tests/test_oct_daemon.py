"""The OCT engine inside the daemon on the real clock: live B-scans reach SharedState, a volume
can be acquired through the command path, and the control loop keeps running meanwhile."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from octbot import config
from octbot.daemon import Daemon
from virtual_rig import run_daemon_real
from waiting import stall_tolerant, wait_for_async


def _run(cfg: config.Config, script):  # type: ignore[no-untyped-def]
    return run_daemon_real(stall_tolerant(cfg), script)


@pytest.mark.parametrize("process", [True, False], ids=["own-process", "threads"])
def test_live_bscans_reach_shared_state(cfg: config.Config, process: bool) -> None:
    cfg = config.replace(cfg, daemon={"oct_process": process})

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        # the engine is warm once connected; the first B-scans follow the first geometry
        await wait_for_async(lambda: d.state.bscan.seq > 0, 30.0, "a first B-scan")
        n0, t0 = d.state.bscan.seq, d.clock.now()
        await asyncio.sleep(2.0)
        rate = (d.state.bscan.seq - n0) / (d.clock.now() - t0)
        return rate, d.state.bscan.get(), d.loop.stats.cycles

    rate, img, cycles = _run(cfg, script)
    assert rate >= 10.0  # the target (≥ 20 Hz) is the benchmark's to report; this checks the path
    assert img is not None and img.image_u8.dtype == np.uint8
    assert img.image_u8.shape == (cfg.oct.depth_pixels, cfg.oct.ascans_per_bscan)
    assert img.kind == "cross"
    assert cycles > 400  # the control loop ran all along


@pytest.mark.parametrize("process", [True, False], ids=["own-process", "threads"])
def test_the_live_cross_gives_apex_measurements(cfg: config.Config, process: bool) -> None:
    # issue 14 item 2: each cross's horizontal arm, measured (oct/apex.py) and stamped with its
    # mid-time, once the stage's next poll is in
    cfg = config.replace(cfg, daemon={"oct_process": process})

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await wait_for_async(lambda: d.state.apex.seq >= 5, 30.0, "apex measurements")
        latest = d.state.apex.latest
        return latest, d.state.bscan.get()

    latest, img = _run(cfg, script)
    assert latest is not None and img is not None
    m = latest.sample
    assert latest.t_received_s >= m.t_s  # published after its B-scan's middle
    assert np.isfinite(m.stage_mm)  # the stage's read-back was there
    assert m.found == np.isfinite(m.distance_mm)


@pytest.mark.parametrize("process", [True, False], ids=["own-process", "threads"])
def test_acquire_a_volume_through_the_command_path(cfg: config.Config, process: bool) -> None:
    # a queue that holds the whole volume: the control loop's real-time threads rightly outrank the
    # OCT workers, so on a loaded 2-core machine the default 6-deep queue drops B-scans (counted
    # as `missing_bscans`), and a MIP with holes may hide the pupil; this tests the command path
    c = config.replace(cfg, oct={"bscans_per_volume": 32, "ascans_per_bscan": 128,
                                 "queue_bscans": 64},
                       daemon={"oct_process": process})

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        def aligned() -> bool:
            s = d.state.control.get()
            return s is not None and s.aligned

        await wait_for_async(aligned, 30.0, "alignment")
        d.command("acquire")
        await wait_for_async(lambda: d.state.volume.get() is not None, 10.0, "a volume")
        d.command("live", "off")
        with pytest.raises(ValueError, match="live must be"):
            d.command("live", "maybe")
        return d.state.volume.get()

    vol = _run(c, script)
    assert vol is not None
    assert vol.mip_u8.shape == (32, 128)
    assert vol.metrics["apex_found"] == 1.0 and vol.metrics["missing_bscans"] == 0.0
    assert abs(vol.metrics["pupil_y_mm"]) < 0.5 and abs(vol.metrics["pupil_z_mm"]) < 0.5


def test_oct_commands_need_the_engine(cfg: config.Config) -> None:
    off = config.replace(cfg, daemon={"oct": False})

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        with pytest.raises(ValueError, match="OCT engine is not running"):
            d.command("acquire")

    _run(off, script)


def test_a_dead_oct_process_is_a_reported_fault(cfg: config.Config) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await wait_for_async(lambda: d.state.control.get() is not None, 30.0, "tracking")
        d.rig.oct._proc.kill()  # type: ignore[union-attr]
        await wait_for_async(lambda: any("oct" in f for f in d.state.faults), 10.0, "the fault")
        await wait_for_async(
            lambda: d.state.control.get().state == "Recovery", 5.0, "the withdrawal"  # type: ignore[union-attr]
        )
        return d.state.faults, d.state.control.get()

    faults, status = _run(cfg, script)
    assert any("oct failed" in f for f in faults)
    assert status.state == "Recovery"  # a device failure withdraws the rig
