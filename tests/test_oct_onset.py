"""A pursuit's onset in mode predictive (control/oct_beam.py, control/axial_follow.py): the OCT's
apex is judged by where the galvos aim the beam, not by how far the pupil lies off the robot's
axis; a B-scan beside the apex is corrected for the cornea's sag; the robot's x setpoint is eased
(low-passed) so the reference arm can follow; the safety limits hold (tests/test_oct_axial.py's
property test runs the controller with all of this)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from octbot import config
from octbot.config import PREDICTIVE_MODE
from octbot.control.axial_follow import eased_x_mm
from octbot.control.controller import ControlInput, Controller
from octbot.control.estimator import EyeEstimator
from octbot.control.oct_axial import OctAxial
from octbot.control.oct_beam import FIT_HALF_WIDTH_MM, BeamHistory, sag_mm
from octbot.control.safety import SafetySupervisor
from octbot.state import ApexMeasurement, EyeEstimate, PupilEstimate, RobotFeedback
from test_safety import DT, EYE0

R_MM = 7.8


def test_the_sag_is_the_spheres_across_the_line_and_none_along_it_within_the_fit() -> None:
    assert sag_mm(0.9, 0.0, R_MM) == 0.0  # the fit's vertex is the apex along the line
    s = sag_mm(0.0, 0.5, R_MM)
    assert math.isclose(s, 0.5**2 / (2 * R_MM), rel_tol=2e-3)  # 16 µm
    # beyond the fit's half-width along the line: the depth at the centre, the same law
    assert math.isclose(sag_mm(FIT_HALF_WIDTH_MM + 0.5, 0.0, R_MM), s)
    assert math.isclose(sag_mm(FIT_HALF_WIDTH_MM + 0.3, 0.4, R_MM), sag_mm(0.0, 0.5, R_MM))


def test_the_beam_offset_is_the_pupils_error_less_the_galvo_in_effect() -> None:
    h = BeamHistory(galvo_lead_s=0.004)
    h.sent(0.0, (1.5, -0.2))
    # before the write is in effect: the galvo's earlier (none yet)
    assert h.pupil(0.002, 1.5, -0.2) == (1.5, -0.2)
    off = h.pupil(0.006, 1.55, -0.2)  # the pupil 1.55 mm off the axis, the beam 1.5
    assert np.allclose(off, (0.05, 0.0))
    assert h.offset_at(0.0059) == off


def test_the_sag_is_taken_off_the_fused_distance(cfg: config.Config) -> None:
    c = cfg.control
    est = EyeEstimator(np.array(c.predictive_jerk_psd_mm2_s5), 0.2, 0.05)
    oct_ = OctAxial(c)
    x0 = 400.0
    est.add(_measurement(0.0, x0))
    scanner = np.array([x0 - c.working_distance_mm, 0.0, 0.0])
    robot = RobotFeedback(0.02, scanner, np.zeros(3))
    sag = sag_mm(0.0, 0.55, c.predictive_oct_cornea_radius_mm)  # ≈ 19 µm deeper beside the apex
    m = ApexMeasurement(0.01, True, c.working_distance_mm + sag, 1.0, c.stage_neutral_mm)
    assert oct_.take((1, m), est, lambda t, r: scanner, robot, sag_mm=sag)
    pred = est.predict(0.01)
    assert pred is not None
    # the fused apex is the estimate's own x (the surface was deeper by the sag, no more)
    assert abs(pred[0][0] - x0) < 1e-3


def _measurement(t_s: float, x_mm: float):  # type: ignore[no-untyped-def]
    from octbot.control.estimator import Measurement

    return Measurement(t_s, np.array([x_mm, 0.0, 0.0]), np.array([1e-4, 1e-4, 1e-4]))


def _held_off_axis(cfg: config.Config, lateral_mm: float, seconds: float = 1.5) -> Controller:
    """The scanner held (its feedback fixed), the pupil `lateral_mm` off its axis in y, still:
    the galvos take that offset (as in a pursuit, where the robot trails the eye); the OCT
    reports the apex every 6 cycles."""
    c = cfg.control
    ctl = Controller(cfg, SafetySupervisor(cfg))
    scanner = EYE0 - np.array([c.working_distance_mm, lateral_mm, 0.0])
    rel = np.array([c.apex_to_pupil_mm, lateral_mm, 0.0])
    apex = None
    for n in range(round(seconds / DT)):
        t = n * DT
        if n % 6 == 0 and t > 0.02:
            apex = (n, ApexMeasurement(t - 0.010, True, c.working_distance_mm, 1.0,
                                       c.stage_neutral_mm))
        inp = ControlInput(
            t_s=t, robot=RobotFeedback(t, scanner.copy(), np.zeros(3)),
            eye=((n // 7, EyeEstimate(t, "left", EYE0.copy(), None)), None),
            pupil=(n, PupilEstimate(t - 0.005, True, rel.copy())), armed=True,
            mode=PREDICTIVE_MODE, apex=apex,
        )
        assert ctl.run_step(inp) is not None
    return ctl


def test_the_oct_leads_with_the_pupil_off_the_axis_while_the_galvos_aim_at_it(
    cfg: config.Config,
) -> None:
    # 1.5 mm off the axis (a 30 mm/s pursuit's lateral trail is ≈1.9 mm): the beam is on the
    # apex, so its B-scans are fused as on the axis
    off = _held_off_axis(cfg, 1.5)
    on = _held_off_axis(cfg, 0.0)
    assert off.oct_axial.fused > 30
    assert off.oct_axial.fused >= on.oct_axial.fused - 2
    assert off.oct_axial.leads(1.5 - DT)


@given(prev=st.one_of(st.none(), st.floats(-500, 500)), target=st.floats(-500, 500),
       tau_s=st.floats(0, 1))
def test_the_eased_setpoint_moves_from_where_it_was_toward_the_target(
    prev: float | None, target: float, tau_s: float
) -> None:
    x = eased_x_mm(prev, target, 0.004, tau_s)
    if prev is None or tau_s == 0:
        assert x == target
    else:
        assert min(prev, target) - 1e-9 <= x <= max(prev, target) + 1e-9
        # by one cycle's share of the way: 4 ms against tau + 4 ms
        assert math.isclose(abs(x - prev), abs(target - prev) * 0.004 / (tau_s + 0.004),
                            rel_tol=1e-6, abs_tol=1e-9)


def test_a_lateral_manoeuvre_raises_the_axial_axis_too_when_coupled(cfg: config.Config) -> None:
    from octbot.control.estimator import Measurement

    c = cfg.control

    def x_raised(coupled: bool) -> tuple[bool, bool]:
        """Whether x's manoeuvre held (before, after) the head starts at 27 mm/s in y."""
        est = EyeEstimator(np.array(c.predictive_jerk_psd_mm2_s5), 0.2, 0.05,
                           c.predictive_maneuver_gate_sigma, c.predictive_maneuver_q_factor,
                           c.predictive_maneuver_hold_ms * 1e-3)
        est.coupled_from = (1, 2) if coupled else None
        var = np.array([1e6, 0.0063**2, 0.0063**2])  # a pupil frame: lateral only
        before = after = False
        for n in range(200):
            t = n * 0.0043
            est.add(Measurement(t, np.array([400.0, max(t - 0.5, 0.0) * 27.0, 0.0]), var))
            if t < 0.5:
                before = before or est.maneuvering(0, t)
            else:
                after = after or est.maneuvering(0, t)
        return before, after

    assert x_raised(True) == (False, True)
    assert x_raised(False) == (False, False)
