"""PNG plots of the experiments: scanner position and error against time."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from octbot.experiments.harness import STATES


def _state_band(ax: Any, t: np.ndarray, state: np.ndarray) -> None:
    colours = {0: "#f4cccc", 1: "#fff2cc", 2: "#d9ead3", 3: "#cfe2f3"}
    if len(t) == 0:
        return
    start = 0
    for i in range(1, len(t) + 1):
        if i == len(t) or state[i] != state[start]:
            ax.axvspan(
                t[start], t[min(i, len(t) - 1)], color=colours[int(state[start])], alpha=0.5, lw=0
            )
            start = i


def step_plot(path: Path, data: dict[str, Any], result: dict[str, Any]) -> None:
    """The step (SPEC §4): positions, and the lateral error with the ±2 % band about zero that
    settling is measured against; the onset, the lags and the settling time marked."""
    w, t_on, axis = data["window"], data["t_on"], data["axis"]
    t_ms = (w["t_s"] - t_on) * 1e3
    i = axis - 1
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(t_ms, w["pupil_mm"][:, axis], "k--", lw=1, label="true pupil (stage move)")
    a1.plot(t_ms, w["robot_mm"][:, axis], lw=1, label="robot")
    a1.plot(t_ms, w["robot_mm"][:, axis] + w["galvo_mm"][:, i], lw=1.5, label="scan centre")
    for key, style in (("lag_ms", ":"), ("scan_lag_ms", "-.")):
        if result.get(key) is not None:
            a1.axvline(result[key], color="grey", ls=style, lw=1, label=key)
    a1.set_ylabel(f"{'xyz'[axis]} position (mm)")
    a1.legend(loc="lower right", fontsize=8)
    settle = result["settling_ms"]
    settled = "not settled" if settle is None else f"settling {settle} ms"
    a1.set_title(
        f"step response, mode {result['mode']}: lag {result['lag_ms']} ms, rise "
        f"{result['rise_ms']} ms ({result['bandwidth_hz']} Hz), {settled}",
        fontsize=10,
    )
    err = w["lateral_mm"]
    a2.plot(t_ms, err[:, i] * 1e3, lw=1, label=f"lateral error along {'xyz'[axis]}")
    a2.plot(t_ms, np.hypot(err[:, 0], err[:, 1]) * 1e3, lw=1, alpha=0.7,
            label="lateral error (distance)")
    band = 0.02 * abs(result["step_mm"]) * 1e3
    a2.axhspan(-band, band, color="g", alpha=0.15, label="±2 % of the step about zero")
    if settle is not None:
        a2.axvline(settle, color="g", ls="--", lw=1, label="settled")
    a2.set_ylabel("lateral error (µm)")
    a2.set_xlabel("time from step onset (ms)")
    lim_um = 1.2 * max(result["peak_error_um"] or 0.0, 2 * band)
    a2.set_ylim(-lim_um, lim_um)
    a2.legend(loc="upper right", fontsize=8)
    # the response, not the whole record: up to twice the settling time (a second at least)
    end_ms = result["observed_after_step_ms"]
    a2.set_xlim(-100.0, min(end_ms, max(1000.0, 2 * (settle or end_ms))))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def runs_plot(
    path: Path, runs: list[tuple[str, dict[str, np.ndarray], Any]], title: str, vol_s: float
) -> None:
    """Per run: scanner and true pupil (lateral y), and the lateral and axial errors; volume
    windows shaded; the background shows the controller's state."""
    fig, axes = plt.subplots(len(runs), 2, figsize=(12, 3.2 * len(runs)), squeeze=False)
    for row, (label, a, starts) in enumerate(runs):
        t = a["t_s"]
        ax1, ax2 = axes[row]
        _state_band(ax1, t, a["state"])
        ax1.plot(t, a["pupil_mm"][:, 1], "k--", lw=1, label="true pupil y")
        ax1.plot(t, a["robot_mm"][:, 1] + a["galvo_mm"][:, 0], lw=1, label="scan centre y")
        ax1.plot(t, a["robot_mm"][:, 1], lw=0.8, alpha=0.7, label="robot y")
        ax1.set_ylabel("y (mm)")
        ax1.set_title(f"{label}")
        ax1.legend(loc="best", fontsize=7)
        lat = np.hypot(a["lateral_mm"][:, 0], a["lateral_mm"][:, 1])
        ax2.semilogy(t, np.maximum(lat, 1e-4) * 1e3, lw=0.8, label="lateral |error|")
        ax2.semilogy(
            t, np.maximum(np.abs(a["axial_mm"]), 1e-4) * 1e3, lw=0.8, label="axial |error|"
        )
        ax2.axhline(43, color="g", ls=":", lw=1, label="43 µm (lateral resolution)")
        ax2.axhline(1000, color="r", ls=":", lw=1, label="1 mm (usable offset)")
        ts = starts if isinstance(starts, list) else ([starts] if starts is not None else [])
        for t0 in ts:
            # grey: not to be read as a state (BlinkHold's band is light blue)
            ax2.axvspan(t0, t0 + vol_s, facecolor="0.55", alpha=0.18, lw=0,
                        label="volume" if t0 == ts[0] else None)
        ax2.set_ylabel("error (µm)")
        ax2.legend(loc="best", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    handles = [
        plt.Rectangle((0, 0), 1, 1, color=c, alpha=0.5)
        for c in ("#f4cccc", "#fff2cc", "#d9ead3", "#cfe2f3")
    ]
    fig.legend(handles, STATES, loc="upper right", fontsize=8, title="state")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def startle_plot(path: Path, data: dict[str, Any], result: dict[str, Any]) -> None:
    """The startle: the true stand-off against the configured minimum, and the x positions."""
    w, t_on = data["window"], data["t_on"]
    t_ms = (w["t_s"] - t_on) * 1e3
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _state_band(a1, t_ms, w["state"])
    a1.plot(t_ms, w["standoff_mm"], lw=1.5, label="stand-off (true)")
    a1.axhline(result["configured_min_standoff_mm"], color="r", ls="--", lw=1,
               label="configured minimum")
    a1.set_ylabel("objective to cornea (mm)")
    a1.legend(loc="lower right")
    a1.set_title(
        f"startle, mode {result['mode']}: {result['lunge_mm']:g} mm lunge at "
        f"{result['lunge_peak_speed_mm_s']:g} mm/s peak; minimum {result['min_standoff_mm']} mm"
    )
    a2.plot(t_ms, w["apex_mm"][:, 0], "k--", lw=1, label="corneal apex x (true)")
    a2.plot(t_ms, w["robot_mm"][:, 0], lw=1, label="scanner x")
    a2.set_xlabel("time from lunge onset (ms)")
    a2.set_ylabel("x (mm)")
    a2.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def sweep_plot(path: Path, result: dict[str, Any]) -> None:
    """Bode-style: |S| in dB and its phase against log frequency, the −3 dB line, and the
    rejection bandwidth where |S| reaches it."""
    pts = result["points"]
    f = np.array([p["frequency_hz"] for p in pts])
    s = np.array([p["sensitivity"] for p in pts])
    ph = np.array([p["phase_deg"] for p in pts])
    level_db = 20 * np.log10(result["rejection_level"])
    bw = result["rejection_bandwidth_hz"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.semilogx(f, 20 * np.log10(np.maximum(s, 1e-6)), "o-", lw=1.5, label="|S| (error ÷ eye)")
    a1.axhline(level_db, color="r", ls="--", lw=1, label="−3 dB (|S| = 0.707)")
    a1.axhline(0.0, color="k", lw=0.6)
    if bw is not None:
        a1.axvline(bw, color="g", ls=":", lw=1.5, label=f"rejection bandwidth {bw:.3g} Hz")
        a2.axvline(bw, color="g", ls=":", lw=1.5)
    a1.set_ylabel("sensitivity |S| (dB)")
    found = {
        "interpolated": f"rejection bandwidth {bw} Hz",
        "not_reached": "|S| stays below −3 dB over the sweep",
        "below_range": "|S| is above −3 dB already at the lowest frequency",
    }[result["rejection_bandwidth_found"]]
    a1.set_title(
        f"sensitivity sweep, mode {result['mode']}, {result['amplitude_mm']:g} mm "
        f"{result['axis']}: {found}"
    )
    a1.legend(loc="lower right", fontsize=8)
    a1.grid(True, which="both", alpha=0.3)
    a2.semilogx(f, ph, "o-", lw=1.5)
    a2.set_ylabel("phase of S (deg)")
    a2.set_xlabel("frequency (Hz)")
    a2.set_ylim(-180, 180)
    a2.set_yticks([-180, -90, 0, 90, 180])
    a2.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
