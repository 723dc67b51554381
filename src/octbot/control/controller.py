"""The controller: a pure, synchronous step on a typed snapshot (no I/O, no await, no ground truth).

Every cycle (4 ms) it
1. judges its inputs: eye found (a fresh, finite estimate of the target eye), pupil found and near,
   robot feedback fresh — a stale or non-finite input counts as lost;
2. steps the state machine (Fig. 4);
3. computes the setpoint by the state's law — recovery pose, eq. (1) or eq. (2) — and, in mode
   pupil+aiming, the aiming offsets for the galvos and the reference arm: p_n as it is (the
   paper's feed-forward); in our own mode pupil+aiming+compensated, p_n as expected when the
   galvos apply it (control/aiming.py); in our own mode predictive (issue 14), the eye's Kalman
   estimate (control/estimator.py) in place of the moving average and of the raw p_n, predicted
   over each actuator's latency, against the scanner as the commands in flight will have moved it
   (control/predictor.py);
4. plans the cycle's robot command on a Ruckig trajectory to the setpoint (clamped beforehand into
   the workspace and the stand-off, so that the planned path respects them too).
The safety supervisor then checks the command, and `accept()` takes back what actually left.

The robot's feedback is judged by the fault policy (`control/faults.py`): a fault that persists
latches and becomes the `fault` output, which withdraws until `clear_fault()`.

The patient's behaviour (issue 14, item 3; control/behaviour.py), in our modes where [behaviour]
enables it: a lost pupil while the eye cameras still see the target eye at its place is a blink —
BlinkHold: the robot holds (no step toward the eye; the supervisor still applies), the galvos and
the reference arm keep their last commands (the predictive estimate's aim frozen: under the lid
the eye hardly moves, and an extrapolation over a 250 ms gap would drift with the last frames'
velocity, for B-scans that are spoiled and re-acquired anyway); the pupil back within
`behaviour.blink_max_s` resumes TrackPupil at once. A longer closure, a head turn or the face
leaving withdraws (`withdrawal`: Recovery as if disarmed, until the patient is back or the
operator arms again).

The stand-off is guarded by two sensors, not one: every fresh pupil estimate (the pupil cameras look
through the objective, so their depth is measured from the scanner itself) gives the corneal apex
along x beside the eye cameras' estimate, and the nearer of the two bounds the approach. In
TrackPupil the two are cross-checked: when they disagree by more than
`safety.standoff_crosscheck_mm`, the scanner holds (it advances no further along +x; the
supervisor still backs it away from the nearer estimate) and the disagreement is reported; one that
lasts `safety.standoff_crosscheck_latch_s` latches as a fault.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from octbot.config import AIMING_MODES, COMPENSATED_MODE, PREDICTIVE_MODE, Config
from octbot.control.aiming import AimingCompensator
from octbot.control.axial_follow import eased_x_mm
from octbot.control.behaviour import BehaviourMonitor
from octbot.control.estimator import EyeEstimator, Measurement
from octbot.control.faults import FaultMonitor
from octbot.control.laws import MovingAverage, aiming, eye_setpoint, pupil_setpoint
from octbot.control.oct_axial import OctAxial
from octbot.control.oct_beam import BeamHistory, sag_mm
from octbot.control.predictor import ScannerPredictor
from octbot.control.safety import Command, SafetySupervisor
from octbot.control.state_machine import TrackingState, next_state
from octbot.control.trajectory import TrajectoryGenerator
from octbot.state import ApexMeasurement, EyeEstimate, PupilEstimate, RobotFeedback, Vec


@dataclass(frozen=True)
class ControlInput:
    """A snapshot of SharedState and of the operator's inputs, taken at `t_s`."""

    t_s: float
    robot: RobotFeedback | None
    eye: tuple[tuple[int, EyeEstimate] | None, ...]  # (sequence number, estimate) per eye camera
    pupil: tuple[int, PupilEstimate] | None
    armed: bool
    mode: str
    fault: str | None = None
    # how late the loop woke for this cycle: feedback that aged while the loop itself stalled
    # is the loop's delay (its watchdog's business), not the robot's
    loop_late_s: float = 0.0
    # the OCT's axial measurement of the apex (mode predictive only): (sequence number, sample)
    apex: tuple[int, ApexMeasurement] | None = None


