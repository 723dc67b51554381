"""The alignment state machine of the paper's Fig. 4 (SPEC §2).

    Recovery   --eye found-->                        TrackEye
    TrackEye   --eye lost-->                         Recovery
    TrackEye   --pupil found AND pupil near-->       TrackPupil
    TrackPupil --pupil lost OR pupil far-->          TrackEye
    TrackPupil --eye lost-->                         Recovery

Arming gates the whole machine: disarmed (or faulted, or emergency-stopped) always means Recovery,
which is how a withdrawal is a change of the controller's input rather than a second code path. In
mode "eye" the pupil tracker is ignored, so TrackPupil is never entered.
"""

from __future__ import annotations

from enum import Enum


class TrackingState(Enum):
    RECOVERY = "Recovery"
    TRACK_EYE = "TrackEye"
    TRACK_PUPIL = "TrackPupil"


def next_state(
    state: TrackingState,
    *,
    armed: bool,
    eye_found: bool,
    pupil_found: bool,
    pupil_near: bool,
    use_pupil: bool,
) -> TrackingState:
    if not armed:
        return TrackingState.RECOVERY
    pupil_ok = use_pupil and pupil_found and pupil_near
    match state:
        case TrackingState.RECOVERY:
            return TrackingState.TRACK_EYE if eye_found else state
        case TrackingState.TRACK_EYE:
            if not eye_found:
                return TrackingState.RECOVERY
            return TrackingState.TRACK_PUPIL if pupil_ok else state
        case TrackingState.TRACK_PUPIL:
            if not eye_found:
                return TrackingState.RECOVERY
            return state if pupil_ok else TrackingState.TRACK_EYE
    raise AssertionError(state)  # pragma: no cover
