"""The simulated world: a mannequin head with two eyes facing the robot, and the plants.

This is the only place that knows the ground truth. Driver twins read it to produce measurements and
write commands into its plants; experiments read it to score. The controller never sees it.

Threads: on the real clock the control loop writes its commands (robot, galvo, stage) from a thread
of its own while the device tasks read and advance the plants on the event loop's thread, so every
twin holds `SimWorld.lock` while it touches the plants (and the head, where it reads it with them).
The plants are not thread-safe by themselves; in virtual time there is one thread and the lock is
never contended.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from octbot.config import Config
from octbot.sim import motion
from octbot.sim.behaviour import Behaviour
from octbot.sim.plants import GalvoPlant, RobotPlant, StagePlant
from octbot.state import Vec


class Mannequin:
    """The head: its reference point (midway between the corneal apices) plus the motion profile.
    The eyes look along −x (at the robot); the apparent pupil lies `apex_to_pupil_mm` behind the
    apex."""

    def __init__(
        self,
        position_mm: Vec,
        ipd_mm: float,
        apex_to_pupil_mm: float,
        profile: motion.MotionProfile,
    ) -> None:
        self.position_mm = np.array(position_mm, dtype=float)
        self.half_ipd_mm = ipd_mm / 2
        self.apex_to_pupil_mm = apex_to_pupil_mm
        self.profile = profile
        self.present = True  # False once the patient has left
        self.behaviour = Behaviour()  # blinks, head turns, the face leaving (sim/behaviour.py)

    def point_mm(self, offset_mm: Vec, t_s: float) -> Vec:
        """Where the head's point `offset_mm` (from its reference point, at rest) is at `t_s`. A
        profile that also rotates the head (`point_displacement_mm`: physiologic motion) moves
        each point by its own displacement; the others translate the head as a whole."""
        rigid = getattr(self.profile, "point_displacement_mm", None)
        d = self.profile.displacement_mm(t_s) if rigid is None else rigid(t_s, offset_mm)
        return self.behaviour.move(self.position_mm + offset_mm + d, offset_mm, t_s)

    def _eye_offset(self, eye: str) -> Vec:
        side = -1.0 if eye == "left" else 1.0
        return np.array([0.0, side * self.half_ipd_mm, 0.0])

    def in_view(self, t_s: float) -> bool:
        """The face before the cameras: the patient has not left, for good or for a while."""
        return self.present and self.behaviour.present(t_s)

    def eye_hidden(self, eye: str, t_s: float) -> bool:
        """`eye` turned away from the eye cameras by a head turn (sim/behaviour.py)."""
        return self.behaviour.hidden(self._eye_offset(eye), t_s)

    def pupil_covered(self, t_s: float) -> bool:
        """The lid over the pupil (a blink, the eye kept closed)."""
        return self.behaviour.covered(t_s)

    def apex_mm(self, eye: str, t_s: float) -> Vec:
        """Corneal apex of `eye` ('left' is the patient's left: −y, as the head faces −x)."""
        return self.point_mm(self._eye_offset(eye), t_s) + self.behaviour.cornea_shift(t_s)

    def pupil_mm(self, eye: str, t_s: float) -> Vec:
        """The apparent pupil's centre, `apex_to_pupil_mm` behind the apex along the eye's axis
        (the head's rotation turns that axis with it)."""
        side = -1.0 if eye == "left" else 1.0
        offset = np.array([self.apex_to_pupil_mm, side * self.half_ipd_mm, 0.0])
        return self.point_mm(offset, t_s) + self.behaviour.cornea_shift(t_s)


class SimWorld:
    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        # 12 streams; a SeedSequence's children depend on their index only, so the first 8 are
        # what they were before the camera clocks (8..10) were added
        seeds = np.random.SeedSequence(cfg.sim.seed).spawn(12)
        self.rngs = [np.random.default_rng(s) for s in seeds]
        profile = motion.from_config(cfg.sim.motion, self.rngs[0])
        self.head = Mannequin(
            np.array(cfg.sim.head.position_mm),
            cfg.sim.head.ipd_mm,
            cfg.sim.head.apex_to_pupil_mm,
            profile,
        )
        self.head.behaviour = Behaviour.from_config(cfg.sim.behaviour, cfg.sim.seed)
        self.robot = RobotPlant(cfg.sim.robot, np.array(cfg.control.recovery_mm), self.rngs[1])
        self.galvo = GalvoPlant(cfg.sim.galvo, cfg.scan.bscan_s)
        self.stage = StagePlant(cfg.sim.ref_arm, cfg.control.stage_neutral_mm)
        self.target_eye = cfg.control.target_eye
        self.lock = threading.RLock()  # the plants: see the module's docstring

    def rng(self, index: int) -> np.random.Generator:
        """Independent random streams for the twins (index 2..11: 2..4 the cameras' noise, 5 the
        physiologic motion, 8..10 the cameras' clock jitter), so adding a sensor does not change
        another's noise."""
        return self.rngs[index]

    def advance(self, t_s: float) -> None:
        self.robot.advance(t_s)
        self.galvo.advance(t_s)
        self.stage.advance(t_s)

    def focal_point_mm(self) -> Vec:
        """The scanner's focal point (robot frame) at the plants' current time."""
        p = self.robot.position_mm
        p[0] += self.cfg.sim.scanner.working_distance_mm
        return p

    # ---------------------------------------------------------------- SPEC §4 ground-truth errors
    def errors(self, t_s: float) -> tuple[Vec, float]:
        """(lateral error (y, z), axial error) of the scan against the target eye at `t_s`.

        Lateral: true pupil centre minus scan centre (robot + galvo offset). Axial: the corneal
        apex's depth in the OCT window minus its target depth; the window moves with the robot and
        the reference arm (a longer reference arm looks deeper)."""
        self.advance(t_s)
        return scan_errors(
            self.head.pupil_mm(self.target_eye, t_s),
            self.head.apex_mm(self.target_eye, t_s),
            self.robot.position_mm,
            self.galvo.offset_mm,
            self.stage.position_mm,
            self.cfg,
        )

    def standoff_mm(self, t_s: float) -> float:
        """Axial distance from the objective to the nearer cornea (true)."""
        self.advance(t_s)
        x = self.robot.nominal_mm[0]
        return float(min(self.head.apex_mm(e, t_s)[0] for e in ("left", "right")) - x)


def scan_errors(
    pupil_mm: np.ndarray,
    apex_mm: np.ndarray,
    robot_mm: np.ndarray,
    galvo_mm: Any,
    stage_mm: Any,
    cfg: Config,
) -> tuple[Any, Any]:
    """`SimWorld.errors` from the quantities it is made of: (lateral (y, z), axial). One sample
    (vectors of 3, the galvo's (y, z), the stage's position), or many as columns (each
    transposed: (3, N), (2, N), (N,)), which an experiment rescoring its record passes."""
    sc = cfg.sim.scanner
    lateral = pupil_mm[1:] - (robot_mm[1:] + galvo_mm)
    ref_shift = stage_mm - cfg.control.stage_neutral_mm
    depth = (
        sc.apex_target_depth_mm + (apex_mm[0] - robot_mm[0] - sc.working_distance_mm) - ref_shift
    )
    return lateral, depth - sc.apex_target_depth_mm
