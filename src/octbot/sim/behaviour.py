"""Patient behaviour in the simulator (issue 14, item 3; paper §VI): blinks, an eye kept closed,
head turns about the neck and the face leaving the cameras' view, as functions of time. Values and
sources: [sim.behaviour] of sim.toml.

What each sensor makes of it (sim/devices.py): while the lid covers the pupil, the pupil cameras
find no pupil, and the OCT beam hits the lid (the scoring's truth, `covered`); the eye cameras
still see the face and both apices, the apex moving a little under the lid (`cornea_shift_mm`). A
head turn rotates every point of the head about the neck's vertical axis (the trackers see the
apices turn); beyond `eye_hidden_beyond_deg` the eye turning away is hidden. While the face is
away, no camera sees anything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from octbot.config import BehaviourSimConfig
from octbot.state import Vec

# the behaviour's own random stream, apart from the world's twelve (so that drawing blinks leaves
# every other stream as it was): SeedSequence(entropy=[sim.seed, this])
BLINK_STREAM = 14


@dataclass(frozen=True)
class HeadTurn:
    """Yaw out to `angle_rad` at `speed_rad_s`, held `hold_s`, back at the same speed."""

    t_s: float
    angle_rad: float
    speed_rad_s: float
    hold_s: float

    @property
    def ramp_s(self) -> float:
        return abs(self.angle_rad) / self.speed_rad_s

    @property
    def end_s(self) -> float:
        return self.t_s + 2 * self.ramp_s + self.hold_s

    def yaw_rad(self, t_s: float) -> float:
        tau = t_s - self.t_s
        if tau <= 0 or t_s >= self.end_s:
            return 0.0
        ramp = self.ramp_s
        frac = min(tau / ramp, 1.0, (self.end_s - t_s) / ramp) if ramp > 0 else 1.0
        # a smooth (cosine) ramp: no step in the angular speed at either end
        return self.angle_rad * 0.5 * (1.0 - math.cos(math.pi * frac))


@dataclass
class Behaviour:
    """The events of one run (absolute times, s). Empty: a patient who does nothing."""

    blinks: list[tuple[float, float]] = field(default_factory=list)  # (start, duration)
    closures: list[tuple[float, float]] = field(default_factory=list)  # (start, duration)
    turns: list[HeadTurn] = field(default_factory=list)
    absences: list[tuple[float, float]] = field(default_factory=list)  # (start, duration)
    closing_fraction: float = 0.3
    covers_at: float = 0.5
    cornea_shift_mm: Vec = field(default_factory=lambda: np.zeros(3))
    pivot_mm: Vec = field(default_factory=lambda: np.zeros(3))
    hidden_beyond_rad: float = math.radians(20.0)

    @classmethod
    def from_config(cls, b: BehaviourSimConfig, seed: int, run_s: float = 3600.0,
                    t0_s: float = 0.0) -> Behaviour:
        """The listed events from `t0_s` on, plus blinks drawn at the configured rate over
        `run_s` (a Poisson process from the seed's own stream)."""
        d = b.blink_duration_ms * 1e-3
        starts = [t0_s + t for t in b.blink_times_s]
        if b.blink_rate_per_min > 0:
            rng = np.random.default_rng(np.random.SeedSequence([seed, BLINK_STREAM]))
            t = t0_s
            while True:
                t += float(rng.exponential(60.0 / b.blink_rate_per_min))
                if t >= t0_s + run_s:
                    break
                starts.append(t)
        turns = [HeadTurn(t0_s + t, math.radians(b.head_turn_deg),
                          math.radians(b.head_turn_speed_deg_s), b.head_turn_hold_s)
                 for t in b.head_turn_times_s]
        return cls(
            blinks=sorted((t, d) for t in starts),
            closures=[(t0_s + t, b.closure_s) for t in b.closure_times_s],
            turns=turns,
            absences=[(t0_s + t, b.away_s) for t in b.leave_times_s],
            closing_fraction=b.blink_closing_fraction,
            covers_at=b.lid_covers_pupil_at,
            cornea_shift_mm=np.array(b.cornea_shift_mm, dtype=float),
            pivot_mm=np.array(b.neck_pivot_mm, dtype=float),
            hidden_beyond_rad=math.radians(b.eye_hidden_beyond_deg),
        )

    # ------------------------------------------------------------------------------- the lid
    def _lid(self, t_s: float, start: float, dur: float) -> float:
        tau = t_s - start
        if tau <= 0 or tau >= dur:
            return 0.0
        down = self.closing_fraction * dur
        if tau < down:
            return tau / down
        return 1.0 - (tau - down) / (dur - down)

    def lid_closure(self, t_s: float) -> float:
        """0 open .. 1 shut. A long closure shuts and opens as a blink does, held shut between."""
        c = max((self._lid(t_s, s, d) for s, d in self.blinks), default=0.0)
        for s, d in self.closures:
            if s < t_s < s + d:
                return 1.0
        return c

    def covered(self, t_s: float) -> bool:
        """The pupil hidden by the lid: no pupil for the pupil cameras; the beam on the lid."""
        return self.lid_closure(t_s) >= self.covers_at

    def present(self, t_s: float) -> bool:
        return not any(s <= t_s < s + d for s, d in self.absences)

    def yaw_rad(self, t_s: float) -> float:
        return sum(turn.yaw_rad(t_s) for turn in self.turns)

    def spoiled(self, t_s: float) -> bool:
        """Truth for the OCT: a B-scan at `t_s` images no cornea (lid, turned head, no face)."""
        return (self.covered(t_s) or not self.present(t_s)
                or abs(self.yaw_rad(t_s)) > self.hidden_beyond_rad)

    # --------------------------------------------------------------------------- the head
    def move(self, point_mm: Vec, offset_mm: Vec, t_s: float) -> Vec:
        """A head point (at `point_mm` before the behaviour; `offset_mm` from the head's reference
        point) as the behaviour moves it: turned about the neck, and an apex under the lid."""
        if not self.turns:
            return point_mm
        yaw = self.yaw_rad(t_s)
        if yaw == 0.0:
            return point_mm
        arm = np.asarray(offset_mm, dtype=float) - self.pivot_mm
        c, s = math.cos(yaw), math.sin(yaw)
        turned = np.array([c * arm[0] - s * arm[1], s * arm[0] + c * arm[1], arm[2]])
        return point_mm + turned - arm

    def cornea_shift(self, t_s: float) -> Vec | float:
        if not (self.blinks or self.closures):
            return 0.0  # the common case, on every sample of the head: no array made
        return self.cornea_shift_mm * self.lid_closure(t_s)

    def hidden(self, offset_mm: Vec, t_s: float) -> bool:
        """Whether the eye at `offset_mm` (from the head's reference point) is the one turned away
        and hidden: beyond the angle, the eye that the yaw takes farther from the cameras (+x)."""
        yaw = self.yaw_rad(t_s)
        if abs(yaw) <= self.hidden_beyond_rad:
            return False
        arm = np.asarray(offset_mm, dtype=float) - self.pivot_mm
        dx = math.cos(yaw) * arm[0] - math.sin(yaw) * arm[1] - arm[0]
        # the other eye's arm mirrors in y: this one is the farther when its x grows more
        other = -math.sin(yaw) * (-arm[1]) + math.cos(yaw) * arm[0] - arm[0]
        return dx > other
