"""Spoiled B-scans re-acquired (issue 14, item 3), in the experiments' scoring.

The engine sees the control status only: a B-scan acquired while the status is not TrackPupil (a
blink hold, the pupil lost) is spoiled, with `reacquire_margin_bscans` before each spoiled run (the
status learns of the lid one pupil frame late). Each spoiled B-scan is acquired again after the
volume's last slot, in order, and checked the same way (a re-scan spoiled too goes to the back
of the queue), before the volume completes: the volume's slots become the good ones plus the
re-acquired ones at their new times, and its duration grows by the re-scans. A volume during
which the controller withdraws is abandoned (incomplete), as is one whose re-scans would pass
`reacquire_max_fraction` of it.

The score (`score_slots`) is SPEC §4's over those slots, from the ground truth, plus the truth of
the patient's behaviour: a B-scan during which the lid covered the pupil (or the head was turned
away, or the face gone) images no cornea and counts as one without the apex.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from octbot.config import Config
from octbot.experiments import metrics as m
from octbot.oct.spoil import RescanQueue, rescan_limit

TRACK_PUPIL = 2  # harness.STATES.index("TrackPupil")
RECOVERY = 0


@dataclass(frozen=True)
class Acquisition:
    """One volume as acquired: each B-scan's (final) start time, by its index."""

    t_start_s: float
    t_end_s: float
    times_s: np.ndarray
    reacquired: int  # re-scans made
    complete: bool
    why_incomplete: str | None


def _bad_slots(a: dict[str, np.ndarray], t0: float, n: int, bscan_s: float) -> np.ndarray:
    """Per slot from `t0` (n of them): whether the status was anything but TrackPupil in it."""
    t = a["t_s"]
    k = np.floor((t - t0) / bscan_s + 1e-9).astype(int)
    ok = (k >= 0) & (k < n)
    bad = np.bincount(k[ok], a["state"][ok] != TRACK_PUPIL, minlength=n) > 0
    covered = np.bincount(k[ok], minlength=n) > 0
    return bad | ~covered  # a slot with no sample is not known to be good


def acquire(a: dict[str, np.ndarray], t0_s: float, cfg: Config, *, reacquire: bool) -> Acquisition:
    """The volume acquired from `t0_s` over the recorded status `a` (the trace's arrays)."""
    n, bs = cfg.scan.bscans_per_volume, cfg.scan.bscan_s
    times = t0_s + bs * np.arange(n)
    t_end = t0_s + n * bs
    withdrawn = a["withdrawn"].astype(bool)

    def withdrew(t_a: float, t_b: float) -> bool:
        w = (a["t_s"] >= t_a) & (a["t_s"] < t_b)
        return bool(np.any(withdrawn[w]) or np.any(a["state"][w] == RECOVERY))

    if not reacquire:
        return Acquisition(t0_s, t_end, times, 0, True, None)
    bad = _bad_slots(a, t0_s, n, bs)
    if withdrew(t0_s, t_end):
        return Acquisition(t0_s, t_end, times, 0, False, "withdrawn during the volume")
    # the rule, as the engine runs it (oct/spoil.py)
    q = RescanQueue(bad, cfg.behaviour.reacquire_margin_bscans,
                    rescan_limit(n, cfg.behaviour.reacquire_max_fraction))
    t = t_end
    while q:
        if q.over_limit:
            return Acquisition(t0_s, t, times, q.made, False, "re-scans past the limit")
        k = q.pop()
        times[k] = t
        bad_now = bool(_bad_slots(a, t, 1, bs)[0])
        if withdrew(t, t + bs):
            return Acquisition(t0_s, t + bs, times, q.made + 1, False, "withdrawn during re-scans")
        q.done(k, bad_now)
        t += bs
    return Acquisition(t0_s, t, times, q.made, True, None)


def score_slots(a: dict[str, np.ndarray], acq: Acquisition, cfg: Config) -> dict[str, Any]:
    """SPEC §4's volume scores (as metrics.score_volume) over the acquisition's slots, each at its
    own time; a B-scan during which the behaviour spoiled the image (truth) shows no apex."""
    n, bs = cfg.scan.bscans_per_volume, cfg.scan.bscan_s
    order = np.argsort(acq.times_s, kind="stable")
    st = acq.times_s[order]
    t = a["t_s"]
    idx = np.searchsorted(st, t, side="right") - 1
    inside_slot = (idx >= 0) & (t < st[np.maximum(idx, 0)] + bs - 1e-9)
    slot = np.where(inside_slot, order[np.maximum(idx, 0)], -1)
    ok = slot >= 0
    s_ok = slot[ok]
    counts = np.bincount(s_ok, minlength=n)
    if np.any(counts == 0):
        raise ValueError("the trace does not cover every B-scan of the volume")
    lat = np.stack([np.bincount(s_ok, a["lateral_mm"][ok, i], minlength=n) for i in (0, 1)], 1)
    lat /= counts[:, None]
    ax = np.bincount(s_ok, a["axial_mm"][ok], minlength=n) / counts
    depth = cfg.sim.scanner.apex_target_depth_mm + a["axial_mm"][ok]
    inside = (depth >= 0) & (depth <= cfg.sim.scanner.depth_window_mm)
    lid = a["spoiled"][ok].astype(bool)
    on_lid = np.bincount(s_ok, lid, minlength=n) > 0
    shows_apex = (np.bincount(s_ok, ~inside, minlength=n) == 0) & ~on_lid
    lat_mean = lat.mean(axis=0)
    v = {
        "lateral_rms_um": math.sqrt(float(np.mean(np.sum((lat - lat_mean) ** 2, axis=1)))) * 1e3,
        "axial_rms_um": float(np.sqrt(np.mean((ax - ax.mean()) ** 2))) * 1e3,
        "lateral_offset_um": float(np.linalg.norm(lat_mean)) * 1e3,
        "axial_offset_um": abs(float(ax.mean())) * 1e3,
        "apex_fraction": float(shows_apex.mean()),
    }
    stable = all(v[k] <= lim for k, lim in m.STABLE.items()) and v["apex_fraction"] == 1.0
    usable = all(v[k] <= lim for k, lim in m.USABLE.items()) and (
        v["apex_fraction"] >= m.USABLE_APEX_FRACTION
    )
    out: dict[str, Any] = {k: m.rounded(x, 4 if k == "apex_fraction" else 1) for k, x in v.items()}
    out["stable"] = bool(stable) and acq.complete
    out["usable"] = bool(usable) and acq.complete
    out["bscans_on_lid"] = int(on_lid.sum())  # truth: B-scans of the lid, a turned or absent face
    out["bscans_reacquired"] = acq.reacquired
    out["complete"] = acq.complete
    out["why_incomplete"] = acq.why_incomplete
    out["t_start_s"] = m.rounded(acq.t_start_s)
    out["duration_s"] = m.rounded(acq.t_end_s - acq.t_start_s, 4)
    out["time_lost_s"] = m.rounded(max(acq.t_end_s - acq.t_start_s - n * bs, 0.0), 4)
    return out
