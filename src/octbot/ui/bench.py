"""`octbot bench console`: the 4 ms loop's figures with the console at full rate and headless
browsers connected (the daemon, the console and the browsers all on this machine).

Where the daemon runs no OCT engine, a stand-in publishes a synthetic 512-line B-scan into
SharedState at `BSCAN_HZ` (and one volume), which the console re-maps, resamples and encodes as it
does the real ones. The loop's figures are taken only while every browser is connected, after
start-up."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import os
import resource
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from octbot import config as config_mod
from octbot.bench.loop import loop_figures, machine_stalls
from octbot.clock import PreciseClock
from octbot.config import Config
from octbot.daemon import Daemon
from octbot.state import BScanImage, VolumeImages
from octbot.ui.console import Console

BSCAN_HZ = 30.0
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def synthetic_bscans(n: int = 4, seed: int = 0) -> list[np.ndarray]:
    """Speckle over a bright curved 'cornea' band: depth × lateral like the OCT engine's."""
    rng = np.random.default_rng(seed)
    depth, lateral = 1376, 512
    z = np.arange(depth)[:, None]
    x = np.linspace(-1, 1, lateral)[None, :]
    frames = []
    for k in range(n):
        surface = 180 + 260 * x**2 + 4 * k
        band = np.exp(-(((z - surface) / 40.0) ** 2)) + 0.5 * np.exp(
            -(((z - surface - 110) / 25.0) ** 2)
        )
        img = (
            40
            + 170 * band * rng.rayleigh(0.6, (depth, lateral))
            + rng.normal(0, 8, (depth, lateral))
        )
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames


async def publish_synthetic(daemon: Daemon, hz: float = BSCAN_HZ) -> None:
    """The OCT engine's stand-in: a raster B-scan every 1/hz s (the frames are made beforehand,
    so publishing costs the loop a `put`)."""
    frames = synthetic_bscans()
    clock = daemon.clock
    t = clock.now()
    mip = np.clip(synthetic_bscans(1, seed=9)[0][:512, :], 0, 255).astype(np.uint8)
    daemon.state.volume.put(
        VolumeImages(t, mip, frames[0], 12.0, 12.0, 7.4, {"lateral_rms_um": 21.0}), t
    )
    k = 0
    while True:
        now = clock.now()
        daemon.state.bscan.put(
            BScanImage(now, "raster", k % 512, frames[k % len(frames)], 12.0, 7.4, (-25.0, 45.0)),
            now,
        )
        k += 1
        await clock.sleep_until(t + k / hz)


def _cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of these processes (from /proc; 0 for one that has gone)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


def _children(pid: int) -> list[int]:
    """Every descendant of `pid` (chromium's renderer and GPU processes)."""
    out: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for k in kids:
            out.append(int(k))
            todo.append(int(k))
    return out


async def _run(
    cfg: Config, seconds: float, browsers: int, viewport: tuple[int, int], browser_nice: int
) -> dict[str, Any]:
    from playwright.async_api import async_playwright

    clock = PreciseClock()
    daemon = Daemon(cfg, clock)
    console = Console(daemon, "127.0.0.1", free_port(), read_only_remote=True)
    await daemon.start()
    tasks = [asyncio.create_task(console.run(), name="console")]
    # the OCT engine publishes B-scans where the daemon runs one; elsewhere the stand-in does
    engine = getattr(daemon.rig, "oct", None)
    if engine is None:
        tasks.append(asyncio.create_task(publish_synthetic(daemon), name="oct-stand-in"))
    try:
        async with async_playwright() as pw:
            with tempfile.TemporaryDirectory(prefix="octbot-bench-") as profile:
                context = await pw.chromium.launch_persistent_context(
                    profile,
                    executable_path=CHROMIUM,
                    args=CHROMIUM_ARGS,
                    headless=True,
                    viewport={"width": viewport[0], "height": viewport[1]},
                )
                try:
                    for _ in range(browsers):
                        page = await context.new_page()
                        await page.goto(console.url)
                    deadline = clock.now() + 30.0
                    while len(console.server.get_clients()) < browsers:
                        if clock.now() > deadline:
                            raise RuntimeError("the browsers did not connect within 30 s")
                        await asyncio.sleep(0.1)
                    await asyncio.sleep(2.0)  # the scene's first replay and layout
                    browser_pids = _children(os.getpid())
                    for pid in browser_pids if browser_nice else ():
                        # a browser on the rig's machine need not compete with the loop
                        with contextlib.suppress(OSError):
                            os.setpriority(os.PRIO_PROCESS, pid, browser_nice)
                    stats = daemon.loop.stats
                    c0, m0, n0 = stats.cycles, stats.missed, stats.jitter_s.n
                    f0, s0 = console.frames, daemon.state.bscan.seq
                    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
                    b0 = _cpu_s(browser_pids)
                    t0 = time.monotonic()
                    await asyncio.sleep(seconds)
                    wall = time.monotonic() - t0
                    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
                    b1 = _cpu_s(browser_pids)
                    c1, m1, n1 = stats.cycles, stats.missed, stats.jitter_s.n
                    clients = len(console.server.get_clients())
                    frames = console.frames - f0
                finally:
                    await context.close()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        console.close()
        await daemon.stop()
        clock.close()
    ring = stats.jitter_s
    size = len(ring.data)
    idx = np.arange(max(n0, n1 - size), n1) % size
    snap_us = np.array(console.snapshot_s) * 1e6
    self_cpu = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    return {
        "bench": "console",
        "seconds": round(wall, 2),
        "browsers": clients,
        "viewport": f"{viewport[0]}x{viewport[1]}",
        "browser_nice": browser_nice,
        "cycles": c1 - c0,
        "missed": m1 - m0,
        **loop_figures(ring.data[idx], stats.step_s.data[idx], cfg),
        "console_fps": round(frames / wall, 1),
        "bscan_source": "synthetic" if engine is None else "oct engine",
        "bscans_published_hz": round((daemon.state.bscan.seq - s0) / wall, 1),
        "snapshot_us_p50": round(float(np.percentile(snap_us, 50)), 1),
        "snapshot_us_p99": round(float(np.percentile(snap_us, 99)), 1),
        "daemon_cpu_fraction": round(self_cpu / wall, 3),
        "browsers_cpu_fraction": round((b1 - b0) / wall, 3),
        "cpu_cores": os.cpu_count(),
        "final_state": daemon.state.control.get().state if daemon.state.control.get() else None,
    }


def run(
    seconds: float = 20.0,
    cfg: Config | None = None,
    browsers: int = 2,
    viewport: tuple[int, int] = (1280, 800),
    browser_nice: int = 0,
) -> dict[str, Any]:
    """The loop benchmark (as `octbot bench loop`) with the console and `browsers` headless
    chromium pages connected; the machine's own stalls are measured beside it. `browser_nice`
    > 0 lowers the browsers' CPU priority (software WebGL in a VM costs them most of a core)."""
    if seconds <= 0:
        raise ValueError("--seconds must be positive")
    cfg = cfg or config_mod.load()
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)  # as `octbot bench loop`
    gc.freeze()
    try:
        probe = machine_stalls()
        result = asyncio.run(_run(cfg, seconds, browsers, viewport, browser_nice))
        result.update(probe)
        return result
    finally:
        sys.setswitchinterval(old)
        gc.unfreeze()
