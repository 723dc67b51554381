"""The report's combined plots, as PNG bytes: every mode's step response on one Fig. 8-style plot
and every mode's |S(f)| on one Bode plot, from the runs' own files (step_trace.npz,
metrics.json)."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def step_overlay(traces: dict[str, Path], title: str) -> bytes | None:
    """Fig. 8 as the paper draws it, one line per mode: the scan centre along the step's axis, and
    the lateral error's size, against the time from the step's onset. `traces`: mode →
    step_trace.npz."""
    loaded = {}
    for mode, p in traces.items():
        try:
            with np.load(p) as z:
                loaded[mode] = {k: z[k] for k in z.files}
        except (OSError, ValueError):
            continue
    if not loaded:
        return None
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    first = next(iter(loaded.values()))
    a1.plot(first["t_ms"], first["pupil_mm"] - first["pupil_mm"][0], "k--", lw=1,
            label="true pupil (stage)")
    for mode, d in loaded.items():
        base = d["scan_mm"][d["t_ms"] < 0].mean() if np.any(d["t_ms"] < 0) else d["scan_mm"][0]
        (line,) = a1.plot(d["t_ms"], d["scan_mm"] - base, lw=1.3, label=f"scan centre, {mode}")
        a2.plot(d["t_ms"], d["lateral_error_mm"] * 1e3, lw=1, color=line.get_color(), label=mode)
    a1.set_ylabel("displacement from before the step (mm)")
    a1.legend(loc="lower right", fontsize=8)
    a1.set_title(title, fontsize=10)
    a2.set_yscale("log")
    a2.set_ylabel("lateral error (µm)")
    a2.set_xlabel("time from step onset (ms)")
    a2.legend(loc="upper right", fontsize=8)
    a2.set_xlim(-100.0, min(1500.0, float(max(d["t_ms"][-1] for d in loaded.values()))))
    a1.grid(alpha=0.3)
    a2.grid(alpha=0.3, which="both")
    return _png(fig)


def bode_overlay(sweeps: dict[str, dict[str, Any]], title: str) -> bytes | None:
    """|S| in dB against log frequency, one line per mode (`sweeps`: mode → the sweep's
    metrics), the −3 dB line, and each mode's rejection bandwidth marked."""
    if not sweeps:
        return None
    fig, ax = plt.subplots(figsize=(9, 4.8))
    level = None
    for mode, m in sweeps.items():
        f = [p["frequency_hz"] for p in m["points"]]
        s = [20 * math.log10(max(p["sensitivity"], 1e-6)) for p in m["points"]]
        (line,) = ax.semilogx(f, s, "o-", lw=1.4, ms=4, label=mode)
        bw = m.get("rejection_bandwidth_hz")
        if bw is not None:
            ax.axvline(bw, color=line.get_color(), ls=":", lw=1)
        level = m.get("rejection_level", level)
    if level is not None:
        ax.axhline(20 * math.log10(level), color="r", ls="--", lw=1, label="−3 dB (|S| = 0.707)")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("sensitivity |S| (dB)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _png(fig)
