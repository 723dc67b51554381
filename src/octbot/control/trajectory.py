"""Time-optimal trajectories with Ruckig, one cycle at a time (paper §III-C: a new trajectory from
the robot's current state to the setpoint every 4 ms, ≤ 100 mm/s per axis).

The generator's state is the last command that actually left (after the safety supervisor), so the
commanded trajectory is continuous in position, velocity and acceleration.

Ruckig's Python binding *raises* `RuckigError` where its C++ API returns an error code, and its
tolerances are absolute (≈1e-8), so its documentation advises units near 1 (upstream ruckig issue
27; near-target failures in issues 90, 141 and 160). In millimetres, states a few µm from the target
failed about 10 % of the time. So this module
- plans in metres and seconds (the rest of octbot stays in mm);
- snaps an axis that has settled onto its target (within 0.1 µm, far below the IRB 120's 10 µm
  repeatability) to rest exactly on it;
- never lets an exception out: a planner error falls back to braking (Ruckig's velocity interface,
  target velocity 0), and if braking fails too, holds the current position. Every fallback is
  counted (`planner_errors`, `brake_errors`) and the last message kept for the status.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

from octbot.state import Vec

log = logging.getLogger("octbot.trajectory")

MM = 1e-3  # metres per millimetre: Ruckig works in metres (see the module docstring)

# An axis within this of its target, and this slow, is at rest on it: below every sensor's
# resolution (pupil tracker 6.3 µm precision, Table I) and the robot's 10 µm repeatability.
SNAP_POSITION_MM = 1e-4
SNAP_VELOCITY_MM_S = 1e-3
SNAP_ACCEL_MM_S2 = 1e-1


class TrajectoryGenerator:
    def __init__(
        self,
        period_s: float,
        max_speed_mm_s: float,
        max_accel_mm_s2: float,
        max_jerk_mm_s3: float,
        retreat_accel_mm_s2: float | None = None,
    ) -> None:
        """`retreat_accel_mm_s2`: the acceleration allowed along −x (away from the patient; it
        also brakes an approach). None: the same as `max_accel_mm_s2`. Speed is ≤ `max_speed_mm_s`
        both ways: SPEC §1's limit is per axis, whatever the direction."""
        self.period_s = period_s
        retreat = max_accel_mm_s2 if retreat_accel_mm_s2 is None else retreat_accel_mm_s2
        self._ruckig = Ruckig(3, period_s)
        self._inp = InputParameter(3)
        self._out = OutputParameter(3)
        self._brake = Ruckig(3, period_s)
        self._brake_inp = InputParameter(3)
        self._brake_inp.control_interface = ControlInterface.Velocity
        self._brake_out = OutputParameter(3)
        for inp in (self._inp, self._brake_inp):
            inp.max_velocity = [max_speed_mm_s * MM] * 3
            inp.min_velocity = [-max_speed_mm_s * MM] * 3
            inp.max_acceleration = [max_accel_mm_s2 * MM] * 3
            inp.min_acceleration = [-retreat * MM, -max_accel_mm_s2 * MM, -max_accel_mm_s2 * MM]
            inp.max_jerk = [max_jerk_mm_s3 * MM] * 3
            inp.target_velocity = [0.0, 0.0, 0.0]
            inp.target_acceleration = [0.0, 0.0, 0.0]
        self.position_mm: Vec | None = None
        self.velocity_mm_s = np.zeros(3)
        self.acceleration_mm_s2 = np.zeros(3)
        self._next_velocity_mm_s = np.zeros(3)
        self._next_accel_mm_s2 = np.zeros(3)
        self.planner_errors = 0  # cycles the planner failed and braking took over
        self.consecutive_errors = 0  # of those, in a row up to the last cycle
        self.brake_errors = 0  # cycles braking failed too and the position was held
        self.last_error: str | None = None

    @property
    def started(self) -> bool:
        return self.position_mm is not None

    def reset(self, position_mm: Vec) -> None:
        """Start from rest at `position_mm` (the robot's measured position at start-up)."""
        self.position_mm = np.array(position_mm, dtype=float)
        self.velocity_mm_s = np.zeros(3)
        self.acceleration_mm_s2 = np.zeros(3)

    def hold(self) -> Vec:
        """Stop where the last command left the scanner (after a fault in the step around us)."""
        assert self.position_mm is not None, "reset() first"
        self.velocity_mm_s = np.zeros(3)
        self.acceleration_mm_s2 = np.zeros(3)
        self._next_velocity_mm_s = np.zeros(3)
        self._next_accel_mm_s2 = np.zeros(3)
        return self.position_mm.copy()

    def no_advance_x(self, proposed_mm: Vec) -> Vec:
        """`proposed_mm` with no step along +x (toward the patient) from the last command: a hold
        (control/behaviour.py) brakes an approach at once rather than over Ruckig's stopping
        distance, and the trajectory goes on from rest along x."""
        assert self.position_mm is not None, "reset() first"
        if proposed_mm[0] <= self.position_mm[0]:
            return proposed_mm
        out = proposed_mm.copy()
        out[0] = self.position_mm[0]
        self._next_velocity_mm_s[0] = 0.0
        self._next_accel_mm_s2[0] = 0.0
        return out

    def _snap(self, target_mm: list[float]) -> None:
        p, v, a = self.position_mm, self.velocity_mm_s, self.acceleration_mm_s2
        assert p is not None
        for i in range(3):
            if (
                abs(p[i] - target_mm[i]) <= SNAP_POSITION_MM
                and abs(v[i]) <= SNAP_VELOCITY_MM_S
                and abs(a[i]) <= SNAP_ACCEL_MM_S2
            ):
                p[i], v[i], a[i] = target_mm[i], 0.0, 0.0

    def _note(self, what: str, exc: BaseException | Result) -> None:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        self.last_error = f"{what}: {text}"
        n = self.planner_errors + self.brake_errors
        if n & (n - 1) == 0:  # log the 1st, 2nd, 4th, 8th, ... failure: counted always
            log.warning("trajectory %s (failure %d)", self.last_error, n)

    def next(self, target_mm: Vec) -> Vec:
        """The position for the coming cycle on the time-optimal path to `target_mm`. Never
        raises: see the module docstring for the fallbacks."""
        assert self.position_mm is not None, "reset() first"
        target = [float(v) for v in target_mm]
        if not all(map(math.isfinite, target)):
            target = self.position_mm.tolist()  # the supervisor never plans to a NaN; brake here
        self._snap(target)
        inp = self._inp
        inp.current_position = (self.position_mm * MM).tolist()
        inp.current_velocity = (self.velocity_mm_s * MM).tolist()
        inp.current_acceleration = (self.acceleration_mm_s2 * MM).tolist()
        inp.target_position = [v * MM for v in target]
        try:
            result = self._ruckig.update(inp, self._out)
            if result not in (Result.Working, Result.Finished):
                raise RuntimeError(f"Ruckig returned {result}")
            pos = self._take(self._out)
            self.consecutive_errors = 0
            return pos
        except Exception as exc:  # RuckigError, or anything its binding raises
            self.planner_errors += 1
            self.consecutive_errors += 1
            self._note("planner failed, braking", exc)
        brake = self._brake_inp
        brake.current_position = inp.current_position
        brake.current_velocity = inp.current_velocity
        brake.current_acceleration = inp.current_acceleration
        try:
            result = self._brake.update(brake, self._brake_out)
            if result not in (Result.Working, Result.Finished):
                raise RuntimeError(f"Ruckig returned {result}")
            return self._take(self._brake_out)
        except Exception as exc:
            self.brake_errors += 1
            self._note("braking failed, holding", exc)
        return self.hold()

    def _take(self, out: OutputParameter) -> Vec:
        pos = np.array(out.new_position) / MM
        vel = np.array(out.new_velocity) / MM
        acc = np.array(out.new_acceleration) / MM
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(acc))):
            raise RuntimeError("non-finite trajectory output")
        self._next_velocity_mm_s = vel
        self._next_accel_mm_s2 = acc
        return pos

    def accept(self, sent_mm: Vec, proposed_mm: Vec) -> None:
        """Take on the command that actually left. If the supervisor changed it, the trajectory
        continues from there with the velocity implied by the step."""
        assert self.position_mm is not None
        sent = np.asarray(sent_mm, dtype=float)
        if sent.tolist() == np.asarray(proposed_mm, dtype=float).tolist():
            self.velocity_mm_s = self._next_velocity_mm_s
            self.acceleration_mm_s2 = self._next_accel_mm_s2
        else:
            self.velocity_mm_s = (sent - self.position_mm) / self.period_s
            self.acceleration_mm_s2 = np.zeros(3)
        self.position_mm = sent.copy()
