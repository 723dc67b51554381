from __future__ import annotations

import itertools

import pytest

from octbot.control.state_machine import TrackingState as S
from octbot.control.state_machine import next_state


def step(
    state: S,
    *,
    armed: bool = True,
    eye: bool = False,
    pupil: bool = False,
    near: bool = False,
    use_pupil: bool = True,
) -> S:
    return next_state(
        state, armed=armed, eye_found=eye, pupil_found=pupil, pupil_near=near, use_pupil=use_pupil
    )


def test_recovery_to_track_eye_when_eye_found() -> None:
    assert step(S.RECOVERY, eye=True) is S.TRACK_EYE
    assert step(S.RECOVERY, eye=False) is S.RECOVERY


def test_recovery_goes_straight_to_track_eye_even_with_a_pupil() -> None:
    # Fig. 4 has no Recovery → TrackPupil edge: the eye tracker always leads
    assert step(S.RECOVERY, eye=True, pupil=True, near=True) is S.TRACK_EYE


def test_track_eye_to_recovery_when_eye_lost() -> None:
    assert step(S.TRACK_EYE, eye=False, pupil=True, near=True) is S.RECOVERY


def test_track_eye_to_track_pupil_needs_pupil_found_and_near() -> None:
    assert step(S.TRACK_EYE, eye=True, pupil=True, near=True) is S.TRACK_PUPIL
    assert step(S.TRACK_EYE, eye=True, pupil=True, near=False) is S.TRACK_EYE
    assert step(S.TRACK_EYE, eye=True, pupil=False, near=True) is S.TRACK_EYE


def test_track_pupil_to_track_eye_when_pupil_lost_or_far() -> None:
    assert step(S.TRACK_PUPIL, eye=True, pupil=False) is S.TRACK_EYE
    assert step(S.TRACK_PUPIL, eye=True, pupil=True, near=False) is S.TRACK_EYE
    assert step(S.TRACK_PUPIL, eye=True, pupil=True, near=True) is S.TRACK_PUPIL


def test_track_pupil_to_recovery_when_eye_lost() -> None:
    assert step(S.TRACK_PUPIL, eye=False, pupil=True, near=True) is S.RECOVERY


def test_eye_mode_never_enters_track_pupil() -> None:
    assert step(S.TRACK_EYE, eye=True, pupil=True, near=True, use_pupil=False) is S.TRACK_EYE


@pytest.mark.parametrize(
    ("state", "flags"), list(itertools.product(list(S), itertools.product([False, True], repeat=3)))
)
def test_disarmed_is_always_recovery(state: S, flags: tuple[bool, bool, bool]) -> None:
    eye, pupil, near = flags
    assert step(state, armed=False, eye=eye, pupil=pupil, near=near) is S.RECOVERY
