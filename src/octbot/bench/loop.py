"""`octbot bench loop`: the real-time 4 ms loop with the full simulated rig, on the real clock.

Measures how late the loop wakes against its absolute deadlines (jitter), how many cycles it missed,
and how long the controller's step (snapshot → controller → supervisor) takes."""

from __future__ import annotations

import asyncio
import gc
import sys
import time
from typing import Any

import numpy as np

from octbot.clock import PreciseClock
from octbot.config import Config
from octbot.daemon import Daemon


def machine_stalls(seconds: float = 2.0, threshold_s: float = 0.0005) -> dict[str, float]:
    """How often this machine itself stops running a busy thread (a virtual machine's vCPU being
    descheduled by its host): a pure spin on the monotonic clock, gaps above `threshold_s` counted.
    Reported beside the loop's figures, since no code can do better than the machine lets it."""
    end = time.monotonic() + seconds
    last = time.monotonic()
    gaps: list[float] = []
    while True:
        t = time.monotonic()
        if t - last > threshold_s:
            gaps.append(t - last)
        last = t
        if t > end:
            break
    return {
        "machine_stalls_per_s": round(len(gaps) / seconds, 2),
        "machine_stall_max_ms": round(max(gaps, default=0.0) * 1e3, 3),
        "machine_stalled_fraction": round(sum(gaps) / seconds, 4),
    }


async def _run(cfg: Config, seconds: float) -> dict[str, Any]:
    clock = PreciseClock()
    daemon = Daemon(cfg, clock)
    try:
        await daemon.run(seconds)
    finally:
        clock.close()
    stats = daemon.loop.stats
    # the first 0.1 s is start-up
    out = {"bench": "loop", "seconds": seconds, "cycles": stats.cycles, "missed": stats.missed}
    out.update(loop_figures(stats.jitter_s.values()[25:], stats.step_s.values()[25:], cfg))
    status = daemon.state.control.get()
    out["final_state"] = status.state if status else None
    out["bscans_published"] = daemon.state.bscan.seq
    return out


def loop_figures(jitter_s: np.ndarray, step_s: np.ndarray, cfg: Config) -> dict[str, float]:
    """The loop benchmark's figures from wake-up lateness and step durations (seconds)."""
    jitter_ms, step_us = jitter_s * 1e3, step_s * 1e6
    return {
        "period_ms": cfg.control.period_s * 1e3,
        "jitter_p50_ms": round(float(np.percentile(jitter_ms, 50)), 4),
        "jitter_p99_ms": round(float(np.percentile(jitter_ms, 99)), 4),
        "jitter_max_ms": round(float(jitter_ms.max()), 4),
        "step_us_p50": round(float(np.percentile(step_us, 50)), 1),
        "step_us_p99": round(float(np.percentile(step_us, 99)), 1),
    }


def run(cfg: Config, seconds: float = 20.0) -> dict[str, Any]:
    if seconds <= 0:
        raise ValueError("--seconds must be positive")
    # Switch threads faster than the default 5 ms so the timer thread gets the GIL promptly.
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    gc.freeze()  # start-up objects need no more collection: shorter GC pauses on the loop
    try:
        probe = machine_stalls()
        result = asyncio.run(_run(cfg, seconds))
        result.update(probe)
        return result
    finally:
        sys.setswitchinterval(old)
        gc.unfreeze()
