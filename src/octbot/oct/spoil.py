"""Spoiled B-scans and their re-scans (issue 14, item 3): the rule, written once.

A B-scan acquired while the control status is anything but TrackPupil (a blink hold, the pupil
lost) is spoiled, and so are the `margin` B-scans before each spoiled run (the status learns of a
lid one pupil frame late). Each spoiled B-scan is acquired again after the volume's last slot, in
order, and judged the same way: a re-scan spoiled too goes to the back of the queue, with the
`margin` re-scans made just before it. At most `limit` re-scans per volume; past it, or when the
controller withdraws (status Recovery, or a withdrawal reason) during the volume or its re-scans,
the volume is abandoned.

- `RescanQueue`: the queue of one volume (pure; no clock). The engine (`oct/engine.py`) and the
  experiments' scoring (`experiments/reacquire.py`) both run it.
- `SpoilTracker`: what the engine knows of the control status: the intervals of time the status
  was not TrackPupil, and those it was withdrawing, fed on state changes only (cheap: the 4 ms
  loop's thread calls it), queried from the engine's acquisition thread. Thread-safe, bounded.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Sequence

import numpy as np

from octbot.config import BehaviourConfig, OctConfig

TRACK_PUPIL = "TrackPupil"
RECOVERY = "Recovery"
# In paced acquisition a re-scan is judged this long after its slot ends: the control status is
# published every 4 ms (control loop) and, with the engine in its own process, crosses a pipe and
# the child's message poll (assumed: 5 cycles covers both on the bench; not measured on the rig)
STATUS_LAG_S = 0.02


def with_margin(bad: Sequence[bool] | np.ndarray, margin: int) -> np.ndarray:
    """Per slot of a contiguous run: spoiled if bad itself or within `margin` slots before a bad
    one (the same run only: a slot is not judged by what came after the run)."""
    b = np.asarray(bad, dtype=bool)
    out = b.copy()
    for k in np.flatnonzero(b):
        out[max(int(k) - margin, 0) : k] = True
    return out


def rescan_limit(bscans: int, max_fraction: float) -> int:
    """The most re-scans one volume may take (`reacquire_max_fraction` of its B-scans)."""
    return math.floor(max_fraction * bscans)


class RescanQueue:
    """The re-scans of one volume, from its first pass's bad slots.

    Use: `while q: if q.over_limit: abandon; k = q.pop(); re-scan k; q.done(k, bad)`."""

    def __init__(self, first_pass_bad: Sequence[bool] | np.ndarray, margin: int,
                 limit: int) -> None:
        self.margin = margin
        self.limit = limit
        self.queue: deque[int] = deque(int(k) for k in np.flatnonzero(
            with_margin(first_pass_bad, margin)))
        self.made = 0
        self.order: list[int] = []  # the re-scans made, in order
        self._recent: list[int] = []

    def __bool__(self) -> bool:
        return bool(self.queue)

    @property
    def over_limit(self) -> bool:
        """More to re-scan, and the volume's re-scans are spent."""
        return bool(self.queue) and self.made >= self.limit

    def pop(self) -> int:
        return self.queue.popleft()

    def done(self, k: int, bad: bool) -> None:
        """Re-scan `k` was made; `bad`: it was spoiled too (it, and the margin before it in this
        run of re-scans, go round again)."""
        if bad:
            back = self._recent[-self.margin:] if self.margin else []
            self.queue.extend([j for j in back if j not in self.queue] + [k])
        self._recent = [*self._recent, k][-max(self.margin, 1):]
        self.made += 1
        self.order.append(k)


class _Intervals:
    """Half-open intervals [start, end) of time; the last may be open (end = inf)."""

    def __init__(self, open_at_start: bool) -> None:
        self.items: deque[list[float]] = deque()
        if open_at_start:  # no status yet: not known to be good
            self.items.append([-math.inf, math.inf])

    @property
    def is_open(self) -> bool:
        return bool(self.items) and self.items[-1][1] == math.inf

    def set(self, t_s: float, on: bool) -> None:
        if on and not self.is_open:
            self.items.append([t_s, math.inf])
        elif not on and self.is_open:
            self.items[-1][1] = t_s

    def hits(self, t0_s: float, t1_s: float) -> bool:
        return any(a < t1_s and t0_s < b for a, b in self.items)

    def prune(self, before_s: float) -> None:
        while self.items and self.items[0][1] < before_s:
            self.items.popleft()


class SpoilTracker:
    """The control status, as the OCT engine needs it: when it was not TrackPupil, when the
    controller withdrew. `keep_s`: intervals ended longer ago than this are dropped (a volume with
    its re-scans is all the engine ever asks about)."""

    def __init__(self, margin_bscans: int, max_fraction: float, keep_s: float) -> None:
        self.margin_bscans = margin_bscans
        self.max_fraction = max_fraction
        self.keep_s = keep_s
        self._lock = threading.Lock()
        self._spoiled = _Intervals(open_at_start=True)
        self._withdrawn = _Intervals(open_at_start=False)
        self._last: tuple[str, bool] | None = None

    def update(self, t_s: float, state: str, withdrawing: bool) -> bool:
        """The status at `t_s` (call it on every status or on changes only: a repeat is a no-op).
        True if it changed what the tracker holds."""
        key = (state, withdrawing or state == RECOVERY)
        if key == self._last:  # the common case, every 4 ms: no lock (one tuple read)
            return False
        with self._lock:
            if key == self._last:
                return False
            self._last = key
            self._spoiled.set(t_s, state != TRACK_PUPIL)
            self._withdrawn.set(t_s, key[1])
            self._spoiled.prune(t_s - self.keep_s)
            self._withdrawn.prune(t_s - self.keep_s)
            return True

    def spoiled(self, t0_s: float, t1_s: float) -> bool:
        """Was the status anything but TrackPupil at some time in [t0_s, t1_s)?"""
        with self._lock:
            return self._spoiled.hits(t0_s, t1_s)

    def withdrew(self, t0_s: float, t1_s: float) -> bool:
        """Did the controller withdraw at some time in [t0_s, t1_s)?"""
        with self._lock:
            return self._withdrawn.hits(t0_s, t1_s)

    def intervals(self) -> int:
        """How many intervals it holds (its memory)."""
        with self._lock:
            return len(self._spoiled.items) + len(self._withdrawn.items)


def tracker_for(oct_cfg: OctConfig, behaviour: BehaviourConfig) -> SpoilTracker:
    """The tracker for the config's volumes: it keeps twice a volume with all its re-scans."""
    volume_s = oct_cfg.bscans_per_volume * oct_cfg.bscan_period_s
    keep_s = 2.0 * volume_s * (1.0 + behaviour.reacquire_max_fraction) + 1.0
    return SpoilTracker(behaviour.reacquire_margin_bscans, behaviour.reacquire_max_fraction,
                        keep_s)


__all__ = ["STATUS_LAG_S", "RescanQueue", "SpoilTracker", "rescan_limit", "tracker_for",
           "with_margin"]
