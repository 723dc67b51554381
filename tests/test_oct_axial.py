"""The OCT's apex measurement in mode predictive (control/oct_axial.py; issue 14 item 2): it makes
the axial estimate better than the pupil tracker's alone, in a hand-built scene and on the
simulated rig in virtual time (experiments/axial.py, Table I's way); a surface the OCT loses or
mistakes leaves the pupil's depth in charge; whatever it reports, the commands keep the safety
limits."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from octbot import config
from octbot.clock import run_virtual
from octbot.config import PREDICTIVE_MODE
from octbot.control.controller import ControlInput, Controller
from octbot.control.safety import SafetySupervisor
from octbot.experiments import axial
from octbot.state import ApexMeasurement, EyeEstimate, PupilEstimate, RobotFeedback
from test_safety import CFG, DT, EYE0, _check

OFF = {"predictive_oct_axial": False}


def _scene(cfg: config.Config, seconds: float, *, apex_every: int = 6, apex_bias_mm: float = 0.0,
           apex_found: bool = True, seed: int = 3) -> list[float]:
    """The controller with the scanner held aligned (its feedback exact), the eye still: the pupil
    tracker reports the depth with its Table I noise (64 µm), the OCT every `apex_every` cycles
    (≈25 ms) a B-scan 10 ms old with 3 µm of noise. The axial estimate's error each cycle from
    1 s on."""
    c = cfg.control
    rng = np.random.default_rng(seed)
    ctl = Controller(cfg, SafetySupervisor(cfg))
    scanner = EYE0 - np.array([c.working_distance_mm, 0.0, 0.0])
    errors = []
    apex: tuple[int, ApexMeasurement] | None = None
    for n in range(round(seconds / DT)):
        t = n * DT
        rel = np.array([c.apex_to_pupil_mm, 0.0, 0.0])
        rel = rel + rng.normal(0.0, [0.064, 0.0063, 0.0063])
        if n % apex_every == 0 and t > 0.02:
            d = c.working_distance_mm + apex_bias_mm + rng.normal(0.0, 0.003)
            apex = (n, ApexMeasurement(t - 0.010, apex_found, d if apex_found else np.nan, 1.0,
                                       c.stage_neutral_mm))
        inp = ControlInput(
            t_s=t, robot=RobotFeedback(t, scanner.copy(), np.zeros(3)),
            eye=((n // 7, EyeEstimate(t, "left", EYE0.copy(), None)), None),
            pupil=(n, PupilEstimate(t - 0.005, True, rel)), armed=True, mode=PREDICTIVE_MODE,
            apex=apex,
        )
        assert ctl.run_step(inp) is not None
        x = ctl.axial_estimate_mm(t)
        if t >= 1.0 and x is not None:
            errors.append(x)  # the truth is 0: the apex at the focal point
    return errors


def _rms_um(errors: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(errors)))) * 1e3


def test_the_oct_makes_the_axial_estimate_better_than_the_pupils(cfg: config.Config) -> None:
    fused = _rms_um(_scene(cfg, 3.0))
    pupil = _rms_um(_scene(config.replace(cfg, control=OFF), 3.0))
    assert fused < 10.0  # the OCT's 3 µm, averaged, and a little of the pupil's noise
    assert pupil > 2 * fused


def test_a_lost_surface_leaves_the_pupil_in_charge(cfg: config.Config) -> None:
    # no apex found: exactly the pupil-only estimate (the same noise draws)
    lost = _scene(cfg, 2.0, apex_found=False)
    pupil = _scene(config.replace(cfg, control=OFF), 2.0)
    assert lost == pupil


def test_another_surface_beyond_the_gate_is_not_fused(cfg: config.Config) -> None:
    # the iris, 3.5 mm below the apex: rejected, the estimate stays the pupil's
    wrong = _scene(cfg, 2.0, apex_bias_mm=3.5)
    pupil = _scene(config.replace(cfg, control=OFF), 2.0)
    assert wrong == pupil


@pytest.mark.slow
def test_on_the_simulated_rig_the_fused_estimate_beats_the_pupils_tables_way(
    cfg: config.Config,
) -> None:
    small = config.replace(cfg, experiments={"axial_steps": 3, "axial_hold_s": 1.0,
                                             "axial_samples": 20})
    result, _ = run_virtual(axial.axial(small))
    fused, pupil = result["fused"], result["pupil_only"]
    assert fused["oct_fused"] > 30 and pupil["oct_fused"] == 0
    assert fused["axial_accuracy_um"] < pupil["axial_accuracy_um"] / 2
    assert fused["axial_accuracy_um"] < 30.0


# ------------------------------------------------------------------------------------ safety
apex_event = st.sampled_from(["none", "ok", "ok", "off", "nan", "huge", "lost", "old"])
oct_events = st.lists(st.tuples(st.sampled_from(["ok", "ok", "ok", "jump", "none"]), apex_event,
                                st.floats(-1, 1)), min_size=50, max_size=300)


@given(seq=oct_events)
def test_commands_respect_limits_whatever_the_oct_says(seq) -> None:  # type: ignore[no-untyped-def]
    c = CFG.control
    ctl = Controller(CFG, SafetySupervisor(CFG))
    lag = deque([np.array(c.recovery_mm)] * 12, maxlen=12)
    eye = EYE0.copy()
    log = []
    apex: tuple[int, ApexMeasurement] | None = None
    for n, (pv, av, u) in enumerate(seq):
        t = n * DT
        robot = lag[0]
        if pv == "jump":
            eye = eye + np.array([3.0 * u, 2.0 * u, 0.0])
        focal = robot + np.array([c.working_distance_mm, 0.0, 0.0])
        rel = eye + np.array([c.apex_to_pupil_mm, 0.0, 0.0]) - focal
        pupil = None if pv == "none" else (n, PupilEstimate(t - 0.005, True, rel))
        if av != "none":
            d = float(eye[0] - robot[0])
            t_b = t - 0.3 if av == "old" else t - 0.01
            if av == "off":
                d += 2.0 * u  # another surface, or the gate's edge
            elif av == "nan":
                d = float("nan")
            elif av == "huge":
                d = 1e6 * (u or 1.0)
            apex = (n, ApexMeasurement(t_b, av != "lost", d, 1.0, c.stage_neutral_mm, abs(u)))
        inp = ControlInput(t_s=t, robot=RobotFeedback(t, robot, np.zeros(3)),
                           eye=((n, EyeEstimate(t, "left", eye.copy(), None)), None),
                           pupil=pupil, armed=True, mode=PREDICTIVE_MODE, apex=apex)
        out = ctl.run_step(inp)
        assert out is not None
        lag.append(out.command.robot_mm.copy())
        log.append({"cmd": out.command, "state": out.state, "eye_x": out.eye_x_mm,
                    "eye_found": True})
    _check(log)
