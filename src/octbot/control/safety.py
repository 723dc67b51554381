"""The safety supervisor: every command passes here before it reaches a device.

Invariants it enforces, whatever the controller proposes (SPEC §1, ARCHITECTURE):
- the robot command moves at most `max_speed_mm_s · dt` per axis per cycle;
- it stays inside the workspace box;
- it never comes closer to the estimated eye than the stand-off (working distance − margin) along
  the
  optical axis — when the eye comes closer, the scanner backs away (at the permitted speed);
- galvo offsets and the stage stay inside their ranges;
- a non-finite value is never passed on: the previous command is held instead.
A violation is clamped and logged, never passed on.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from octbot.config import Config
from octbot.state import Vec

log = logging.getLogger("octbot.safety")


@dataclass(frozen=True)
class Command:
    """One cycle's commands for the three actuators (robot frame, mm)."""

    robot_mm: Vec
    galvo_mm: tuple[float, float]
    stage_mm: float


@dataclass
class Intervention:
    t_s: float
    what: str


@dataclass
class SafetySupervisor:
    cfg: Config
    interventions: int = 0
    last: list[Intervention] = field(default_factory=list)
    _prev_robot_mm: tuple[float, ...] | None = None
    _last_log_s: float = -math.inf

    LOG_EVERY_S = 0.5  # a clamp that repeats every cycle is logged twice a second, counted always

    def __post_init__(self) -> None:
        c = self.cfg
        self.lo = np.array(c.safety.workspace_min_mm)
        self.hi = np.array(c.safety.workspace_max_mm)
        self.max_step_mm = c.control.max_speed_mm_s * c.control.period_s
        self.min_standoff_mm = c.min_standoff_mm
        self.galvo_range_mm = c.safety.galvo_range_mm
        self.stage_lo = c.safety.stage_min_mm
        self.stage_hi = c.safety.stage_max_mm
        self.recovery_mm = np.array(c.control.recovery_mm)
        self._lo = [float(v) for v in self.lo]
        self._hi = [float(v) for v in self.hi]

    def reset(self, robot_mm: Vec) -> None:
        """The robot's measured position at start-up is the first 'previous command'."""
        self._prev_robot_mm = tuple(float(v) for v in robot_mm)

    def _note(self, t_s: float, what: str) -> None:
        self.interventions += 1
        self.last.append(Intervention(t_s, what))
        del self.last[:-20]
        if t_s - self._last_log_s >= self.LOG_EVERY_S:
            self._last_log_s = t_s
            log.warning("safety at t=%.3f s: %s", t_s, what)

    def max_x_mm(self, eye_x_mm: float | None) -> float:
        """The farthest the scanner may advance along +x given the estimated eye position."""
        x = float(self.hi[0])
        if eye_x_mm is not None and math.isfinite(eye_x_mm):
            x = min(x, eye_x_mm - self.min_standoff_mm)
        return x

    def _region(self, p: list[float], eye_x_mm: float | None) -> list[float]:
        lo, hi = self._lo, self._hi
        out = [min(max(p[i], lo[i]), hi[i]) for i in range(3)]
        out[0] = max(min(out[0], self.max_x_mm(eye_x_mm)), lo[0])
        return out

    def allowed_target(self, target_mm: Vec, eye_x_mm: float | None) -> Vec:
        """Clamp a setpoint into the allowed region before a trajectory is planned to it, so the
        planned path itself respects the workspace and the stand-off."""
        return np.array(self._region([float(v) for v in target_mm], eye_x_mm))

    def check(self, t_s: float, cmd: Command, eye_x_mm: float | None) -> Command:
        # Plain floats: three axes do not pay numpy's per-call overhead on the 4 ms path.
        prev = self._prev_robot_mm
        assert prev is not None, "reset() first"
        robot = [float(v) for v in cmd.robot_mm]
        if not all(map(math.isfinite, robot)):
            self._note(t_s, f"non-finite robot command {robot}: holding")
            robot = list(prev)
        region = self._region(robot, eye_x_mm)
        if any(abs(a - b) > 1e-9 for a, b in zip(region, robot, strict=True)):
            self._note(
                t_s,
                f"robot command {[round(v, 3) for v in robot]} outside the "
                f"workspace or stand-off: clamped to {[round(v, 3) for v in region]}",
            )
            robot = region
        # Speed wins over the box: if the previous command was outside (the eye came closer than the
        # stand-off), the scanner retreats at the permitted speed rather than jumping.
        m = self.max_step_mm
        out = []
        for p0, p1 in zip(prev, robot, strict=True):
            step = p1 - p0
            if abs(step) > m + 1e-9:
                self._note(t_s, f"robot step {step:.4f} mm over the speed limit: limited")
            out.append(p0 + min(max(step, -m), m))
        gy, gz = cmd.galvo_mm
        if not (math.isfinite(gy) and math.isfinite(gz)):
            self._note(t_s, "non-finite galvo offset: centred")
            gy, gz = 0.0, 0.0
        r = self.galvo_range_mm
        galvo = (min(max(gy, -r), r), min(max(gz, -r), r))
        if galvo != (gy, gz):
            self._note(t_s, f"galvo offset ({gy:.3f}, {gz:.3f}) mm clamped to ±{r} mm")
        stage = cmd.stage_mm
        if not math.isfinite(stage):
            self._note(t_s, "non-finite stage setpoint: held at neutral")
            stage = self.cfg.control.stage_neutral_mm
        clamped = min(max(stage, self.stage_lo), self.stage_hi)
        if clamped != stage:
            self._note(t_s, f"stage setpoint {stage:.3f} mm clamped to its travel")
        self._prev_robot_mm = tuple(out)
        return Command(np.array(out), galvo, clamped)
