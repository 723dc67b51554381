"""The patient's behaviour, judged from the eye cameras' estimates (issue 14, item 3; paper §VI:
"More robust face tracking to detect such conditions and reliably withdraw the scanner is
needed"). Pure: it sees only timestamped estimates, never the simulator.

- A head turn shows as the rotation of the vector between the two corneal apices (each eye
  camera estimates both): its yaw (in the x–y plane) against its value when the pupil was first
  tracked, per camera (each camera's bias is its own); or as one eye out of a camera's view while
  the other is in it, for `eye_missing_frames` frames in a row.
- The face leaving: the target eye lost (no fresh estimate) once tracking had begun.
- An eye closed for longer: a blink hold that outlasts `blink_max_s` (the controller's timer).

Each of these latches a withdrawal (the controller goes to Recovery as if disarmed). It is cleared
by the operator (arming again starts anew; without `auto_reapproach` the control loop disarms on
a withdrawal, so that arming is needed) or, with `auto_reapproach`, once the patient
has been back for `reapproach_settle_s`: the target eye found, every camera seeing both eyes, the
head within `head_turn_deg` of its yaw at alignment.
"""

from __future__ import annotations

import math
from collections import deque

from octbot.config import BehaviourConfig
from octbot.state import EyeEstimate


def yaw_deg(est: EyeEstimate) -> float | None:
    """The inter-apex vector's yaw (left apex to right apex, in the x–y plane; 0 when the face is
    square to the robot's x axis, positive about +z), or None unless both apices are seen."""
    if est.left_mm is None or est.right_mm is None:
        return None
    d = est.right_mm - est.left_mm
    dx, dy = float(d[0]), float(d[1])
    if not (math.isfinite(dx) and math.isfinite(dy)) or dx == dy == 0.0:
        return None
    return math.degrees(math.atan2(-dx, dy))


class BehaviourMonitor:
    def __init__(self, cfg: BehaviourConfig) -> None:
        self.cfg = cfg
        self._yaws: dict[int, deque[float]] = {}  # camera -> its last yaws
        self._missing: dict[int, int] = {}  # camera -> frames in a row that saw one eye only
        self._both: dict[int, bool] = {}  # camera -> whether its last frame saw both eyes
        self.reference: dict[int, float] | None = None  # camera -> yaw at alignment
        self.withdrawal: str | None = None  # the latched reason
        self._back_since: float | None = None
        self.withdrawals = 0  # latched over the run
        self._armed = False

    # ----------------------------------------------------------------------------- inputs
    def frame(self, cam: int, est: EyeEstimate) -> None:
        """A new estimate of camera `cam` (each one once)."""
        yaw = yaw_deg(est)
        seen = (est.left_mm is not None) + (est.right_mm is not None)
        self._both[cam] = yaw is not None
        self._missing[cam] = self._missing.get(cam, 0) + 1 if seen == 1 else 0
        if yaw is not None:
            q = self._yaws.setdefault(cam, deque(maxlen=self.cfg.head_turn_reference_frames))
            q.append(yaw)

    def engage(self) -> None:
        """Tracking has begun (the pupil found): the head's yaw now is the reference."""
        if self.reference is None:
            self.reference = {c: sum(q) / len(q) for c, q in self._yaws.items() if q}

    def _turn(self) -> str | None:
        if self.reference is None:
            return None
        for cam, ref in self.reference.items():
            q = self._yaws.get(cam)
            if self._both.get(cam) and q:
                d = q[-1] - ref
                if abs(d) > self.cfg.head_turn_deg:
                    return f"head turn: yaw {d:+.1f}° from alignment (eye camera {cam})"
        for cam, n in self._missing.items():
            # a camera that saw both eyes at alignment (one that never did is no witness)
            if cam in self.reference and n >= self.cfg.eye_missing_frames:
                return f"head turn: one eye out of eye camera {cam}'s view ({n} frames)"
        return None

    # -------------------------------------------------------------------------- judgement
    def judge(
        self, t_s: float, *, armed: bool, eye_found: bool, held_s: float | None
    ) -> str | None:
        """The withdrawal in force this cycle (None: none). `held_s`: how long the scanner has
        held for a blink so far (None: it does not hold)."""
        rearmed = armed and not self._armed
        self._armed = armed
        if not armed:
            # disarmed is Recovery already; the reason stays shown until the operator arms again
            return self.withdrawal
        if rearmed:  # arming again starts anew
            self.withdrawal, self.reference, self._back_since = None, None, None
        if self.withdrawal is not None:
            back = eye_found and bool(self._both) and all(self._both.values()) and (
                self._turn() is None
            )
            if not back:
                self._back_since = None
            elif self._back_since is None:
                self._back_since = t_s
            if (
                self.cfg.auto_reapproach
                and self._back_since is not None
                and t_s - self._back_since >= self.cfg.reapproach_settle_s - 1e-9
            ):
                self.withdrawal, self.reference, self._back_since = None, None, None
            return self.withdrawal
        why: str | None = None
        if held_s is not None and held_s > self.cfg.blink_max_s:
            why = f"eye closed longer than {self.cfg.blink_max_s:g} s (held {held_s:.2f} s)"
        elif self.reference is not None and not eye_found:
            why = "face left the eye cameras' view"
        else:
            why = self._turn()
        if why is not None:
            self.withdrawal = why
            self.withdrawals += 1
            self._back_since = None
        return self.withdrawal