@dataclass(frozen=True)
class ControlOutput:
    command: Command
    state: TrackingState
    mode: str
    armed: bool
    aligned: bool
    fault: str | None
    setpoint_mm: Vec
    error_mm: Vec | None  # the controller's own alignment error estimate (scanner frame)
    eye_x_mm: float | None  # the nearest cornea along x, for the stand-off check
    hold: str | None = None  # why the scanner holds its approach this cycle (None: it does not)
    withdrawal: str | None = None  # why the scanner withdraws for the patient's behaviour


# the eye's place for a blink hold: a camera's last frames averaged (≈0.2 s at 19 fps)
PLACE_FRAMES = 4
# a measurement's variance on an axis it does not measure (mm²: (1 m)², no weight at all)
UNMEASURED_VAR = 1e6
LATERAL = np.array([0.0, 1.0, 1.0])


def _finite(v: Vec | None) -> bool:
    # element-wise math.isfinite: a tenth of np.all(np.isfinite(v))'s cost on a 3-vector
    return v is not None and v.shape == (3,) and all(map(math.isfinite, v.tolist()))


class Controller:
    def __init__(self, cfg: Config, supervisor: SafetySupervisor) -> None:
        c = cfg.control
        self.cfg = cfg
        self.supervisor = supervisor
        self.state = TrackingState.RECOVERY
        self.trajectory = TrajectoryGenerator(
            c.period_s, c.max_speed_mm_s, c.max_accel_mm_s2, c.max_jerk_mm_s3,
            retreat_accel_mm_s2=c.retreat_accel_mm_s2,
        )
        self.faults = FaultMonitor(cfg)
        self.standoff_disagreements = 0  # cycles the two stand-off estimates disagreed
        self._disagree_since: float | None = None
        self._crosscheck_fault: str | None = None
        self._planner_fault: str | None = None
        self.average = MovingAverage(c.moving_average)
        self._seen: dict[int, int] = {}  # camera index -> last sequence number taken
        # camera index -> (capture time, target eye usable, nearest cornea x, target eye x) of
        # its last estimate
        self._judged: dict[int, tuple[float, bool, float | None, float | None]] = {}
        self._standoff = np.array([c.working_distance_mm, 0.0, 0.0])
        self._apex_to_pupil = np.array([c.apex_to_pupil_mm, 0.0, 0.0])
        self._recovery = np.array(c.recovery_mm)
        self._aligned_since: float | None = None
        self.aiming = AimingCompensator(c.compensation_window_s, c.compensation_diff_frames)
        # mode predictive (control/estimator.py, control/predictor.py)
        self.estimator = EyeEstimator(
            np.array(c.predictive_jerk_psd_mm2_s5), c.predictive_history_s,
            c.predictive_max_horizon_s, c.predictive_maneuver_gate_sigma,
            c.predictive_maneuver_q_factor, c.predictive_maneuver_hold_ms * 1e-3,
            noise_window_s=c.predictive_noise_window_s,
            noise_min_samples=c.predictive_noise_min_samples,
            maneuver_persist_frames=c.predictive_maneuver_persist_frames,
        )
        self.scanner = ScannerPredictor(
            c.predictive_robot_lag_ms * 1e-3, c.predictive_robot_tau_ms * 1e-3, c.period_s
        )
        # the robot follows a setpoint after its whole chain: transport, the cycle's ramp, the
        # servo's lag (the mean delay of the model), so the eye is predicted that far ahead
        self._robot_lead_s = self.scanner.dead_s + c.period_s + c.predictive_robot_tau_ms * 1e-3
        self._pupil_var = (np.array(c.predictive_pupil_noise_um) * 1e-3) ** 2
        self._eye_var = (np.array(c.predictive_eye_noise_um) * 1e-3) ** 2
        self._pupil_fed_seq: int | None = None
        self._pupil_fed_t: float | None = None
        self._pupil_depth: float | None = None
        self._robot_velocity = np.zeros(3)  # the eye velocity fed to the robot, low-passed
        self._robot_axial_mm: tuple[float, float] | None = None  # (t_s, the eased x setpoint)
        self._modelling = c.mode == PREDICTIVE_MODE  # the scanner's model is fed (this cycle)
        # the patient's behaviour (control/behaviour.py)
        self.behaviour = BehaviourMonitor(cfg.behaviour)
        self._hold_since: float | None = None
        # per eye camera (each has its own bias): its last target eye estimates, and their mean
        # when the hold began (the eye's place)
        self._recent_target: dict[int, deque[tuple[float, Vec]]] = {}
        self._hold_place: dict[int, Vec] | None = None
        self._last_aim: tuple[tuple[float, float], float] = ((0.0, 0.0), c.stage_neutral_mm)
        self.oct_axial = OctAxial(c)  # the OCT's apex depth into the estimate (issue 14 item 2)
        self._onset_coupled = c.predictive_onset_coupled
        if self._onset_coupled:
            self.estimator.coupled_from = (1, 2)
        self.oct_beam = BeamHistory(c.predictive_galvo_lead_ms * 1e-3)  # the beam on the cornea

    # ------------------------------------------------------------------------------ inputs
    def _take_eye_samples(self, inp: ControlInput) -> tuple[bool, float | None, float | None]:
        """Push new estimates of the target eye into the moving average; report whether the eye is
        found (a fresh, finite estimate), the nearest cornea's x in fresh estimates, and the target
        eye's nearest x. Each estimate is judged once, when it first appears (cameras run at
        19 fps, the loop at 250)."""
        c = self.cfg.control
        found = False
        nearest: float | None = None
        target_x: float | None = None
        for cam, item in enumerate(inp.eye):
            if item is None:
                continue
            seq, est = item
            if self._seen.get(cam) != seq:
                self._seen[cam] = seq
                self.behaviour.frame(cam, est)
                target = est.eye(c.target_eye)
                other = est.eye("right" if c.target_eye == "left" else "left")
                target_ok = _finite(target)
                if target_ok:
                    recent = self._recent_target.setdefault(cam, deque(maxlen=PLACE_FRAMES))
                    recent.append((est.t_s, np.asarray(target)))
                    self.average.push(np.asarray(target))
                    if inp.mode == PREDICTIVE_MODE and not self._pupil_led(est.t_s):
                        self.estimator.add(Measurement(
                            est.t_s, np.asarray(target), self._eye_var, source=f"eye{cam}"
                        ))
                xs = [float(e[0]) for e in (target, other) if e is not None and _finite(e)]
                tx = float(target[0]) if target_ok else None  # type: ignore[index]
                self._judged[cam] = (est.t_s, target_ok, min(xs) if xs else None, tx)
            t_capture, target_ok, x, tx = self._judged[cam]
            if inp.t_s - t_capture <= c.eye_lost_after_s:
                found = found or target_ok
                if x is not None:
                    nearest = x if nearest is None else min(nearest, x)
                if tx is not None:
                    target_x = tx if target_x is None else min(target_x, tx)
        return found, nearest, target_x

    def _pupil_error(self, inp: ControlInput) -> Vec | None:
        """p: the corneal apex relative to the focal point, from the pupil estimate (scanner frame),
        or None when the pupil is lost (not found, stale or non-finite)."""
        if inp.pupil is None:
            return None
        _, est = inp.pupil
        if not est.found or inp.t_s - est.t_s > self.cfg.control.pupil_lost_after_s:
            return None
        if not _finite(est.position_mm):
            return None
        return est.position_mm - self._apex_to_pupil

    # -------------------------------------------------------------------------------- step
    def step(self, inp: ControlInput) -> ControlOutput | None:
        """One control cycle. None until the robot has reported where it is."""
        c = self.cfg.control
        robot = inp.robot
        robot_ok = robot is not None and _finite(robot.position_mm) and _finite(robot.velocity_mm_s)
        if not self.trajectory.started:
            if not robot_ok:
                return None  # nothing to start from until the robot says where it is
            assert robot is not None
            self.trajectory.reset(robot.position_mm)
            self.supervisor.reset(robot.position_mm)
        # judged every cycle, latched or not: `causes` must stay current for clear_fault
        latched = self.faults.judge(inp.t_s, robot, inp.loop_late_s)
        if self.trajectory.consecutive_errors >= self.cfg.safety.planner_fault_cycles:
            self._planner_fault = self._planner_fault or (
                f"trajectory planner failed {self.trajectory.consecutive_errors} cycles in a row "
                f"({self.trajectory.last_error})"
            )
        fault = inp.fault or latched or self._crosscheck_fault or self._planner_fault
        # the scanner's model runs in mode predictive only (≈40 µs a cycle here, for nothing in
        # the paper's modes); entering the mode restarts it from the next command that leaves
        self._modelling = inp.mode == PREDICTIVE_MODE
        if not self._modelling and self.scanner.started:
            self.scanner.stop()
        if robot_ok:
            self.aiming.add_robot(robot.t_s, robot.position_mm)  # type: ignore[union-attr]
            if self._modelling:
                self.scanner.feedback(robot.t_s, robot.position_mm)  # type: ignore[union-attr]

        eye_found, nearest_x, target_cam_x = self._take_eye_samples(inp)
        p = self._pupil_error(inp)
        if p is None:
            self.aiming.reset_eye()
        else:
            self.aiming.add_pupil(inp.pupil[1].t_s, p)  # type: ignore[index]
        use_pupil = inp.mode != "eye"
        pupil_near = p is not None and math.hypot(p[1], p[2]) <= c.pupil_near_mm
        armed = inp.armed and fault is None
        judged = self.cfg.behaviour.applies(inp.mode)
        withdrawal: str | None = None
        hold_ok = False
        if judged:
            held_s = None if self._hold_since is None else inp.t_s - self._hold_since
            withdrawal = self.behaviour.judge(
                inp.t_s, armed=armed, eye_found=eye_found, held_s=held_s
            )
            # a blink is the tracker reporting no pupil, frame after frame; a tracker gone
            # silent is a failed device, not a blink (Fig. 4's rule then: TrackEye)
            no_pupil = (
                inp.pupil is not None
                and not inp.pupil[1].found
                and inp.t_s - inp.pupil[1].t_s <= c.pupil_lost_after_s
            )
            hold_ok = withdrawal is None and no_pupil and self._eye_in_place(inp.t_s)
        prev_state = self.state
        self.state = next_state(
            self.state,
            armed=armed and withdrawal is None,
            eye_found=eye_found,
            pupil_found=p is not None,
            pupil_near=pupil_near,
            use_pupil=use_pupil,
            hold_ok=hold_ok,
        )
        if self.state is TrackingState.BLINK_HOLD:
            if prev_state is not TrackingState.BLINK_HOLD:
                self._hold_since = inp.t_s
        else:
            self._hold_since = None
        if judged and self.state is TrackingState.TRACK_PUPIL:
            self.behaviour.engage()
        if self.state is TrackingState.RECOVERY and not eye_found:
            self.average.clear()  # stale samples must not steer the next approach
            self._reset_estimate()
        predictive = inp.mode == PREDICTIVE_MODE
        # the OCT's apex only while the beam is aimed near the apex (the galvos' aim within
        # predictive_oct_beam_offset_mm of the pupil's apex, control/oct_beam.py): off it the
        # B-scan's surface is deeper by the cornea's sag (taken off), farther off the sclera, the
        # iris or the lens
        beam = (self.oct_beam.pupil(inp.pupil[1].t_s, float(p[1]), float(p[2]))  # type: ignore[index]
                if predictive and p is not None else None)
        on_apex = beam is not None and math.hypot(*beam) <= c.predictive_oct_beam_offset_mm
        if predictive and on_apex and robot_ok and inp.apex is not None and (
            self.estimator.initialized
        ):
            off = self.oct_beam.offset_at(inp.apex[1].t_s) or beam
            sag = sag_mm(off[0], off[1], c.predictive_oct_cornea_radius_mm)  # type: ignore[index]
            self.oct_axial.take(inp.apex, self.estimator, self._scanner_at, robot,  # type: ignore[arg-type]
                                sag_mm=sag)
        elif predictive and not on_apex:
            self.oct_axial.release()
        if predictive:
            self.oct_axial.tune(self.estimator, inp.t_s)
        if predictive and pupil_near and robot_ok:
            self._take_pupil(inp, p, robot)  # type: ignore[arg-type]

        galvo = (0.0, 0.0)
        stage = c.stage_neutral_mm
        error: Vec | None = None
        hold: str | None = None
        r_actual = robot.position_mm if robot_ok else None  # type: ignore[union-attr]
        if p is not None and r_actual is not None:
            # the pupil cameras' corneal apex bounds the approach in every state, beside the eye
            # cameras' estimate: whichever is nearer
            apex_x = float(r_actual[0] + c.working_distance_mm + p[0])
            nearest_x = apex_x if nearest_x is None else min(nearest_x, apex_x)
        match self.state:
            case TrackingState.RECOVERY:
                setpoint = self._recovery
            case TrackingState.TRACK_EYE:
                mean = self.average.mean()
                assert mean is not None  # eye found implies at least one sample
                setpoint = eye_setpoint(mean, self._standoff)
                if predictive:
                    setpoint = self._robot_setpoint(inp.t_s, setpoint)
                if r_actual is not None:
                    error = setpoint - r_actual
            case TrackingState.BLINK_HOLD:
                # hold where the last command left the scanner; the aim as it was
                assert self.trajectory.position_mm is not None
                setpoint = self.trajectory.position_mm.copy()
                galvo, stage = self._last_aim
                assert self._hold_since is not None
                hold = (
                    f"blink: pupil lost {inp.t_s - self._hold_since:.2f} s, eye in place; holding"
                )
            case TrackingState.TRACK_PUPIL:
                assert p is not None and r_actual is not None
                setpoint = pupil_setpoint(r_actual, p, c.kp)
                if predictive:
                    setpoint = self._robot_setpoint(inp.t_s, setpoint)
                error = p
                hold = self._crosscheck(inp.t_s, apex_x, target_cam_x)
                if hold is not None:
                    # advance no further toward the patient; lateral tracking goes on
                    assert self.trajectory.position_mm is not None
                    setpoint = setpoint.copy()
                    setpoint[0] = min(setpoint[0], self.trajectory.position_mm[0])
                if inp.mode in AIMING_MODES:
                    # the paper's pupil+aiming: p_n fed forward as it is, whatever any setting
                    aim = p
                    if inp.mode == COMPENSATED_MODE and robot is not None:
                        aim = self.aiming.compensate(
                            p,
                            inp.pupil[1].t_s,  # type: ignore[index]
                            inp.t_s,
                            robot.t_s,
                            robot.position_mm,
                            robot.velocity_mm_s,
                            c.compensation_lead_ms * 1e-3,
                        )
                    galvo, stage = aiming(aim, c.stage_neutral_mm)
                elif predictive:
                    galvo, stage = aiming(self._predicted_aim(inp.t_s, p), c.stage_neutral_mm)

        if self.state is not TrackingState.TRACK_PUPIL:
            self._disagree_since = None
        else:
            self._last_aim = (galvo, stage)
        if predictive:
            self.oct_beam.sent(inp.t_s, galvo)
        aligned = self._aligned(inp.t_s, error, inp.mode)
        target = self.supervisor.allowed_target(setpoint, nearest_x)
        proposed = self.trajectory.next(target)
        if self.state is TrackingState.BLINK_HOLD:
            proposed = self.trajectory.no_advance_x(proposed)
        return ControlOutput(
            command=Command(proposed, galvo, stage),
            state=self.state,
            mode=inp.mode,
            armed=armed,
            aligned=aligned,
            fault=fault,
            setpoint_mm=setpoint,
            error_mm=error,
            eye_x_mm=nearest_x,
            hold=hold,
            withdrawal=withdrawal,
        )

    def _eye_in_place(self, t_s: float) -> bool:
        """Each eye camera's newest estimate of the target eye within
        `behaviour.blink_eye_still_mm` of that camera's mean of its last frames when the pupil
        was lost (taken then, at the hold's start), and at least one of them fresh: a blink, not
        an eye that moved away. Per camera, because each camera's bias is its own (Table I:
        0.6–0.8 mm axially), which a mean over both would mix into the comparison."""
        if self.state is not TrackingState.BLINK_HOLD or self._hold_place is None:
            self._hold_place = {
                cam: np.mean([x for _, x in q], axis=0)
                for cam, q in self._recent_target.items() if q
            }
        fresh = False
        for cam, place in self._hold_place.items():
            t_last, last = self._recent_target[cam][-1]
            if t_s - t_last > self.cfg.control.eye_lost_after_s:
                continue
            fresh = True
            if float(np.linalg.norm(last - place)) > self.cfg.behaviour.blink_eye_still_mm:
                return False
        return fresh

    # ---------------------------------------------------------------------- mode predictive
    def _reset_estimate(self) -> None:
        self.estimator.reset()
        self.oct_axial.reset()
        self.oct_beam.reset()
        self._pupil_fed_seq = None
        self._pupil_fed_t = None
        self._pupil_depth = None
        self._robot_velocity = np.zeros(3)
        self._robot_axial_mm = None

    def _take_pupil(self, inp: ControlInput, p: Vec, robot: RobotFeedback) -> None:
        """A new pupil frame into the estimate: the apex in the robot frame, from the scanner where
        it was when the frame was taken."""
        assert inp.pupil is not None
        seq, est = inp.pupil
        if seq == self._pupil_fed_seq:
            return
        self._pupil_fed_seq = seq
        t_c = est.t_s
        scanner = self._scanner_at(t_c, robot)
        if scanner is None:
            return
        # after a gap the pupil re-acquires where the eye cameras' biased estimate may not be
        gap = self._pupil_fed_t is None or t_c - self._pupil_fed_t > (
            self.cfg.control.pupil_lost_after_s
        )
        apex = scanner + self._standoff + p
        # the depth is the offset camera's, from an older frame, and held until its next one
        # (140 of the 230 fps): laterally the inline frame at t_c; axially a new depth only, at
        # the offset frame's own time. A held depth fused again as new would read as motion.
        lateral_var = self._pupil_var.copy()
        lateral_var[0] = UNMEASURED_VAR
        if self.estimator.add(
            Measurement(t_c, apex, lateral_var, reset_position=gap, source="pupil")
        ):
            self._pupil_fed_t = t_c if self._pupil_fed_t is None else max(self._pupil_fed_t, t_c)
        if gap or p[0] != self._pupil_depth:
            self._pupil_depth = float(p[0])
            axial_var = np.full(3, UNMEASURED_VAR)
            axial_var[0] = self._pupil_var[0]
            t_depth = t_c - self.cfg.control.predictive_pupil_depth_age_ms * 1e-3
            # the OCT leading the axis: the pupil's depth at its accuracy (control/oct_axial.py)
            if not (self._onset_coupled and self.estimator.maneuvering(0, t_c)):
                axial_var[0] = self.oct_axial.pupil_depth_var(t_depth, axial_var[0])
            # the scanner where it was then: a moving robot would otherwise read as eye motion,
            # which the robot, following the estimate, would then chase
            at_depth = self._scanner_at(t_depth, robot)
            if at_depth is not None:
                depth_apex = at_depth + self._standoff + p
                self.estimator.add(Measurement(t_depth, depth_apex, axial_var, source="pupil"))

    def _pupil_led(self, t_s: float) -> bool:
        """Whether the pupil tracker was feeding the estimate at `t_s`: then the eye cameras'
        frames are left out. Their Table I accuracy (≈0.3 mm laterally, 0.6–0.8 mm axially, mostly
        bias) is 25–50× the pupil tracker's: they would add bias, not information."""
        t = self._pupil_fed_t
        return t is not None and t_s <= t + self.cfg.control.pupil_lost_after_s

    def _scanner_at(self, t_s: float, robot: RobotFeedback) -> Vec | None:
        """The scanner at a frame's capture: its feedback interpolated, or for a frame newer than
        the feedback, the predictor's."""
        return self.aiming.robot_at(t_s) if t_s <= robot.t_s else self.scanner.predict(t_s)

    def _robot_setpoint(self, t_s: float, fallback: Vec) -> Vec:
        """The eye where it will be when a setpoint sent now has acted (the robot's chain, as the
        predictor models it), less the stand-off. The velocity fed forward is the sustained one,
        low-passed over control.predictive_robot_velocity_tau_s: the galvos take the fast motion,
        and a 60 ms lead on a step's or a 20 Hz sine's velocity would only throw the robot past
        the eye (measured: a 2.2 mm overshoot after a 5 mm step with a 60 ms low-pass)."""
        pred = self.estimator.predict(t_s, order=1)
        if pred is None:
            return fallback
        pos, vel = pred
        # lateral only: along x, toward the patient, the scanner follows the estimate's position
        # and advances on no prediction; the reference arm takes the axial motion meanwhile
        vel = vel * LATERAL
        c = self.cfg.control
        a = c.period_s / (c.predictive_robot_velocity_tau_s + c.period_s)
        self._robot_velocity = self._robot_velocity + a * (vel - self._robot_velocity)
        sp = pos + self._robot_velocity * self._robot_lead_s - self._standoff
        # eased, both ways (control/axial_follow.py): the reference arm cannot reverse as fast
        # as the robot catches up a pursuit's onset; the stand-off stays the supervisor's
        # (restarted where the last cycle did not ease: another state's setpoint came between)
        last = self._robot_axial_mm
        prev = last[1] if last is not None and t_s - last[0] <= 1.5 * c.period_s else None
        x = eased_x_mm(prev, float(sp[0]), c.period_s, c.predictive_robot_axial_tau_ms * 1e-3)
        self._robot_axial_mm = (t_s, x)
        sp[0] = x
        return sp

    def _predicted_aim(self, t_s: float, p: Vec) -> Vec:
        """The apex relative to the focal point when the galvo offset (y, z) and the stage (x)
        written now are in effect: the eye's estimate there against the scanner's prediction
        there. p (as measured) where either is unavailable."""
        c = self.cfg.control
        out = p.copy()
        leads = ((c.predictive_galvo_lead_ms, (1, 2)), (c.predictive_stage_lead_ms, (0,)))
        for lead_ms, axes in leads:
            t = t_s + lead_ms * 1e-3
            eye = self.estimator.predict(t, order=2)
            scanner = self.scanner.predict(t)
            if eye is None or scanner is None:
                continue
            aim = eye[0] - self._standoff - scanner
            for i in axes:
                out[i] = aim[i]
        return out

    def axial_estimate_mm(self, t_s: float) -> float | None:
        """The apex relative to the focal point along x at `t_s` as mode predictive estimates it
        (the eye's estimate against the scanner's prediction): what the reference arm nulls.
        None outside the mode or before its estimate starts."""
        if not self._modelling:
            return None
        eye = self.estimator.predict(t_s, order=2)
        scanner = self.scanner.predict(t_s)
        if eye is None or scanner is None:
            return None
        return float(eye[0][0] - self._standoff[0] - scanner[0])

    def _crosscheck(self, t_s: float, apex_x: float, camera_x: float | None) -> str | None:
        """The pupil cameras' apex against the eye cameras' cornea (both along x, robot frame): a
        reason to hold when they disagree beyond the margin; a latched fault when that lasts."""
        s = self.cfg.safety
        if camera_x is None or abs(camera_x - apex_x) <= s.standoff_crosscheck_mm:
            self._disagree_since = None
            return None
        self.standoff_disagreements += 1
        if self._disagree_since is None:
            self._disagree_since = t_s
        why = (
            f"stand-off estimates disagree: pupil cameras {apex_x:.1f} mm, eye cameras "
            f"{camera_x:.1f} mm"
        )
        if t_s - self._disagree_since >= s.standoff_crosscheck_latch_s and (
            self._crosscheck_fault is None
        ):
            self._crosscheck_fault = why
        return why

    def clear_fault(self) -> None:
        """Clear the latched faults of the controller's own policy (robot feedback, stand-off
        cross-check). Raises ValueError with the reason while a cause persists."""
        if self.trajectory.consecutive_errors:
            raise ValueError(f"cannot clear the fault: {self.trajectory.last_error} (still)")
        self.faults.clear()
        self._crosscheck_fault = None
        self._planner_fault = None
        self._disagree_since = None

    @property
    def planner_errors(self) -> int:
        return self.trajectory.planner_errors

    def _aligned(self, t_s: float, error: Vec | None, mode: str) -> bool:
        """Aligned: in the mode's final state with the controller's own error within tolerance
        (lateral and axial), held for `aligned_hold_s`."""
        c = self.cfg.control
        final = TrackingState.TRACK_EYE if mode == "eye" else TrackingState.TRACK_PUPIL
        ok = (
            self.state is final
            and error is not None
            and math.hypot(error[1], error[2]) <= c.aligned_tolerance_mm
            and abs(error[0]) <= c.aligned_axial_tolerance_mm
        )
        if not ok:
            self._aligned_since = None
            return False
        if self._aligned_since is None:
            self._aligned_since = t_s
        return t_s - self._aligned_since >= c.aligned_hold_s - 1e-9

    def run_step(self, inp: ControlInput) -> ControlOutput | None:
        """`step` plus the supervisor's check and the hand-back of what left: the whole cycle."""
        out = self.step(inp)
        if out is None:
            return None
        safe = self.supervisor.check(inp.t_s, out.command, out.eye_x_mm)
        self.trajectory.accept(safe.robot_mm, out.command.robot_mm)
        self.faults.note_command(safe.robot_mm)
        self._sent(inp.t_s, safe.robot_mm)
        return dataclasses.replace(out, command=safe)

    def _sent(self, t_s: float, robot_mm: Vec) -> None:
        """The command that left, into the scanner's model (it predicts from what was sent)."""
        if not self._modelling:
            return
        if not self.scanner.started:
            self.scanner.reset(t_s, robot_mm)
        self.scanner.sent(t_s, robot_mm)

    def hold(self, t_s: float, fault: str, mode: str) -> ControlOutput | None:
        """The cycle's output when `step` itself failed: the last safe command, held (galvos
        centred, the stage at neutral), with `fault` set. The caller latches the fault, so the
        next cycle withdraws through the ordinary path (Recovery, Ruckig, the supervisor)."""
        if not self.trajectory.started:
            return None
        c = self.cfg.control
        # what the failed step may have left half-updated is not to steer the next approach
        self.average.clear()
        self.aiming.reset_eye()
        self._reset_estimate()
        held = self.trajectory.hold()
        cmd = self.supervisor.check(t_s, Command(held, (0.0, 0.0), c.stage_neutral_mm), None)
        self.trajectory.accept(cmd.robot_mm, cmd.robot_mm)
        self.faults.note_command(cmd.robot_mm)
        self._modelling = mode == PREDICTIVE_MODE
        self._sent(t_s, cmd.robot_mm)
        return ControlOutput(
            command=cmd,
            state=self.state,
            mode=mode,  # the operator's, as `step` reports it
            armed=False,
            aligned=False,
            fault=fault,
            setpoint_mm=held,
            error_mm=None,
            eye_x_mm=None,
        )
