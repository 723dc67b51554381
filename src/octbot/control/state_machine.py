"""The alignment state machine of the paper's Fig. 4 (SPEC §2).

    Recovery   --eye found-->                        TrackEye
    TrackEye   --eye lost-->                         Recovery
    TrackEye   --pupil found AND pupil near-->       TrackPupil
    TrackPupil --pupil lost OR pupil far-->          TrackEye
    TrackPupil --eye lost-->                         Recovery

Arming gates the whole machine: disarmed (or faulted, or emergency-stopped) always means Recovery,
which is how a withdrawal is a change of the controller's input rather than a second code path. In
mode "eye" the pupil tracker is ignored, so TrackPupil is never entered.

Ours (issue 14, item 3), reachable only where the patient's behaviour is judged (`hold_ok`; never
in the paper's modes, which keep Fig. 4 as it is):

    TrackPupil --pupil lost AND hold_ok-->                BlinkHold
    BlinkHold  --pupil found AND pupil near-->            TrackPupil
    BlinkHold  --eye lost-->                              Recovery
    BlinkHold  --pupil far, OR NOT hold_ok-->             TrackEye

`hold_ok`: a blink is plausible — the eye cameras still see the target eye at its place, and the
hold has not outlasted its limit (the controller withdraws then: disarmed, Recovery).
"""

from __future__ import annotations

from enum import Enum


class TrackingState(Enum):
    RECOVERY = "Recovery"
    TRACK_EYE = "TrackEye"
    TRACK_PUPIL = "TrackPupil"
    BLINK_HOLD = "BlinkHold"


def next_state(
    state: TrackingState,
    *,
    armed: bool,
    eye_found: bool,
    pupil_found: bool,
    pupil_near: bool,
    use_pupil: bool,
    hold_ok: bool = False,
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
            if pupil_ok:
                return state
            hold = hold_ok and use_pupil and not pupil_found
            return TrackingState.BLINK_HOLD if hold else TrackingState.TRACK_EYE
        case TrackingState.BLINK_HOLD:
            if not eye_found:
                return TrackingState.RECOVERY
            if pupil_ok:
                return TrackingState.TRACK_PUPIL
            return state if hold_ok and not pupil_found else TrackingState.TRACK_EYE
    raise AssertionError(state)  # pragma: no cover
