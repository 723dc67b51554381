"""Time-optimal trajectories with Ruckig, one cycle at a time (paper §III-C: a new trajectory from
the robot's current state to the setpoint every 4 ms, ≤ 100 mm/s per axis).

The generator's state is the last command that actually left (after the safety supervisor), so the
commanded trajectory is continuous in position, velocity and acceleration."""

from __future__ import annotations

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from octbot.state import Vec


class TrajectoryGenerator:
    def __init__(
        self, period_s: float, max_speed_mm_s: float, max_accel_mm_s2: float, max_jerk_mm_s3: float
    ) -> None:
        self.period_s = period_s
        self._ruckig = Ruckig(3, period_s)
        self._inp = InputParameter(3)
        self._out = OutputParameter(3)
        self._inp.max_velocity = [max_speed_mm_s] * 3
        self._inp.max_acceleration = [max_accel_mm_s2] * 3
        self._inp.max_jerk = [max_jerk_mm_s3] * 3
        self._inp.target_velocity = [0.0, 0.0, 0.0]
        self._inp.target_acceleration = [0.0, 0.0, 0.0]
        self.position_mm: Vec | None = None
        self.velocity_mm_s = np.zeros(3)
        self.acceleration_mm_s2 = np.zeros(3)

    @property
    def started(self) -> bool:
        return self.position_mm is not None

    def reset(self, position_mm: Vec) -> None:
        """Start from rest at `position_mm` (the robot's measured position at start-up)."""
        self.position_mm = np.array(position_mm, dtype=float)
        self.velocity_mm_s = np.zeros(3)
        self.acceleration_mm_s2 = np.zeros(3)

    def next(self, target_mm: Vec) -> Vec:
        """The position for the coming cycle on the time-optimal path to `target_mm`."""
        assert self.position_mm is not None, "reset() first"
        inp = self._inp
        inp.current_position = self.position_mm.tolist()
        inp.current_velocity = self.velocity_mm_s.tolist()
        inp.current_acceleration = self.acceleration_mm_s2.tolist()
        inp.target_position = [float(v) for v in target_mm]
        result = self._ruckig.update(inp, self._out)
        if result not in (Result.Working, Result.Finished):
            # Ruckig refused (it should not with finite inputs): brake at once and let the
            # supervisor bound the step.
            return self.position_mm.copy()
        return np.array(self._out.new_position)

    def accept(self, sent_mm: Vec, proposed_mm: Vec) -> None:
        """Take on the command that actually left. If the supervisor changed it, the trajectory
        continues from there with the velocity implied by the step."""
        assert self.position_mm is not None
        sent = np.asarray(sent_mm, dtype=float)
        if sent.tolist() == proposed_mm.tolist():
            self.velocity_mm_s = np.array(self._out.new_velocity)
            self.acceleration_mm_s2 = np.array(self._out.new_acceleration)
        else:
            self.velocity_mm_s = (sent - self.position_mm) / self.period_s
            self.acceleration_mm_s2 = np.zeros(3)
        self.position_mm = sent.copy()
