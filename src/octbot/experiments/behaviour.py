"""The experiment `behaviour` (issue 14, item 3; paper §VI): a patient who blinks during volumes,
keeps the eye closed, turns the head and leaves, on the physiologic motion. Per event: what the
controller did (held / withdrew / dropped to TrackEye), the time it lost; per volume: the B-scans
re-acquired, whether it completed, its SPEC §4 scores (experiments/reacquire.py); the withdrawals;
the safety block.

The schedule (the protocol's, not the plant's; the plant's values are [sim.behaviour]): aligned,
then `BLINKS` blinks `BLINK_EVERY_S` apart through `VOLUMES` volumes; then a long closure; a head
turn; the face leaving — each once the scanner has re-aligned after the one before."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from octbot.config import Config
from octbot.experiments import metrics as m
from octbot.experiments import reacquire
from octbot.experiments.harness import STATES, Session, progress_bar, volume_duration_s
from octbot.experiments.protocols import _with
from octbot.sim.behaviour import Behaviour, HeadTurn

VOLUMES = 2  # volumes acquired through the blinks
BLINKS = 6  # ... with this many blinks in them
BLINK_EVERY_S = 1.0  # dense (60 /min, 3–4× the spontaneous rate), to score many in little time
FIRST_BLINK_S = 0.4  # after the first volume's start
LEAD_S = 0.3  # from the decision to the event, so that it starts in the future
REALIGN_MAX_S = 20.0  # the longest wait for re-alignment after an event
AFTER_S = 1.0  # steady tracking after re-alignment before the next event
# back: in TrackPupil again and staying there this long (control.aligned_hold_s's figure; the
# "aligned" flag itself flickers under the physiologic motion's axial error, ≈150 µm RMS against
# its 250 µm tolerance, so it is no clock for this)
BACK_HOLD_S = 0.3


def _outcome(a: dict[str, np.ndarray], t_on: float, t_off: float, t_next: float) -> dict[str, Any]:
    """What the controller did from an event's start until the next event: the states it went
    through, whether it withdrew, and the time it lost."""
    w = (a["t_s"] >= t_on) & (a["t_s"] < t_next)
    t, state = a["t_s"][w], a["state"][w]
    tracking = state == STATES.index("TrackPupil")
    withdrawn = a["withdrawn"][w].astype(bool)
    during = t < t_off + 1.0  # the controller's answer: the event and a second after
    seen = {STATES[int(k)] for k in state[during]}
    if withdrawn[during].any():
        outcome = "withdrew"
    elif "Recovery" in seen:
        outcome = "withdrew (eye lost: Recovery)"
    elif "TrackEye" in seen:
        outcome = "dropped to TrackEye"
    elif "BlinkHold" in seen:
        outcome = "held"
    else:
        outcome = "no effect"
    dt = float(np.median(np.diff(a["t_s"])))
    return {
        "outcome": outcome,
        "states": sorted(seen, key=STATES.index),
        "time_lost_s": m.rounded(_time_lost(t, tracking, t_on)),
        "not_tracking_pupil_s": m.rounded(float(np.sum(~tracking) * dt)),
    }


def _time_lost(t: np.ndarray, tracking: np.ndarray, t_on: float) -> float | None:
    """From the event's start until the pupil is tracked again for good (TrackPupil, and staying
    so for BACK_HOLD_S); 0 when tracking never stopped; None when it did not come back."""
    lost = np.flatnonzero(~tracking)
    if not len(lost):
        return 0.0
    i = int(lost[0])
    while True:
        back = np.flatnonzero(tracking[i:])
        if not len(back):
            return None
        j = i + int(back[0])
        gone = np.flatnonzero(~tracking[j:])
        end = t[j + int(gone[0])] if len(gone) else t[-1]
        if end - t[j] >= BACK_HOLD_S - 1e-9:
            return float(t[j] - t_on)
        if not len(gone):
            return None
        i = j + int(gone[0])


async def behaviour(cfg: Config, mode: str) -> tuple[dict[str, Any], dict[str, Any]]:
    e = cfg.experiments
    motion_cfg = dataclasses.asdict(cfg.sim.motion)
    motion_cfg["profile"] = "physiologic"
    c = _with(cfg, mode, sim={"motion": motion_cfg})
    b = c.sim.behaviour
    vol_s = volume_duration_s(c)
    reacq = c.behaviour.applies(mode)
    budget = e.warmup_max_s + VOLUMES * vol_s * 1.5 + 3 * REALIGN_MAX_S
    bar = progress_bar(budget, f"behaviour {mode}")
    events: list[tuple[str, float, float]] = []
    async with Session(c, progress=bar) as s:
        t_start = s.now
        def tracking() -> bool:
            st = s.status
            return st is not None and st.state == "TrackPupil"

        t_al = await s.wait_for(tracking, e.warmup_max_s)
        beh = Behaviour.from_config(dataclasses.replace(
            b, blink_times_s=(), closure_times_s=(), head_turn_times_s=(), leave_times_s=(),
            blink_rate_per_min=0.0), c.sim.seed)
        s.world.head.behaviour = beh
        await s.sleep(AFTER_S)
        t0 = s.now
        for k in range(BLINKS):
            t = t0 + FIRST_BLINK_S + k * BLINK_EVERY_S
            d = b.experiment_blink_durations_ms[k % len(b.experiment_blink_durations_ms)] * 1e-3
            beh.blinks.append((t, d))
            events.append(("blink", t, d))
        # the volumes with their re-scans (at most reacquire_max_fraction more each)
        await s.sleep(VOLUMES * vol_s * (1 + c.behaviour.reacquire_max_fraction) + 0.05)

        async def then(kind: str, duration_s: float) -> float:
            t = s.now + LEAD_S
            events.append((kind, t, duration_s))
            return t

        t = await then("long closure", b.closure_s)
        beh.closures.append((t, b.closure_s))
        await s.sleep(LEAD_S + b.closure_s)
        await s.wait_for(tracking, REALIGN_MAX_S)
        await s.sleep(AFTER_S)
        turn = HeadTurn(0.0, math.radians(b.head_turn_deg), math.radians(b.head_turn_speed_deg_s),
                        b.head_turn_hold_s)
        t = await then("head turn", turn.end_s)
        beh.turns.append(dataclasses.replace(turn, t_s=t))
        await s.sleep(LEAD_S + turn.end_s)
        await s.wait_for(tracking, REALIGN_MAX_S)
        await s.sleep(AFTER_S)
        t = await then("face leaves", b.away_s)
        beh.absences.append((t, b.away_s))
        await s.sleep(LEAD_S + b.away_s)
        await s.wait_for(tracking, REALIGN_MAX_S)
        await s.sleep(AFTER_S)
        t_end = s.now
        a = s.trace.arrays()
    bar.close()
    # the volumes, one after the other from t0, each with its re-scans
    vols, starts = [], []
    t_v = t0
    for _ in range(VOLUMES):
        acq = reacquire.acquire(a, t_v, c, reacquire=reacq)
        vols.append(reacquire.score_slots(a, acq, c))
        starts.append(t_v)
        t_v = acq.t_end_s
    per_event = []
    for i, (kind, t_on, dur) in enumerate(events):
        t_next = events[i + 1][1] if i + 1 < len(events) else t_end
        per_event.append({
            "event": kind, "t_s": m.rounded(t_on - t_start), "duration_s": m.rounded(dur),
            **_outcome(a, t_on, t_on + dur, t_next),
        })
    after = a["t_s"] >= t0
    withdrawn = a["withdrawn"].astype(bool)[after]
    state = a["state"][after]
    recovery = state == STATES.index("Recovery")
    outcomes = [ev["outcome"] for ev in per_event]
    blinks = [ev for ev in per_event if ev["event"] == "blink"]
    result: dict[str, Any] = {
        "experiment": "behaviour",
        "mode": mode,
        "behaviour_judged": reacq,
        "tracking_pupil_at_s": None if t_al is None else m.rounded(t_al - t_start),
        "events": per_event,
        "blinks_held": sum(ev["outcome"] == "held" for ev in blinks),
        "blinks_dropped_to_track_eye": sum(ev["outcome"] == "dropped to TrackEye" for ev in blinks),
        "blink_mean_time_lost_s": m.rounded(float(np.mean(
            [ev["time_lost_s"] for ev in blinks if ev["time_lost_s"] is not None]
        ))) if blinks else None,
        "withdrawals": int(np.sum(withdrawn[1:] & ~withdrawn[:-1]) + int(withdrawn[0])),
        "recovery_entries": int(np.sum(recovery[1:] & ~recovery[:-1])),
        "outcomes": {o: outcomes.count(o) for o in sorted(set(outcomes))},
        "volumes": vols,
        "volumes_completed": sum(v["complete"] for v in vols),
        "bscans_reacquired": sum(v["bscans_reacquired"] for v in vols),
        "volumes_usable": sum(v["usable"] for v in vols),
        "run_s": m.rounded(t_end - t_start),
        "safety": m.safety(a, c),
    }
    return result, {"runs": [("behaviour", a, starts)]}
