"""Motion profiles of the mannequin head: its displacement from the start position (robot frame, mm)
as a function of time. Profiles with an onset (step, pursuit) can be triggered at run time, so an
experiment can start the motion once the rig has aligned."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from octbot.config import MotionConfig
from octbot.state import Vec

_AXES = {"x": 0, "y": 1, "z": 2}


class MotionProfile(Protocol):
    onset_s: float

    def displacement_mm(self, t_s: float) -> Vec: ...


@dataclass
class Stationary:
    onset_s: float = 0.0

    def displacement_mm(self, t_s: float) -> Vec:
        return np.zeros(3)


@dataclass
class Step:
    """A step of `amplitude_mm` along one axis at `onset_s` (paper §V: ≈5 mm lateral)."""

    amplitude_mm: float
    axis: int
    onset_s: float

    def displacement_mm(self, t_s: float) -> Vec:
        d = np.zeros(3)
        if t_s >= self.onset_s:
            d[self.axis] = self.amplitude_mm
        return d


@dataclass
class Pursuit:
    """Constant velocity along `direction` for `distance_mm`, then held (paper §IV-C)."""

    velocity_mm_s: float
    distance_mm: float
    direction: Vec
    onset_s: float

    def __post_init__(self) -> None:
        n = float(np.linalg.norm(self.direction))
        if n == 0:
            raise ValueError("pursuit direction must not be zero")
        self.direction = np.asarray(self.direction, dtype=float) / n

    @property
    def duration_s(self) -> float:
        return self.distance_mm / self.velocity_mm_s if self.velocity_mm_s > 0 else 0.0

    def displacement_mm(self, t_s: float) -> Vec:
        s = min(max(t_s - self.onset_s, 0.0) * self.velocity_mm_s, self.distance_mm)
        return self.direction * s


@dataclass
class Physiologic:
    """Tremor, pulse, respiration and postural sway, each a sinusoid along its own random direction
    with a random phase (the sources of the frequencies and amplitudes are in the config)."""

    components: list[
        tuple[float, float, Vec, float]
    ]  # (frequency Hz, amplitude mm, direction, phase)
    onset_s: float = 0.0

    @classmethod
    def from_config(cls, m: MotionConfig, rng: np.random.Generator) -> Physiologic:
        parts = [
            (m.tremor_hz, m.tremor_um * 1e-3),
            (m.pulse_hz, m.pulse_um * 1e-3),
            (m.respiration_hz, m.respiration_mm),
            (m.sway_hz, m.sway_mm),
        ]
        comps = []
        for hz, amp in parts:
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            comps.append((hz, amp, d, float(rng.uniform(0, 2 * math.pi))))
        return cls(comps)

    def displacement_mm(self, t_s: float) -> Vec:
        out = np.zeros(3)
        t = t_s - self.onset_s
        for hz, amp, d, phase in self.components:
            # sin(phase) is subtracted so the displacement starts at zero.
            out += d * amp * (math.sin(2 * math.pi * hz * t + phase) - math.sin(phase))
        return out


@dataclass
class CsvProfile:
    """SPEC §5: header `t_s,x_mm,y_mm,z_mm`, linear interpolation, held after the last row."""

    t_s: np.ndarray
    xyz_mm: np.ndarray
    onset_s: float = 0.0
    path: str = field(default="")

    @classmethod
    def load(cls, path: str | Path) -> CsvProfile:
        path = Path(path)
        try:
            with path.open(newline="") as fh:
                reader = csv.reader(fh)
                header = [h.strip() for h in next(reader, [])]
                if header != ["t_s", "x_mm", "y_mm", "z_mm"]:
                    raise ValueError(f"{path}: header must be t_s,x_mm,y_mm,z_mm, got {header}")
                rows = []
                for lineno, row in enumerate(reader, start=2):
                    if not row or all(not c.strip() for c in row):
                        continue
                    if len(row) != 4:
                        raise ValueError(f"{path}:{lineno}: expected 4 columns, got {len(row)}")
                    try:
                        rows.append([float(c) for c in row])
                    except ValueError:
                        raise ValueError(f"{path}:{lineno}: not a number in {row}") from None
        except FileNotFoundError:
            raise ValueError(f"{path}: no such motion profile") from None
        if not rows:
            raise ValueError(f"{path}: the profile has no rows")
        data = np.array(rows)
        if not np.all(np.isfinite(data)):
            raise ValueError(f"{path}: the profile holds a non-finite value")
        if np.any(np.diff(data[:, 0]) <= 0):
            raise ValueError(f"{path}: t_s must increase strictly")
        return cls(data[:, 0], data[:, 1:], path=str(path))

    def displacement_mm(self, t_s: float) -> Vec:
        t = t_s - self.onset_s
        return np.array([np.interp(t, self.t_s, self.xyz_mm[:, i]) for i in range(3)])

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def from_config(m: MotionConfig, rng: np.random.Generator) -> MotionProfile:
    match m.profile:
        case "stationary":
            return Stationary()
        case "step":
            return Step(m.step_mm, _AXES[m.step_axis], m.step_time_s)
        case "pursuit":
            return Pursuit(
                m.pursuit_velocity_mm_s,
                m.pursuit_distance_mm,
                np.array(m.pursuit_direction),
                m.pursuit_start_s,
            )
        case "physiologic":
            return Physiologic.from_config(m, rng)
        case "csv":
            if not m.csv_path:
                raise ValueError("sim.motion.profile is 'csv' but sim.motion.csv_path is empty")
            return CsvProfile.load(m.csv_path)
    raise AssertionError(m.profile)  # pragma: no cover - Literal validated on load
