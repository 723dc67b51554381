"""TOML → typed, frozen, validated configuration.

The built-in simulated rig (`configs/sim.toml`, packaged with octbot) holds every value, its unit
and its source. A user's file may hold only some keys: it is laid over the built-in one. Validation
happens once, on load: an unknown key, a wrong type or an out-of-range value is one `ConfigError`
naming the key and the file. The ranges come from the hardware and physics (SPEC §1, datasheets, or
"assumed, because ..." beside each bound), and no file may bring the objective closer to the cornea
than `STANDOFF_FLOOR_MM`. A file that is no config (a directory, a pipe, binary, oversized) is
refused by name before it is parsed.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import stat
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

log = logging.getLogger("octbot.config")

Vec3 = tuple[float, float, float]
# The paper's three modes (§III: "eye", "pupil", "pupil+aiming", exactly as it defines them: in
# pupil+aiming the error p_n is fed forward as it is) and one of our own, under its own name:
# "pupil+aiming+compensated" feeds forward p_n as expected when the galvos apply it
# (control/aiming.py); and "predictive" (issue 14): a Kalman estimate of the eye, latency
# compensation of the robot and the aiming chain on it, and the eye's velocity fed forward
# (control/estimator.py, control/predictor.py). No setting changes what the paper's three do
# (SPEC §2).
Mode = Literal["eye", "pupil", "pupil+aiming", "pupil+aiming+compensated", "predictive"]
MODES: tuple[str, ...] = get_args(Mode)
PAPER_MODES: tuple[str, ...] = ("eye", "pupil", "pupil+aiming")
AIMING_MODES: tuple[str, ...] = ("pupil+aiming", "pupil+aiming+compensated")
COMPENSATED_MODE = "pupil+aiming+compensated"
PREDICTIVE_MODE = "predictive"


class ConfigError(ValueError):
    """A configuration problem, already phrased for the operator (key and file named)."""


def bounds(
    *, ge: float | None = None, gt: float | None = None, le: float | None = None
) -> dict[str, Any]:
    """Field metadata: the allowed range of a number (or of each element of a vector)."""
    return {"ge": ge, "gt": gt, "le": le}


def _f(**kw: Any) -> Any:
    return field(metadata=bounds(**kw))


# --------------------------------------------------------------------------------------- control
# The objective must never come within this of the cornea, whatever a config says: the minimum
# stand-off (control.working_distance_mm − safety.standoff_margin_mm) may not fall below it. The
# built-in rig gives 93 − 20 = 73 mm (paper §III-A working distance, assumed margin).
STANDOFF_FLOOR_MM = 60.0

# SPEC §1: the robot's workspace, 200 × 300 × 150 mm (x, y, z); a config's box may be smaller.
WORKSPACE_SIZE_MM: Vec3 = (200.0, 300.0, 150.0)

# Robot-frame coordinates beyond this are typos: an IRB 120 reaches 580 mm (ABB product
# specification), so nothing it can reach lies 1 m from its base. (Vectors take `field` rather
# than `_f`: ruff's RUF009 knows that `field` shares no default.)
_REACH_MM = 1000.0
_IN_REACH = bounds(ge=-_REACH_MM, le=_REACH_MM)


@dataclass(frozen=True)
class ControlConfig:
    mode: Mode
    kp: float = _f(gt=0, le=1)
    moving_average: int = _f(ge=1, le=1000)
    max_speed_mm_s: float = _f(gt=0, le=100)  # SPEC §1: never above 100 mm/s per axis
    # ≈1 g: the IRB 120 itself tops out at ≈28 m/s² at the TCP (ABB product specification), and
    # next to a face more than 1 g is a blow, not a motion (assumed, patient comfort)
    max_accel_mm_s2: float = _f(gt=0, le=10_000)
    # 1e6 mm/s³ ramps to that 1 g in 10 ms (2.5 EGM cycles); a larger limit changes nothing at a
    # 4 ms cycle (2.5e6 already reaches 1 g within one cycle) and only lets the trajectory jolt
    max_jerk_mm_s3: float = _f(gt=0, le=1e6)
    # away from the patient only (−x); the same 1 g ceiling
    retreat_accel_mm_s2: float = _f(gt=0, le=10_000)
    auto_arm: bool
    # EGM takes a setpoint every 4 ms at most (250 Hz, SPEC §1), so a shorter cycle only repeats
    # itself; the 1 ms floor still lets a faster loop be benchmarked but refuses periods no loop can
    # keep (1e-7 s was 20 million missed cycles a second). Above 100 ms it no longer follows an eye.
    period_s: float = _f(ge=0.001, le=0.1)
    # objective to focal plane: 93 mm on the rig (SPEC §1); 20–300 mm spans the objectives an
    # anterior-segment scanner can use (assumed: shorter touches the lashes, longer needs a lens
    # wider than the 2 in. one)
    working_distance_mm: float = _f(ge=20, le=300)
    apex_to_pupil_mm: float = _f(ge=0, le=10)
    target_eye: Literal["left", "right"]
    eye_lost_after_s: float = _f(gt=0)
    pupil_lost_after_s: float = _f(gt=0)
    robot_stale_after_s: float = _f(gt=0)
    pupil_near_mm: float = _f(gt=0)
    recovery_mm: Vec3 = field(metadata=_IN_REACH)
    stage_neutral_mm: float = _f(ge=0, le=150)  # within the stage's 150 mm travel (SPEC §1)
    # mode pupil+aiming+compensated only (control/aiming.py); the paper's modes never read these.
    # The lead is the controller's own figure for the galvo path (what a calibration on the rig
    # measures), never the simulator's: p_n is expressed for now + lead. 100 ms is no aiming.
    compensation_lead_ms: float = _f(ge=0, le=100)
    # the eye's velocity: median of finite differences over this span of pupil samples, each
    # difference `compensation_diff_frames` frames apart (≥ 1 frame; 1 s would be no prediction)
    compensation_window_s: float = _f(gt=0, le=1)
    compensation_diff_frames: int = _f(ge=1, le=100)
    # mode predictive only (control/estimator.py, control/predictor.py); the other modes never
    # read these. The Kalman filter's white-jerk spectral density per axis x, y, z (mm²/s⁵; 0
    # would be a rigid constant acceleration for ever)
    predictive_jerk_psd_mm2_s5: Vec3 = field(metadata=bounds(gt=0, le=1e12))
    # a measurement this many σ from the prediction is a manoeuvre: the axis' jerk noise × factor
    predictive_maneuver_gate_sigma: float = _f(gt=0, le=100)
    predictive_maneuver_q_factor: float = _f(ge=1, le=1e9)
    predictive_maneuver_hold_ms: float = _f(ge=0, le=1000)
    # the noise each tracker actually shows, learned from its innovations (control/
    # innovation_noise.py), for the manoeuvre gate's σ: a running median over this window (0: not
    # learned), acting once it holds this many of a tracker's measurements
    predictive_noise_window_s: float = _f(ge=0, le=60)
    predictive_noise_min_samples: int = _f(ge=1, le=100_000)
    # ... and a manoeuvre too: this many measurements in a row beyond the gate of the configured
    # noise, on one side (0: never by persistence)
    predictive_maneuver_persist_frames: int = _f(ge=0, le=1000)
    # the trackers' measurement noise (1σ, per robot-frame axis x, y, z), µm
    predictive_pupil_noise_um: Vec3 = field(metadata=bounds(gt=0, le=10_000))
    predictive_eye_noise_um: Vec3 = field(metadata=bounds(gt=0, le=10_000))
    # how much older the pupil tracker's depth (its offset camera's frame) is than its lateral
    # position (the inline frame's)
    predictive_pupil_depth_age_ms: float = _f(ge=0, le=100)
    # measurements kept for late ones to be fused by their timestamps (≤ 1 s: a frame older than
    # that describes another eye position)
    predictive_history_s: float = _f(gt=0, le=1)
    # the longest extrapolation past the newest measurement
    predictive_max_horizon_s: float = _f(ge=0, le=1)
    # the robot's chain as the controller models it: its 5 % onset lag and its servo's lag
    predictive_robot_lag_ms: float = _f(ge=0, le=500)
    predictive_robot_tau_ms: float = _f(ge=0, le=200)
    # the eye velocity fed forward to the robot: low-passed with this time constant
    predictive_robot_velocity_tau_s: float = _f(ge=0, le=10)
    # from the write to the offset / the stage's position being in effect
    predictive_galvo_lead_ms: float = _f(ge=0, le=100)
    predictive_stage_lead_ms: float = _f(ge=0, le=200)
    # the OCT's axial measurement of the apex (issue 14 item 2; state.apex, oct/apex.py) fused as
    # the estimate's x, with this noise (1σ, µm; 1 mm would be no better than the pupil tracker);
    # while it found the apex within `predictive_oct_lost_after_s`, the x axis takes the jerk
    # density `predictive_oct_jerk_psd_mm2_s5` (control/oct_axial.py)
    predictive_oct_axial: bool
    predictive_oct_noise_um: float = _f(gt=0, le=1000)
    predictive_oct_lost_after_s: float = _f(gt=0, le=1)
    predictive_oct_jerk_psd_mm2_s5: float = _f(gt=0, le=1e12)
    # the pupil tracker's depth noise while the OCT leads (its accuracy: bias included), µm
    predictive_oct_pupil_noise_um: float = _f(gt=0, le=10_000)
    # an apex farther than this from the estimate is another surface, not fused
    predictive_oct_gate_mm: float = _f(gt=0, le=10)
    # ... and none while the beam lies farther than this from the apex (laterally; the galvos'
    # aim against the pupil, control/oct_beam.py), whose sag off the apex, on a cornea of
    # `predictive_oct_cornea_radius_mm`, is taken off the measurement
    predictive_oct_beam_offset_mm: float = _f(gt=0, le=15)
    predictive_oct_cornea_radius_mm: float = _f(gt=1, le=50)
    # a lateral manoeuvre raises x's too, and the pupil's depth then counts at its precision
    predictive_onset_coupled: bool
    # the robot's x setpoint low-passed with this time constant (0: not; control/axial_follow.py)
    predictive_robot_axial_tau_ms: float = _f(ge=0, le=1000)
    aligned_tolerance_mm: float = _f(gt=0)
    aligned_axial_tolerance_mm: float = _f(gt=0)
    aligned_hold_s: float = _f(ge=0)


# ------------------------------------------------------------------------------------- behaviour
# Patient behaviour (issue 14, item 3; control/behaviour.py): a blink holds, a long closure, a head
# turn or the face leaving withdraws. Our modes only, one switch each: the paper's three keep
# Fig. 4 (a lost pupil drops to TrackEye), so that the experiments show the difference.
@dataclass(frozen=True)
class BehaviourConfig:
    predictive: bool  # in mode predictive
    compensated: bool  # in mode pupil+aiming+compensated
    # the longest pupil loss held as a blink; longer is an eye closed, and withdraws (≤ 5 s: a
    # longer hold beside an eye nobody sees is no hold but a scanner left at the face)
    blink_max_s: float = _f(gt=0, le=5)
    # the eye cameras' target eye within this of its place when the pupil was lost: a blink (the
    # cornea moves little under the lid); beyond it the eye has moved and the pupil was lost to it
    blink_eye_still_mm: float = _f(gt=0, le=20)
    # a head turn: the inter-apex vector's yaw beyond this from its value at alignment
    head_turn_deg: float = _f(gt=0, le=90)
    head_turn_reference_frames: int = _f(ge=1, le=100)  # ... averaged over a camera's last frames
    # ... or one eye out of a camera's view (the other in it) for this many frames in a row
    eye_missing_frames: int = _f(ge=1, le=100)
    # after a withdrawal: re-approach by itself once the patient is back (both eyes seen, the
    # head within head_turn_deg) for reapproach_settle_s; false: the operator arms again
    auto_reapproach: bool
    reapproach_settle_s: float = _f(ge=0, le=60)
    # spoiled B-scans (the control status not TrackPupil) are re-acquired after the volume's last
    # slot, with this many before each spoiled run (the status learns of a lid late), at most
    # `reacquire_max_fraction` of the volume more (past it the volume is incomplete)
    reacquire_margin_bscans: int = _f(ge=0, le=64)
    reacquire_max_fraction: float = _f(ge=0, le=4)

    def applies(self, mode: str) -> bool:
        return (mode == PREDICTIVE_MODE and self.predictive) or (
            mode == COMPENSATED_MODE and self.compensated
        )


@dataclass(frozen=True)
class SafetyConfig:
    workspace_min_mm: Vec3 = field(metadata=_IN_REACH)
    workspace_max_mm: Vec3 = field(metadata=_IN_REACH)
    standoff_margin_mm: float = _f(ge=0)  # and the stand-off floor (STANDOFF_FLOOR_MM)
    galvo_range_mm: float = _f(gt=0, le=15)  # SPEC §1: ±15 mm field of view
    # reference-arm travel: 150 mm (Zaber A-LSQ150D-E01, SPEC §1)
    stage_min_mm: float = _f(ge=0, le=150)
    stage_max_mm: float = _f(ge=0, le=150)
    # the fault policy (control/faults.py; values argued in sim.toml)
    fault_debounce_cycles: int = _f(ge=0, le=25)
    following_window_s: float = _f(gt=0, le=2)
    following_margin_mm: float = _f(gt=0, le=20)
    standoff_crosscheck_mm: float = _f(gt=0, le=30)
    standoff_crosscheck_latch_s: float = _f(ge=0, le=5)
    planner_fault_cycles: int = _f(ge=1, le=250)


# -------------------------------------------------------------------------------------- tracking
@dataclass(frozen=True)
class EyeCameraPose:
    position_mm: Vec3
    look_at_mm: Vec3


@dataclass(frozen=True)
class TrackingConfig:
    """What the trackers know of the rig besides the camera calibrations (values, units and
    sources in `[tracking]` of sim.toml). The scanner's body: an axis-aligned box relative to the
    tool point (the objective's front face) in the tool frame, which is the robot frame translated
    (the robot holds the scanner's orientation fixed), so that the eye tracker can drop the depth
    pixels that fall on it. The rig's own copy (from CAD), never the simulator's."""

    scanner_box_min_mm: Vec3
    scanner_box_max_mm: Vec3
    scanner_margin_mm: float = _f(ge=0, le=50)
    # the wrong-eye guard (tracking/camera_tasks.py): a pupil this far (lateral, mm) from where the
    # eye trackers put the target eye is another eye
    pupil_far_mm: float = _f(gt=0, le=60)
    pupil_axial_range_mm: float = _f(gt=0, le=50)  # depth the pupil tracker reports (± focal plane)
    # the cameras as calibrated (what the trackers know; `octbot calibrate cameras` writes the eye
    # cameras' poses): the eye cameras' poses in the robot frame (their intrinsics come with their
    # frames); the pupil cameras' geometry in the scanner frame (tracking/pupil_geometry.py)
    eye_camera_left: EyeCameraPose
    eye_camera_right: EyeCameraPose
    pupil_inline_size_px: tuple[int, int]  # (width, height) of its images
    pupil_inline_half_field_y_mm: float = _f(gt=0, le=50)
    pupil_offset_size_px: tuple[int, int]
    pupil_offset_position_mm: Vec3
    pupil_offset_focal_px: float = _f(gt=0)
    # frame checks (tracking/frame_checks.py), each a "lost" for the frame it finds
    frozen_after_frames: int = _f(ge=2, le=1000)
    eye_frame_max_age_s: float = _f(gt=0, le=5)
    pupil_frame_max_age_s: float = _f(gt=0, le=5)


# ------------------------------------------------------------------------------------------- sim
# How a head can move, for the simulated motion and the motion profile CSV (sim/motion.py):
# - speed: a startled head's lunge peaks well under 1 m/s (assumed, of the order of a fast reach);
#   a faster row is a teleport, not a head. A step like the paper's §V (≈5 mm) is still 5 mm in
#   5 ms, about one 4 ms control cycle.
# - displacement: the workspace is 200 × 300 × 150 mm (SPEC §1): an eye 200 mm from its start has
#   left it.
# - acceleration: 5 g (assumed): a stage carrying a mannequin head, or a head's own start, stays
#   well under it; beyond it the motion is a blow, and a larger number is a typo.
# - time: an hour of virtual time; the paper's protocols run for seconds to minutes (assumed).
HEAD_MAX_SPEED_MM_S = 1000.0
HEAD_MAX_ACCEL_MM_S2 = 50_000.0
HEAD_MAX_DISPLACEMENT_MM = 200.0
MAX_RUN_S = 3600.0


@dataclass(frozen=True)
class HeadConfig:
    position_mm: Vec3
    ipd_mm: float = _f(gt=0, le=100)
    apex_to_pupil_mm: float = _f(ge=0, le=10)


# Physiologic motion (sim/motion.py): the bands of a head's involuntary motion lie far below this
# (tremor 8–12 Hz; ocular microtremor, to 150 Hz, is the eye's own rotation, not the head's), and
# the ground truth is scored at 1 kHz, so a band above it would be aliased (assumed).
PHYSIO_MAX_HZ = 100.0
Band = tuple[float, float]


def _check_band(name: str, band: Band) -> None:
    if not band[0] < band[1]:
        raise ValueError(f"{name} must run from a lower to a higher frequency, got {list(band)}")


@dataclass(frozen=True)
class PhysiologicSinesConfig:
    """The four pure sinusoids of the profile `physiologic_sines` (the simulator's first
    physiologic motion, kept for comparison): frequency and amplitude of each."""

    tremor_hz: float = _f(ge=0, le=PHYSIO_MAX_HZ)
    tremor_um: float = _f(ge=0, le=1000)
    pulse_hz: float = _f(ge=0, le=PHYSIO_MAX_HZ)
    pulse_um: float = _f(ge=0, le=1000)
    respiration_hz: float = _f(ge=0, le=PHYSIO_MAX_HZ)
    respiration_mm: float = _f(ge=0, le=HEAD_MAX_DISPLACEMENT_MM)
    sway_hz: float = _f(ge=0, le=PHYSIO_MAX_HZ)
    sway_mm: float = _f(ge=0, le=HEAD_MAX_DISPLACEMENT_MM)


@dataclass(frozen=True)
class MotionConfig:
    profile: Literal["stationary", "step", "pursuit", "physiologic", "physiologic_sines", "csv"]
    step_mm: float = _f(ge=-HEAD_MAX_DISPLACEMENT_MM, le=HEAD_MAX_DISPLACEMENT_MM)
    step_axis: Literal["x", "y", "z"]
    step_time_s: float = _f(ge=0, le=MAX_RUN_S)
    # the linear stage that makes the step (SPEC §4): its top speed and acceleration
    step_speed_mm_s: float = _f(gt=0, le=HEAD_MAX_SPEED_MM_S)
    step_accel_mm_s2: float = _f(gt=0, le=HEAD_MAX_ACCEL_MM_S2)
    pursuit_velocity_mm_s: float = _f(ge=0, le=HEAD_MAX_SPEED_MM_S)
    pursuit_distance_mm: float = _f(ge=0, le=HEAD_MAX_DISPLACEMENT_MM)
    pursuit_direction: Vec3
    pursuit_start_s: float = _f(ge=0, le=MAX_RUN_S)
    csv_path: str
    # the profile `physiologic`: band-limited noise per component, RMS per axis (values and
    # sources in sim.toml). A 1 mm tremor or pulse is pathological, not physiologic; a 10° head
    # rotation is a turn of the head, not an involuntary one (assumed bounds).
    tremor_band_hz: Band = field(metadata=bounds(gt=0, le=PHYSIO_MAX_HZ))
    tremor_rms_um: float = _f(ge=0, le=1000)
    pulse_hz: float = _f(gt=0, le=PHYSIO_MAX_HZ)
    pulse_harmonics: int = _f(ge=1, le=20)
    pulse_rms_um: float = _f(ge=0, le=1000)
    pulse_rate_variability: float = _f(ge=0, le=0.5)
    pulse_variability_band_hz: Band = field(metadata=bounds(gt=0, le=PHYSIO_MAX_HZ))
    respiration_band_hz: Band = field(metadata=bounds(gt=0, le=PHYSIO_MAX_HZ))
    respiration_rms_mm: float = _f(ge=0, le=HEAD_MAX_DISPLACEMENT_MM)
    sway_band_hz: Band = field(metadata=bounds(gt=0, le=PHYSIO_MAX_HZ))
    sway_corner_hz: float = _f(gt=0, le=PHYSIO_MAX_HZ)
    sway_rms_mm: float = _f(ge=0, le=HEAD_MAX_DISPLACEMENT_MM)
    rotation_rms_deg: float = _f(ge=0, le=10)
    rotation_pivot_mm: Vec3 = field(metadata=bounds(ge=-300, le=300))
    synthesis_lines: int = _f(ge=4, le=1024)
    sines: PhysiologicSinesConfig

    def __post_init__(self) -> None:
        for name in ("tremor_band_hz", "pulse_variability_band_hz", "respiration_band_hz",
                     "sway_band_hz"):
            _check_band(name, getattr(self, name))


# SPEC §4: a lag is the time until the motion has covered 5 % of the step.
ONSET_FRACTION = 0.05


def ramp_lag_onset_s(ramp_s: float, tau_s: float, fraction: float = ONSET_FRACTION) -> float:
    """When a unit step, interpolated linearly over `ramp_s` and then low-passed by a first-order
    lag `tau_s`, first reaches `fraction` (exact response, solved by bisection)."""

    def y(t: float) -> float:
        if tau_s <= 0:
            return min(t / ramp_s, 1.0)
        if t <= ramp_s:
            return (t - tau_s * (1.0 - math.exp(-t / tau_s))) / ramp_s
        return 1.0 - (tau_s / ramp_s) * math.expm1(ramp_s / tau_s) * math.exp(-t / tau_s)

    lo, hi = 0.0, ramp_s + 50.0 * tau_s
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if y(mid) < fraction else (lo, mid)
    return hi


@dataclass(frozen=True)
class RobotSimConfig:
    """The IRB 120 behind EGM (sim/plants.py RobotPlant). `lag_ms` is the robot's whole onset: from
    a setpoint step leaving the host to the tool having covered 5 % of it. The chain that makes it
    up: EGM transport (what is left of `lag_ms`: `transport_ms`), the robot controller's
    interpolation over one EGM cycle, and the servo's first-order lag; so the three add up to
    `lag_ms`, not `lag_ms` plus the rest."""

    # EGM streams at 250 Hz (SPEC §1); 1 kHz (assumed) is beyond any robot's external-guidance
    # interface, and each sample is a step of the simulation
    rate_hz: float = _f(gt=0, le=1000)
    lag_ms: float = _f(ge=0, le=1000)
    # 1 s (assumed) is no servo of a robot that follows an eye
    servo_tau_ms: float = _f(ge=0, le=1000)
    # the age of EGM feedback when it reaches the host: 1 s (assumed) is a dead link
    feedback_latency_ms: float = _f(ge=0, le=1000)
    repeatability_um: float = _f(ge=0)
    repeatability_tau_ms: float = _f(gt=0)
    # the EGM protocol twin (sim/egm_robot.py) only: the robot's own TCP speed limit, which it
    # applies to the setpoints it follows (octbot's 100 mm/s is the controller's, not this), and
    # its EGM supervision (\CommTimeout: no setpoint for this long and it holds in place)
    max_speed_mm_s: float = _f(gt=0, le=10_000)
    comm_timeout_s: float = _f(gt=0, le=60)

    def __post_init__(self) -> None:
        if self.interpolation_servo_onset_ms > self.lag_ms + 1e-9:
            raise ValueError(
                f"lag_ms = {self.lag_ms:g} is shorter than the onset of the interpolation and the "
                f"servo alone ({self.interpolation_servo_onset_ms:.2f} ms at rate_hz = "
                f"{self.rate_hz:g}, servo_tau_ms = {self.servo_tau_ms:g})"
            )

    @property
    def interpolation_servo_onset_ms(self) -> float:
        """The part of the onset that the interpolation (one EGM cycle) and the servo make."""
        return ramp_lag_onset_s(1.0 / self.rate_hz, self.servo_tau_ms * 1e-3) * 1e3

    @property
    def transport_ms(self) -> float:
        """EGM transport: the pure delay before a setpoint starts to act (the rest of lag_ms)."""
        return max(self.lag_ms - self.interpolation_servo_onset_ms, 0.0)


@dataclass(frozen=True)
class GalvoSimConfig:
    """The aiming path (sim/plants.py GalvoPlant): NI-9263 output, summing circuit, Saturn 1B."""

    range_mm: float = _f(gt=0, le=15)  # SPEC §1: ±15 mm field of view
    # small-step time constant; 100 ms (assumed) would be no galvanometer
    tau_ms: float = _f(ge=0, le=100)
    # from the host's write to the voltage at the summing circuit; 100 ms (assumed) is no aiming
    ao_latency_ms: float = _f(ge=0, le=100)
    # "cycle": each write takes effect ao_latency_ms after it (on-demand output); "bscan": at the
    # first B-scan boundary (scan.bscan_s) after that (an output clocked by the OCT engine)
    update: Literal["cycle", "bscan"]
    # mm/s at the focal plane, per axis
    slew_mm_s: float = _f(gt=0)


@dataclass(frozen=True)
class RefArmSimConfig:
    travel_mm: float = _f(gt=0, le=150)  # Zaber A-LSQ150D-E01: 150 mm (SPEC §1)
    max_speed_mm_s: float = _f(gt=0)
    max_accel_mm_s2: float = _f(gt=0)
    # a command that takes a second to arrive is a broken link (assumed)
    command_latency_ms: float = _f(ge=0, le=1000)
    # a serial ASCII link carries ≈1000 short commands a second at most (assumed, 115200 baud)
    update_hz: float = _f(gt=0, le=1000)
    # 0: continuous; a millimetre per step would be no stage for a reference arm (assumed)
    microstep_um: float = _f(ge=0, le=1000)


@dataclass(frozen=True)
class OctApexSimConfig:
    """The in-loop OCT apex source of virtual time (sim/oct_apex.py): a small B-scan synthesized
    and processed through the real pipeline at the live cross's cadence."""

    enabled: bool
    ascans: int = _f(ge=8, le=512)  # A-scans of the small B-scan (the cross's centre only)
    line_mm: float = _f(gt=0, le=12)  # its length, centred on the beam
    every_n_bscans: int = _f(ge=1, le=100)  # one of this many of the cross's B-scan slots
    acquisition_ms: float = _f(gt=0, le=100)  # the live B-scan's active time (its mid-time: t_s)
    processing_latency_ms: float = _f(ge=0, le=200)  # from its end to the measurement published


@dataclass(frozen=True)
class ScannerConfig:
    working_distance_mm: float = _f(ge=20, le=300)  # as control.working_distance_mm
    depth_window_mm: float = _f(gt=0)
    apex_target_depth_mm: float = _f(ge=0)


# A camera's timing (sim/devices.py): a frame is exposed for `exposure_ms` from its start on the
# frame clock; its timestamp is the middle of the exposure, as the host maps the camera's clock
# (off by `clock_offset_ms`, scattered by `clock_jitter_ms` rms); the estimate reaches the host
# after readout, transfer and the tracker's processing. 1 s (assumed) is beyond any of these for a
# camera that tracks an eye, and a clock error of a second is no mapping at all.
_CAMERA_MS = bounds(ge=0, le=1000)
_CLOCK_MS = bounds(ge=-1000, le=1000)


def _check_exposure(what: str, exposure_ms: float, fps: float) -> None:
    if exposure_ms >= 1000.0 / fps:
        raise ValueError(
            f"{what} exposure {exposure_ms:g} ms does not fit its frame period "
            f"({1000.0 / fps:.3g} ms at {fps:g} fps)"
        )


@dataclass(frozen=True)
class EyeCameraConfig:
    fps: float = _f(gt=0, le=1000)
    exposure_ms: float = field(metadata=_CAMERA_MS)
    readout_ms: float = field(metadata=_CAMERA_MS)
    transfer_ms: float = field(metadata=_CAMERA_MS)
    processing_ms: float = field(metadata=_CAMERA_MS)
    clock_offset_ms: float = field(metadata=_CLOCK_MS)
    clock_jitter_ms: float = field(metadata=_CAMERA_MS)
    hfov_deg: float = _f(gt=0, le=180)
    vfov_deg: float = _f(gt=0, le=180)
    min_depth_mm: float = _f(ge=0)
    max_depth_mm: float = _f(gt=0)
    left: EyeCameraPose
    right: EyeCameraPose
    lateral_precision_um: float = _f(ge=0)
    axial_precision_um: float = _f(ge=0)
    lateral_bias_um: float = _f(ge=0)
    axial_bias_um: float = _f(ge=0)
    bias_length_mm: float = _f(gt=0)

    def __post_init__(self) -> None:
        _check_exposure("the eye cameras'", self.exposure_ms, self.fps)

    @property
    def delivery_ms(self) -> float:
        """From the end of the exposure to the estimate on the host."""
        return self.readout_ms + self.transfer_ms + self.processing_ms


@dataclass(frozen=True)
class PupilCameraConfig:
    inline_fps: float = _f(gt=0, le=10000)
    offset_fps: float = _f(gt=0, le=10000)
    inline_exposure_ms: float = field(metadata=_CAMERA_MS)
    inline_readout_ms: float = field(metadata=_CAMERA_MS)
    inline_transfer_ms: float = field(metadata=_CAMERA_MS)
    offset_exposure_ms: float = field(metadata=_CAMERA_MS)
    offset_readout_ms: float = field(metadata=_CAMERA_MS)
    offset_transfer_ms: float = field(metadata=_CAMERA_MS)
    processing_ms: float = field(metadata=_CAMERA_MS)  # the stereo tracker, per frame
    clock_offset_ms: float = field(metadata=_CLOCK_MS)
    clock_jitter_ms: float = field(metadata=_CAMERA_MS)
    half_field_y_mm: float = _f(gt=0)
    half_field_z_mm: float = _f(gt=0)
    axial_range_mm: float = _f(gt=0)
    lateral_precision_um: float = _f(ge=0)
    axial_precision_um: float = _f(ge=0)
    lateral_bias_um: float = _f(ge=0)
    axial_bias_um: float = _f(ge=0)
    bias_length_mm: float = _f(gt=0)

    def __post_init__(self) -> None:
        _check_exposure("the inline camera's", self.inline_exposure_ms, self.inline_fps)
        _check_exposure("the offset camera's", self.offset_exposure_ms, self.offset_fps)

    @property
    def inline_delivery_ms(self) -> float:
        """From the end of an inline exposure to the estimate on the host."""
        return self.inline_readout_ms + self.inline_transfer_ms + self.processing_ms

    @property
    def offset_delivery_ms(self) -> float:
        """From the end of an offset exposure to its depth in the tracker."""
        return self.offset_readout_ms + self.offset_transfer_ms + self.processing_ms


@dataclass(frozen=True)
class ImageSimConfig:
    """The image-level simulation (`sim.sensors = "image"`): rendered cameras and image trackers
    (values, units and sources in `[sim.image]` of sim.toml)."""

    eye_width_px: int = _f(ge=0)
    eye_height_px: int = _f(ge=0)
    depth_baseline_mm: float = _f(ge=0)
    depth_subpixel: float = _f(ge=0)
    depth_noise_cell_px: int = _f(ge=0)
    depth_unit_mm: float = _f(ge=0)
    # the D415's depth calibration: a disparity offset (px) per unit; 2 px is ≈ 11 % of the depth
    # at 2 m, far outside the ±2 % spec (assumed bound)
    depth_disparity_offset_sd_px: float = _f(ge=0, le=2)
    # the eye cameras' ArUco calibration error per axis (SD): 10 mm and 2° are no calibration
    eye_calibration_position_sd_mm: float = _f(ge=0, le=10)
    eye_calibration_rotation_sd_deg: float = _f(ge=0, le=2)
    ir_noise_dn: float = _f(ge=0)
    ir_blur_px: float = _f(ge=0)
    ir_gain: float = _f(ge=0)
    # the emitter's dots in the IR image: 0 is an emitter switched off; 10 saturates any surface
    # (assumed bounds); the emitter sits between the imagers, within the 55 mm baseline
    ir_projector_contrast: float = _f(ge=0, le=10)
    ir_projector_reference_mm: float = _f(gt=0, le=3000)
    ir_projector_offset_mm: float = _f(ge=0, le=100)
    ir_projector_dot_spacing_px: float = _f(ge=1, le=100)
    ir_projector_dot_sigma_px: float = _f(gt=0, le=10)
    wall_x_mm: float = _f(ge=0)
    face_half_width_mm: float = _f(ge=0)
    face_half_height_mm: float = _f(ge=0)
    scanner_box_min_mm: Vec3
    scanner_box_max_mm: Vec3
    aruco_dictionary: str
    aruco_id: int = _f(ge=0)
    aruco_size_mm: float = _f(ge=0)
    inline_width_px: int = _f(ge=0)
    inline_height_px: int = _f(ge=0)
    inline_aperture_mm: float = _f(ge=0)
    offset_width_px: int = _f(ge=0)
    offset_height_px: int = _f(ge=0)
    offset_pixel_um: float = _f(ge=0)
    offset_focal_mm: float = _f(ge=0)
    offset_aperture_mm: float = _f(ge=0)
    offset_position_mm: Vec3
    full_well_e: float = _f(ge=0)
    read_noise_e: float = _f(ge=0)
    exposure: float = _f(ge=0)
    pupil_radius_mm: float = _f(ge=0)
    iris_radius_mm: float = _f(ge=0)
    cornea_radius_mm: float = _f(ge=0)
    cornea_refraction: bool
    # a refracting index between air's and 2; the iris lies inside the cornea (≤ 10 mm deep)
    cornea_index: float = _f(ge=1, le=2)
    real_pupil_depth_mm: float = _f(gt=0, le=10)
    rotation_centre_mm: float = _f(ge=0)
    fissure_half_width_mm: float = _f(ge=0)
    fissure_half_height_mm: float = _f(ge=0)
    ring_light_radius_mm: float = _f(ge=0)
    ring_light_leds: int = _f(ge=0)
    blink_interval_s: float = _f(ge=0)
    blink_duration_s: float = _f(ge=0)
    # sub-frames of a blurred render: at least 0.05 px apart (finer is no smoother, only slower),
    # at most 64 (assumed: a 64-fold render per frame is already minutes per simulated second)
    motion_blur_step_px: float = _f(ge=0.05, le=100)
    motion_blur_max_subframes: int = _f(ge=1, le=64)


# Patient behaviour in the simulator (sim/behaviour.py; values and sources in sim.toml)
@dataclass(frozen=True)
class BehaviourSimConfig:
    # blinks: listed times (s from the run's start) and/or drawn at a rate from sim.seed
    blink_times_s: tuple[float, ...] = field(metadata=bounds(ge=0, le=MAX_RUN_S))
    blink_rate_per_min: float = _f(ge=0, le=120)
    blink_duration_ms: float = _f(gt=0, le=2000)
    blink_closing_fraction: float = _f(gt=0, le=0.9)
    lid_covers_pupil_at: float = _f(gt=0, le=1)
    cornea_shift_mm: Vec3 = field(metadata=bounds(ge=-5, le=5))
    # long closures
    closure_times_s: tuple[float, ...] = field(metadata=bounds(ge=0, le=MAX_RUN_S))
    closure_s: float = _f(gt=0, le=60)
    # head turns (yaw about the neck): out, held, back
    head_turn_times_s: tuple[float, ...] = field(metadata=bounds(ge=0, le=MAX_RUN_S))
    head_turn_deg: float = _f(ge=-90, le=90)
    head_turn_speed_deg_s: float = _f(gt=0, le=1000)
    head_turn_hold_s: float = _f(ge=0, le=60)
    neck_pivot_mm: Vec3 = field(metadata=bounds(ge=-300, le=300))
    eye_hidden_beyond_deg: float = _f(gt=0, le=90)
    # the face leaving the cameras' view, and coming back
    leave_times_s: tuple[float, ...] = field(metadata=bounds(ge=0, le=MAX_RUN_S))
    away_s: float = _f(gt=0, le=600)
    # the experiment `behaviour`: its blinks' durations, in turn
    experiment_blink_durations_ms: tuple[float, ...] = field(metadata=bounds(gt=0, le=2000))


@dataclass(frozen=True)
class SimConfig:
    seed: int = _f(ge=0)
    sensors: Literal["measurement", "image"]
    head: HeadConfig
    motion: MotionConfig
    robot: RobotSimConfig
    galvo: GalvoSimConfig
    ref_arm: RefArmSimConfig
    scanner: ScannerConfig
    eye_camera: EyeCameraConfig
    pupil_camera: PupilCameraConfig
    image: ImageSimConfig
    behaviour: BehaviourSimConfig
    oct_apex: OctApexSimConfig


# ------------------------------------------------------------------------------------------- oct
# The OCT engine (issue 3); values with units and sources in [oct] of sim.toml.
KLIN_MAX_TERMS = 24  # coefficients of the k-linearization polynomial at most (OctConfig)
WindowName = Literal["hann", "hamming", "blackman", "none"]


# Counts of a raw sample: the 12-bit AlazarTech samples are stored in uint16 (SPEC §1).
_U16_MAX = 65535
# A human eye is ≈24 mm across (Atchison & Smith, ch. 2): no radius or depth of its anterior
# segment comes near this.
_EYE_MM = 50.0


@dataclass(frozen=True)
class EyeAnatomy:
    """The simulated anterior eye (a model eye like the paper's Okulo GR-6, §IV-A). Lengths are
    geometric, in the eye's own frame: `u` is the depth behind the corneal apex along its axis.
    Sources: Gullstrand–Le Grand schematic eye and Atchison & Smith, "Optics of the Human Eye"
    (2000), ch. 2–3, unless marked assumed. The bounds are anatomy's (an eye ≈24 mm across;
    reflectances are fractions; group indices of tissue lie between air's and 2)."""

    cornea_anterior_radius_mm: float = _f(gt=0, le=_EYE_MM)  # Gullstrand–Le Grand: 7.8 mm
    cornea_posterior_radius_mm: float = _f(gt=0, le=_EYE_MM)  # Gullstrand–Le Grand: 6.5 mm
    # central corneal thickness ≈ 0.55 mm (even a diseased cornea stays under 2 mm)
    cornea_thickness_mm: float = _f(gt=0, le=2)
    # corneal diameter ≈ 11.8 mm; beyond it the sclera (a radius past 15 mm is no human cornea)
    limbus_radius_mm: float = _f(gt=0, le=15)
    # iris plane behind the apex (the lens sits on it at the pupil)
    iris_depth_mm: float = _f(ge=0, le=10)
    # the scattering depth that OCT sees at 1060 nm (assumed)
    iris_thickness_mm: float = _f(gt=0, le=5)
    # a 4 mm pupil (a model eye's fixed pupil, assumed); a fully dilated pupil is ≈9 mm across
    pupil_radius_mm: float = _f(gt=0, le=5)
    # anterior chamber depth 3.6 mm (Le Grand: 3.6 mm)
    lens_anterior_depth_mm: float = _f(ge=0, le=10)
    lens_anterior_radius_mm: float = _f(gt=0, le=_EYE_MM)  # Le Grand: 10.2 mm
    # group indices near 1060 nm (phase indices 1.376 / 1.336 / 1.386 plus ≈0.01–0.015 of group
    # dispersion, after Drexler et al., "Eye length measurement...", Optics Letters 23 (1998))
    cornea_group_index: float = _f(ge=1, le=2)
    aqueous_group_index: float = _f(ge=1, le=2)
    # Fresnel reflectances ((n1−n2)/(n1+n2))² from the phase indices above
    cornea_anterior_reflectance: float = _f(ge=0, le=1)  # air → tear film ≈1.33 (+ epithelium)
    cornea_posterior_reflectance: float = _f(ge=0, le=1)  # cornea → aqueous 1.336
    lens_anterior_reflectance: float = _f(ge=0, le=1)  # aqueous → lens cortex 1.386
    # diffuse (non-specular) backscatter of a surface seen at normal incidence; it falls as cos^p of
    # the tilt. Tear film / epithelium and endothelium roughness (assumed, so that the whole cornea
    # stays visible as in clinical anterior-segment OCT)
    surface_diffuse_reflectance: float = _f(ge=0, le=1)
    surface_diffuse_power: float = _f(ge=0, le=1000)  # cos^1000 is already a mirror's lobe
    # volume backscatter: the fraction of the light that a millimetre of (geometric) path returns
    # into the fibre, R' = μ_s·p(π)·Ω (single scattering; sources in configs/sim.toml); bounds:
    # 1/mm would be a mirror every millimetre
    stroma_backscatter_per_mm: float = _f(ge=0, le=1)
    iris_backscatter_per_mm: float = _f(ge=0, le=1)
    sclera_backscatter_per_mm: float = _f(ge=0, le=1)
    # attenuation (1/mm, power, each way): the stroma's and the sclera's; the iris's follows its
    # pigment over iris_thickness_mm. 100/mm: a 10 µm penetration, beyond any tissue at 1 µm
    stroma_attenuation_per_mm: float = _f(ge=0, le=100)
    sclera_attenuation_per_mm: float = _f(ge=0, le=100)


@dataclass(frozen=True)
class OctConfig:
    """The OCT engine. Each bound says what a number can physically be on this kind of instrument
    (SPEC §1 for the rig's own figures); where a bound is a guess it says so."""

    # ------------------------------------------------------------- source and digitizer (SPEC §1)
    # Axsun swept source, 1060 nm; OCT sources lie between 400 nm and 2 µm (assumed: 800–1700 nm
    # in practice)
    center_wavelength_nm: float = _f(ge=400, le=2000)
    # FWHM of the (Gaussian) source spectrum; 100 nm on the rig, the broadest sources ≈300 nm
    bandwidth_nm: float = _f(gt=0, le=500)
    # sweep rate: 100 kHz on the rig; the fastest swept sources (FDML) reach a few MHz (assumed)
    ascan_rate_hz: float = _f(ge=1e3, le=1e7)
    # digitizer samples per sweep, as delivered: 2752 on the rig (16 k: assumed, far beyond any
    # swept source's coherence-limited depth)
    samples_per_ascan: int = _f(ge=16, le=16384)
    adc_bits: int = _f(ge=8, le=16)  # AlazarTech 12-bit samples, stored in uint16
    # 1376 px × ≈5.4 µm, air-equivalent; fixes the sweep's k-span (50 mm: assumed, beyond any eye)
    depth_window_mm: float = _f(gt=0, le=50)
    depth_pixels: int = _f(ge=1, le=8192)  # half of 2752 (a real signal's positive depths)
    # FFT length after k-linearization: the linear-k grid spans the same k range as the raw sweep,
    # so the pixel size stays π/Δk; only the first `depth_pixels` bins are kept. 3072 = 2¹⁰·3 is
    # 2.3× faster in pocketfft than 2752 = 2⁶·43 (measured on the 2-core CI machine).
    fft_length: int = _f(ge=16, le=65536)  # 4 × the largest samples_per_ascan
    # ------------------------------------------------------------------------------ scan (SPEC §1)
    # 512 × 512 on the rig; 4096 × 4096 (assumed) is a 168 s volume at 100 kHz, far beyond any
    # patient's fixation
    ascans_per_bscan: int = _f(ge=1, le=4096)
    bscans_per_volume: int = _f(ge=1, le=4096)
    # fast axis (y) and slow axis (z), at the focal plane: within the ±15 mm field (SPEC §1)
    scan_width_mm: float = _f(gt=0, le=30)
    scan_height_mm: float = _f(gt=0, le=30)
    # incl. flyback: 640 A-scan periods at 100 kHz, 128 of flyback (1 s: assumed, a B-scan the eye
    # moves through many times)
    bscan_period_s: float = _f(gt=0, le=1)
    cross_length_mm: float = _f(gt=0, le=30)  # each arm of the live aiming cross, in the field
    galvo_range_mm: float = _f(gt=0, le=15)  # ± at the focal plane (SPEC §1: ±15 mm field of view)
    # assumed: the NI-9263's ±10 V spans the ±15 mm field; 10 V/mm would leave a ±1 mm field
    galvo_v_per_mm: float = _f(gt=0, le=10)
    galvo_limit_v: float = _f(gt=0, le=10)  # NI-9263 output range, ±10 V (SPEC §1)
    # ------------------------------------------------------------------------- processing
    # k-linearization: the normalized wavenumber κ ∈ [−1, 1] of raw sample n, as a polynomial in
    # ν = 2n/(N−1) − 1 (ascending powers, up to degree KLIN_MAX_TERMS − 1). From `octbot calibrate
    # oct`; identity [0, 1] before calibration. Each |coefficient| ≤ 10: κ and ν both span
    # [−1, 1]; the simulated rig's degree-15 fit has none above 1.1.
    klin_coeffs: tuple[float, ...] = _f(ge=-10, le=10)
    # dispersion compensation φ(κ) = c2·κ² + c3·κ³ (rad) on the linear-k grid; from calibration,
    # 0 before it (±1000 rad: assumed, ≈40 × the simulated rig's 24 rad, beyond any glass in an
    # interferometer's arms)
    dispersion_c2_rad: float = _f(ge=-1000, le=1000)
    dispersion_c3_rad: float = _f(ge=-1000, le=1000)
    window: WindowName
    # the apex's axial measurement from live B-scans (oct/apex.py): the window depth of the focal
    # plane with the reference arm at control.stage_neutral_mm (a calibration; ≤ the window), the
    # half-span about the beam over which the surface is fitted, the surface's margin over noise
    apex_focus_depth_mm: float = _f(ge=0, le=50)
    apex_half_width_mm: float = _f(gt=0, le=15)
    apex_margin_db: float = _f(gt=0, le=100)
    # the brightest of the fitted surface's pixels at least this (dB, as display_*_db): the
    # apex's specular reflex, not the iris or the lens
    apex_min_peak_db: float = _f(ge=-200, le=200)
    # a B-scan's measurement waits at most this for the stage's next read-back after it (then it
    # extrapolates from the last two)
    apex_stage_wait_ms: float = _f(ge=0, le=1000)
    # rolling background over this many B-scans (assumed; 4096 is a whole large volume)
    background_bscans: int = _f(ge=1, le=4096)
    # display range of the uint8 B-scans: 20·log10|A-scan| in dB re one ADC count of fringe
    # amplitude (the processed A-scan is normalized by the window sum, so a fringe of peak amplitude
    # A counts shows as A/2). −25 dB sits at the simulated noise floor; 255 is 45 dB (assumed).
    # ±200 dB: far beyond a 16-bit sample's 96 dB of range.
    display_min_db: float = _f(ge=-200, le=200)
    display_max_db: float = _f(ge=-200, le=200)
    # A-scans processed per cache-sized chunk (measured: 32–64 best); at most a B-scan's 4096
    block_ascans: int = _f(ge=1, le=4096)
    # ------------------------------------------------------------------------------- engine
    # processing threads (the CI machine has 2 cores); 64 (assumed): more than any workstation's
    # cores, and each holds its own buffers
    workers: int = _f(ge=1, le=64)
    # raw B-scans waiting for a worker; beyond this they are dropped. At least one, or every B-scan
    # is dropped; 256 (assumed) is ≈0.7 GB of 512 × 2752 uint16 B-scans, 1.6 s at 6.4 ms each
    queue_bscans: int = _f(ge=1, le=256)
    # live B-scans acquired per second at most (sim: CPU budget); the rig's galvos make at most
    # ≈156 B-scans/s (6.4 ms each, SPEC §1), so 1000 is already beyond any scan
    live_max_rate_hz: float = _f(gt=0, le=1000)
    # ------------------------------------------------------------------- simulator's physics
    # true k-sampling and dispersion mismatch of the simulated engine (what calibration recovers;
    # `sim.spectra.true_kappa`); bounds as klin_coeffs and the dispersion above
    sim_klin_coeffs: tuple[float, ...] = _f(ge=-10, le=10)
    # drive phase at the sweep's end of a sinusoidally driven filter (0: linear drive; π/2 would be
    # the whole half-period, where k stops and turns)
    sim_klin_drive_rad: float = _f(ge=0, le=1.5)
    # sinusoidal ripple of k(t): amplitude in raw samples (10: assumed, far beyond the 0.5 of the
    # simulated rig; monotonicity is checked by the simulator) and whole or half cycles per sweep
    sim_klin_ripple_samples: float = _f(ge=0, le=10)
    sim_klin_ripple_cycles: float = _f(ge=0, le=50)
    # per-sweep trigger/sample-clock timing jitter, rms in raw samples (1: assumed, a whole sample)
    sim_klin_jitter_samples: float = _f(ge=0, le=1)
    # true sweep span over the nominal one that depth_window_mm implies (±20 %: assumed)
    sim_klin_span_ratio: float = _f(ge=0.8, le=1.2)
    sim_dispersion_c2_rad: float = _f(ge=-1000, le=1000)
    sim_dispersion_c3_rad: float = _f(ge=-1000, le=1000)
    # --- detector chain (sim.toml [oct] documents each figure's source; bounds: physical ranges)
    # mean power on the eye during a sweep; 10 mW is far above any eye-safe 1060 nm exposure
    sim_sample_power_mw: float = _f(gt=0, le=10)
    # fraction of a perfect reflector's light that the fibre recouples and brings to the receiver
    sim_return_efficiency: float = _f(gt=0, le=1)
    # reference-arm power at the balanced receiver (both photodiodes together), mean over a sweep
    sim_reference_power_mw: float = _f(gt=0, le=100)
    sim_responsivity_a_per_w: float = _f(gt=0, le=2)  # InGaAs: ≤ 1.3 A/W at any wavelength
    sim_transimpedance_v_per_a: float = _f(gt=0, le=1e8)  # receiver's gain into the digitizer
    sim_receiver_noise_pa_per_rthz: float = _f(ge=0, le=1e6)  # input-referred current noise
    sim_receiver_bandwidth_mhz: float = _f(gt=0, le=1e5)  # −3 dB, 2-pole low-pass
    sim_rin_db_per_hz: float = _f(ge=-200, le=0)  # source's relative intensity noise
    sim_cmrr_db: float = _f(ge=0, le=100)  # balanced receiver's common-mode rejection
    sim_adc_range_v: float = _f(gt=0, le=100)  # digitizer input span, peak to peak
    sim_sample_rate_msps: float = _f(gt=0, le=1e5)  # digitizer sample rate
    # receiver output at zero light in counts: mid-scale (within a uint16's range)
    sim_offset_counts: float = _f(ge=0, le=_U16_MAX)
    # depth of −6 dB sensitivity roll-off (assumed: a long-coherence swept source, so the whole
    # anterior chamber is visible as in the paper's Fig. 6b); 1 m: beyond any swept source
    sim_rolloff_6db_mm: float = _f(gt=0, le=1000)
    # a stray reflection inside the interferometer, within a depth window (≤ 50 mm, as above)
    sim_fixed_pattern_depth_mm: float = _f(ge=0, le=50)
    # ... its fringe amplitude (removed by background subtraction)
    sim_fixed_pattern_counts: float = _f(ge=0, le=_U16_MAX)
    # SPEC §1: 43 µm; sets the beam's Rayleigh range (1 mm: assumed, no longer an OCT image)
    sim_lateral_resolution_um: float = _f(gt=0, le=1000)
    sim_mirror_reflectance: float = _f(ge=0, le=1)  # calibration mirror behind an ND filter
    eye: EyeAnatomy

    def __post_init__(self) -> None:
        if self.depth_pixels > self.fft_length // 2:
            raise ValueError(
                f"depth_pixels {self.depth_pixels} exceeds half the FFT length {self.fft_length}"
            )
        if self.samples_per_ascan < 16 or self.ascans_per_bscan < 1:
            raise ValueError("samples_per_ascan and ascans_per_bscan must be positive")
        if self.flyback_ascans < 0:
            raise ValueError(
                f"bscan_period_s {self.bscan_period_s} is shorter than {self.ascans_per_bscan} "
                f"A-scans at {self.ascan_rate_hz} Hz"
            )
        if not self.display_max_db > self.display_min_db:
            raise ValueError("display_max_db must be above display_min_db")
        # κ(ν) must at least be a line (κ = c0 + c1·ν). The calibration fits degree 15 (16 terms)
        # to the ripple of the sweep; KLIN_MAX_TERMS (24) leaves room for a finer one. The
        # simulator's polynomial distortion is a smooth one: 8 terms (assumed) are plenty.
        for name, most in (("klin_coeffs", KLIN_MAX_TERMS), ("sim_klin_coeffs", 8)):
            if not 2 <= len(getattr(self, name)) <= most:
                raise ValueError(f"{name} must hold 2 to {most} coefficients")
        if self.sim_klin_ripple_cycles * 2 != round(self.sim_klin_ripple_cycles * 2):
            raise ValueError(
                "sim_klin_ripple_cycles must be whole or half cycles (the sweep's ends stay put)"
            )

    # ---------------------------------------------------------------------------- derived
    @property
    def ascan_period_s(self) -> float:
        return 1.0 / self.ascan_rate_hz

    @property
    def flyback_ascans(self) -> int:
        """A-scan periods of each B-scan spent on flyback (SPEC §1: 6.4 ms − 512 × 10 µs = 128)."""
        return round(self.bscan_period_s * self.ascan_rate_hz) - self.ascans_per_bscan

    @property
    def nominal_pixel_mm(self) -> float:
        """SPEC §1 pixel: the depth window over the depth pixels (≈5.38 µm)."""
        return self.depth_window_mm / self.depth_pixels

    @property
    def center_k_per_mm(self) -> float:
        return 2 * math.pi / (self.center_wavelength_nm * 1e-6)

    @property
    def sweep_k_span_per_mm(self) -> float:
        """Wavenumber range of one sweep (raw sample 0 to N−1): chosen so that an N-point FFT of
        a linear-k sweep gives exactly `nominal_pixel_mm` per bin: Δz = π(N−1)/(N·Δk)."""
        n = self.samples_per_ascan
        return math.pi * (n - 1) / (n * self.nominal_pixel_mm)

    @property
    def source_fwhm_k_per_mm(self) -> float:
        """The source's FWHM in wavenumber: Δk = 2π·Δλ/λ0²."""
        lam = self.center_wavelength_nm * 1e-6
        return 2 * math.pi * self.bandwidth_nm * 1e-6 / lam**2

    @property
    def rayleigh_range_mm(self) -> float:
        """Of the focused beam, from the lateral resolution taken as the intensity FWHM of the spot:
        w0 = FWHM/√(2 ln 2), z_R = π·w0²/λ."""
        w0_mm = self.sim_lateral_resolution_um * 1e-3 / math.sqrt(2 * math.log(2))
        return math.pi * w0_mm**2 / (self.center_wavelength_nm * 1e-6)

    @property
    def sim_sample_period_s(self) -> float:
        return 1e-6 / self.sim_sample_rate_msps

    @property
    def sim_spectrum_mean(self) -> float:
        """Mean over a sweep of the source spectrum S(k) (peak 1), for a sweep linear in time:
        the mean power a power meter reads is this fraction of the spectrum's peak power."""
        a = 2 * math.sqrt(math.log(2)) * (self.sweep_k_span_per_mm / 2) / self.source_fwhm_k_per_mm
        return math.sqrt(math.pi) * math.erf(a) / (2 * a)

    @property
    def sim_volts_per_count(self) -> float:
        return self.sim_adc_range_v / (1 << self.adc_bits)

    @property
    def sim_counts_unit_reflectance(self) -> float:
        """Fringe amplitude (counts) of a perfect reflector at the spectrum's peak, from the
        detector chain: balanced detection doubles the cross term, i = 2·ρ·√(P_ref·P_s)
        (Izatt & Choma 2008, eq. 2.8 with a balanced pair), P_s = P_eye·η_return; both arms'
        powers at the spectrum's peak are their means over S's mean."""
        p_ref = self.sim_reference_power_mw * 1e-3 / self.sim_spectrum_mean
        p_s = self.sim_sample_power_mw * 1e-3 * self.sim_return_efficiency / self.sim_spectrum_mean
        amps = 2 * self.sim_responsivity_a_per_w * math.sqrt(p_ref * p_s)
        return amps * self.sim_transimpedance_v_per_a / self.sim_volts_per_count

    @property
    def adc_max(self) -> int:
        return (1 << self.adc_bits) - 1


# -------------------------------------------------------------------------------- scan / scoring
@dataclass(frozen=True)
class ScanConfig:
    bscan_s: float = _f(gt=0)
    bscans_per_volume: int = _f(ge=1)
    lateral_resolution_um: float = _f(gt=0)


@dataclass(frozen=True)
class ExperimentsConfig:
    # ground truth for scoring: 10 kHz (assumed) is 40 samples per 4 ms control cycle already
    sample_hz: float = _f(gt=0, le=10_000)
    warmup_max_s: float = _f(gt=0, le=MAX_RUN_S)
    step_mm: float = _f(ge=-HEAD_MAX_DISPLACEMENT_MM, le=HEAD_MAX_DISPLACEMENT_MM)
    step_axis: Literal["y", "z"]
    step_settle_s: float = _f(gt=0, le=MAX_RUN_S)
    step_observe_s: float = _f(gt=0, le=MAX_RUN_S)
    # settling counts only when the error then stays in for this long before the record ends
    step_settling_hold_s: float = _f(ge=0, le=MAX_RUN_S)
    pursuit_velocities_mm_s: tuple[float, ...] = _f(gt=0, le=HEAD_MAX_SPEED_MM_S)
    pursuit_distance_mm: float = _f(gt=0, le=HEAD_MAX_DISPLACEMENT_MM)
    pursuit_direction: Vec3
    pursuit_start_offset_mm: Vec3
    alignment_offsets_mm: tuple[float, ...] = _f(
        ge=-HEAD_MAX_DISPLACEMENT_MM, le=HEAD_MAX_DISPLACEMENT_MM
    )
    alignment_axis: Literal["y", "z"]
    alignment_timeout_s: float = _f(gt=0, le=MAX_RUN_S)
    physiologic_volumes: int = _f(ge=1)
    startle_mm: float = _f(gt=0, le=HEAD_MAX_DISPLACEMENT_MM)
    startle_peak_speed_mm_s: float = _f(gt=0, le=HEAD_MAX_SPEED_MM_S)
    startle_observe_s: float = _f(gt=0, le=MAX_RUN_S)
    # the sensitivity sweep (SPEC §4): a sine of the eye, one run per log-spaced frequency
    # (values and reasons in sim.toml). Small-signal: 5 mm is already a step's size.
    sweep_amplitude_mm: float = _f(gt=0, le=5)
    sweep_axis: Literal["y", "z"]
    # up to half the 250 Hz EGM rate (SPEC §1): above it the 4 ms loop sees an aliased sine
    sweep_min_hz: float = _f(gt=0, le=125)
    sweep_max_hz: float = _f(gt=0, le=125)
    sweep_points: int = _f(ge=2, le=100)
    sweep_settle_cycles: float = _f(ge=0, le=1000)
    sweep_settle_min_s: float = _f(ge=0, le=MAX_RUN_S)
    sweep_fit_cycles: int = _f(ge=1, le=1000)
    sweep_fit_min_s: float = _f(ge=0, le=MAX_RUN_S)
    oct_volumes: bool
    oct_ascans: int = _f(ge=8, le=4096)
    oct_bscan_stride: int = _f(ge=1, le=512)
    # `octbot experiment axial` (experiments/axial.py): Table I's protocol for the axial estimate
    # of mode predictive, in the loop: steps of the head along x, each held, sampled in its hold
    axial_step_mm: float = _f(gt=0, le=10)
    axial_steps: int = _f(ge=2, le=20)
    axial_hold_s: float = _f(gt=0, le=10)
    axial_samples: int = _f(ge=2, le=10_000)


@dataclass(frozen=True)
class DaemonConfig:
    # a status line at most 100 times a second (assumed: more only floods the terminal and log)
    status_period_s: float = _f(ge=0.01)
    oct: bool
    oct_live: bool
    oct_process: bool
    host: str
    port: int = _f(ge=1, le=65535)
    watchdog_cycles: int = _f(ge=2, le=250)
    # the control loop's thread under SCHED_FIFO where the OS permits (a one-line message and the
    # normal priority where it does not); real time only
    realtime: bool


# ---------------------------------------------------------------------------------------- record
COMPRESSIONS = ("zstd", "lz4", "none")
IMAGE_FORMATS = ("jpeg", "png")


@dataclass(frozen=True)
class RecordConfig:
    """The session recorder (record/): where the console's Record toggle writes, how often the
    file is flushed, and how much of each image stream it keeps."""

    dir: str  # the folder the console's Record toggle writes into (`serve --record DIR` overrides)
    # a chunk is closed and the file flushed at least this often: what a kill -9 may lose
    flush_period_s: float = _f(gt=0.0, le=5.0)
    chunk_bytes: int = _f(ge=1024)
    compression: str
    # SharedState's latest samples (galvo, stage, trackers, health) are read this often
    poll_period_s: float = _f(ge=0.001, le=1.0)
    health_period_s: float = _f(ge=0.05)
    # one FrameTransform of the scanner (the 3D rig in Foxglove) per this many robot samples
    tf_every: int = _f(ge=1)
    # image messages waiting for the writer; past it, an image is dropped (and counted)
    image_queue: int = _f(ge=1)
    # control/state messages waiting for the writer; never dropped: past it the writer has
    # fallen a long way behind, and the recording stops with an error (the rig goes on)
    control_queue: int = _f(ge=1000)
    bscan_every: int = _f(ge=1)  # keep every Nth live B-scan (volumes' B-scans are all kept)
    bscan_format: str  # the live B-scans' (a volume's raster B-scans are PNG: lossless, exported)
    eye_camera_every: int = _f(ge=1)  # keep every Nth frame of each eye camera
    pupil_camera_every: int = _f(ge=1)
    eye_camera_format: str  # the eye cameras' IR image (depth is always 16-bit PNG, lossless)
    pupil_camera_format: str  # the pupil cameras' grey frames
    jpeg_quality: int = _f(ge=1, le=100)

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}")
        for name in ("eye_camera_format", "pupil_camera_format", "bscan_format"):
            if getattr(self, name) not in IMAGE_FORMATS:
                raise ValueError(f"{name} must be one of {', '.join(IMAGE_FORMATS)}")


# ------------------------------------------------------------------------------------------- rig
# Which backend drives each device: a tagged table per device (`kind`), matched once, in
# `daemon.build_rig`. "sim" is the built-in in-process twin (its plant lives in `[sim]`); the
# others are real drivers in `hw/`, which also run against the protocol twins (`octbot sim-robot`,
# `octbot sim-zaber`) in configs/sim-protocols.toml.


@dataclass(frozen=True)
class SimBackend:
    """The in-process simulated twin (plant parameters under `[sim]`)."""

    kind: Literal["sim"]


@dataclass(frozen=True)
class EgmRobotBackend:
    """The IRB 120 over ABB EGM (UDP): octbot is the sensor, the robot controller the client."""

    kind: Literal["egm"]
    bind_host: str  # the address the sensor socket binds (the robot sends its EgmRobot there)
    # the sensor port (EGM's UCdevice; 6510 in ABB's examples); 0: a free one, chosen at bind,
    # which the spawned twin is told (a real robot's UCdevice names a fixed port)
    port: int = _f(ge=0, le=65535)
    # the link is lost after this many EGM cycles without a datagram
    lost_after_cycles: int = _f(ge=1, le=250)
    spawn_twin: bool  # start `octbot sim-robot` as a child process (the protocol twin)


@dataclass(frozen=True)
class ZaberStageBackend:
    """The Zaber A-LSQ150D reference-arm stage over serial (Zaber ASCII, via zaber-motion)."""

    kind: Literal["zaber"]
    serial_port: str  # e.g. /dev/ttyUSB0; empty with spawn_twin: the twin's pseudo-terminal
    device_address: int = _f(ge=1, le=99)
    axis: int = _f(ge=1, le=9)
    microstep_um: float = _f(gt=0)  # the native unit (no device database offline)
    speed_mm_s: float = _f(gt=0)  # the speed of an absolute move
    # the driver's cycle: a changed target goes out as a move, and the position, BUSY/IDLE and
    # warning flag are polled back, each a round trip of under 10 ms at 115200 baud (rig-figures
    # §1): 50 Hz leaves room for both; a serial link carries ≈1000 short commands a second at most
    update_hz: float = _f(gt=0, le=1000)
    reply_timeout_s: float = _f(gt=0)
    home_on_connect: bool
    spawn_twin: bool  # start `octbot sim-zaber` as a child process (the protocol twin)


@dataclass(frozen=True)
class DaqmxGalvoBackend:
    """The galvo offsets as two analog outputs of an NI-9263 (NI-DAQmx; hw/daqmx.py).

    `watchdog_device`: the cDAQ chassis as NI MAX names it (e.g. "cDAQ1"), whose watchdog timer
    sets both outputs to 0 V (galvos centred) when octbot stops resetting it for
    `watchdog_timeout_s` (the host, the process or the link died); "" runs without one (a warning
    at connect). A watchdog that expired locks the chassis until it is reset (NI cDAQ-9185/9189
    manual, "Watchdog Timer"), so the timeout must ride out the host's worst stall.
    `scan_queue_bscans` (scan_waveform only): whole B-scans of the buffered waveform kept queued
    ahead of the output; an offset reaches the galvos (n − 1 … n) B-scans after its write."""

    kind: Literal["daqmx"]
    y_channel: str  # physical channel, e.g. "cDAQ1Mod1/ao0"
    z_channel: str
    volts_per_mm: float = _f(gt=0)  # the galvo driver's scale at the focal plane
    max_volts: float = _f(gt=0, le=10.0)  # the NI-9263's range is ±10 V
    scan_waveform: bool  # also output the hardware-timed scan waveform (buffered)
    sample_rate_hz: float = _f(gt=0, le=100_000.0)  # the NI-9263's 100 kS/s per channel
    watchdog_device: str
    # reset every timeout/5 from a thread of its own; 0.1 s (assumed) is within reach of a
    # stall of a shared machine (300 ms seen once in CI); the chassis counts to ≈107 s at most
    # ((2³² − 1) × 25 ns, cDAQ-9185/9189 manual)
    watchdog_timeout_s: float = _f(ge=0.1, le=100)
    # 1 would write each B-scan only once the last one has drained (an underflow, which ends a
    # non-regenerating output); 64 B-scans (0.4 s at 6.4 ms, assumed) is no aiming
    scan_queue_bscans: int = _f(ge=2, le=64)

    def __post_init__(self) -> None:
        if not self.y_channel or not self.z_channel:
            raise ValueError("y_channel and z_channel must name physical channels")
        if self.y_channel == self.z_channel:
            raise ValueError(f"y_channel and z_channel are both {self.y_channel!r}")


@dataclass(frozen=True)
class RealSenseBackend:
    """The two D415 eye cameras over librealsense (hw/realsense.py): 848 × 480 IR + depth
    (SPEC §1), each camera by its serial number, or a recorded `.db3` played back in its place."""

    kind: Literal["realsense"]
    # the camera that watches the left eye, by the serial number librealsense reports (printed
    # on the camera; `octbot check` lists the serials connected); "" only with playback_left
    serial_left: str
    serial_right: str
    # D415 depth/IR modes at 848 × 480: 6, 15, 30, 60, 90 fps (Intel D400 datasheet; the driver
    # refuses a rate the camera has no mode for, listing the ones it has)
    fps: int = _f(ge=6, le=90)
    # IR exposure of the stereo module, µs (librealsense's exposure option: 1–165000 µs on a
    # D415); 0 = the camera's auto-exposure
    exposure_us: float = _f(ge=0, le=165_000)
    emitter_enabled: bool  # the IR projector (texture for the stereo matcher)
    # RS2_OPTION_INTER_CAM_SYNC_MODE: 0 free-running, 1 master, 2 slave (Intel's multi-camera
    # white paper); the rig: one master, one slave on the sync cable
    sync_mode_left: int = _f(ge=0, le=2)
    sync_mode_right: int = _f(ge=0, le=2)
    timeout_s: float = _f(gt=0, le=10)  # no frame for this long: the camera is gone
    # "" or a .db3 recorded by librealsense (rs.recorder, the RealSense Viewer), played in the
    # camera's place; with serial_<side> set too, the recording must be of that camera
    playback_left: str
    playback_right: str

    def __post_init__(self) -> None:
        for side in ("left", "right"):
            if not getattr(self, f"serial_{side}") and not getattr(self, f"playback_{side}"):
                raise ValueError(f"serial_{side} or playback_{side} must name the {side} camera")


@dataclass(frozen=True)
class GenicamBackend:
    """The inline and offset pupil cameras over GenICam (harvesters + a GenTL producer:
    Spinnaker's on the rig; hw/genicam.py), each camera by its serial number, configured through
    SFNC node names. `apply_*` say which settings the driver writes: a setting asked for whose
    node the device lacks is refused at connect (naming the node); one not asked for is left as
    the device has it and reported as read back (`octbot check`). The rig asks for all three;
    the simulated producer of the tests (genicam's viky.cti) has no exposure or trigger nodes."""

    kind: Literal["genicam"]
    # the GenTL producer file; on the rig Spinnaker's, e.g.
    # /opt/spinnaker/lib/spinnaker-gentl/Spinnaker_GenTL.cti (read at connect, not at load)
    producer: str
    inline_serial: str  # the FLIR Blackfly S BFS-U3-04S2M through the objective (its label)
    offset_serial: str  # the Blackfly BFLY-PGE-13E4C beside it
    # PixelFormat (PFNC names): the 8-bit formats the driver turns into a grey image (a 10/12-bit
    # one is wasted on the 8-bit trackers). The 04S2M is mono (SPEC §1); the 13E4C is colour,
    # Bayer BG (rig-figures §4): "Mono8" has the camera convert (a third of RGB8's bytes on the
    # GigE link), "BayerBG8" the host
    inline_pixel_format: Literal[
        "Mono8", "BayerRG8", "BayerBG8", "BayerGR8", "BayerGB8", "RGB8", "BGR8", "RGBa8", "BGRa8"
    ]
    offset_pixel_format: Literal[
        "Mono8", "BayerRG8", "BayerBG8", "BayerGR8", "BayerGB8", "RGB8", "BGR8", "RGBa8", "BGRa8"
    ]
    # AcquisitionFrameRate: 230 and 140 fps (SPEC §1; the 04S2M's maximum is 522 fps at 720 ×
    # 540, rig-figures §4; the 13E4C's NOT FOUND); with a trigger_source, the rate expected
    inline_fps: float = _f(gt=0, le=1000)
    offset_fps: float = _f(gt=0, le=1000)
    # ExposureTime (µs) with ExposureAuto Off; the 04S2M takes 4 µs … 30 s (rig-figures §4)
    inline_exposure_us: float = _f(ge=4, le=30e6)
    offset_exposure_us: float = _f(ge=4, le=30e6)
    # from the exposure's end to the host having the frame at best (readout + transfer): the
    # fixed part of the delivery delay that `ClockMap` takes off, with half the exposure, to
    # stamp a frame at mid-exposure. NOT FOUND for either camera (rig-figures §4): estimates,
    # as [sim.pupil_camera] inline/offset_readout_ms + _transfer_ms
    inline_readout_transfer_ms: float = _f(ge=0, le=1000)
    offset_readout_transfer_ms: float = _f(ge=0, le=1000)
    # "" free-running at the configured rates (TriggerMode Off), else the frame-start trigger's
    # TriggerSource, e.g. "Line0" (TriggerMode On)
    trigger_source: str
    apply_exposure: bool  # write ExposureAuto = Off and ExposureTime
    apply_frame_rate: bool  # write AcquisitionFrameRateEnable and AcquisitionFrameRate
    apply_trigger: bool  # write TriggerSelector, TriggerMode and TriggerSource
    # the data stream's StreamBufferHandlingMode (GenTL SFNC; Spinnaker and viky have it):
    # "NewestOnly" hands the tracker the latest frame and overwrites older ones (counted as
    # dropped) instead of queueing latency; "" leaves the producer's own mode
    buffer_handling: str
    # refuse a producer whose buffers carry no timestamp (Spinnaker's do); false stamps frames
    # at their arrival instead (the simulated producer has no timestamps)
    require_device_timestamps: bool
    timeout_s: float = _f(gt=0, le=10)  # no frame for this long: the camera is gone

    def __post_init__(self) -> None:
        if not self.inline_serial or not self.offset_serial:
            raise ValueError("inline_serial and offset_serial must name the cameras")
        if self.inline_serial == self.offset_serial:
            raise ValueError(f"inline_serial and offset_serial are both {self.inline_serial!r}")
        if self.trigger_source and not self.apply_trigger:
            raise ValueError("a trigger_source needs apply_trigger = true")
        if self.apply_exposure and self.apply_frame_rate and not self.trigger_source:
            for role, exp_us, fps in (
                ("inline", self.inline_exposure_us, self.inline_fps),
                ("offset", self.offset_exposure_us, self.offset_fps),
            ):
                if exp_us >= 1e6 / fps:
                    raise ValueError(
                        f"{role}_exposure_us = {exp_us:g} does not fit the frame period "
                        f"({1e6 / fps:.0f} µs at {fps:g} fps)"
                    )


@dataclass(frozen=True)
class AlazarBackend:
    """The AlazarTech digitizer over ATS-SDK (ctypes on libATSApi; hw/alazar.py): an 800 MS/s
    ATS9360/ATS9373-class card (SPEC §1) sampling the balanced receiver on the Axsun source's
    k-clock (external clock) at each sweep trigger (external trigger), 100 kHz A-scans, in NPT
    AutoDMA (one record per sweep, `records_per_buffer` records a DMA buffer, a ring of `buffers`).

    The ATS9360/ATS9373 figures below are as QCoDeS's ATS9360/ATS9373 drivers give them
    (qcodes.instrument_drivers.AlazarTech): input ±400 mV at 50 Ω only; samples per record a
    multiple of 128, at least 256; external trigger ranges TTL or ±2.5 V. Constants and call
    order: AlazarApi.h / AlazarCmd.h of the ATS-SDK (see hw/alazar.py)."""

    kind: Literal["alazar"]
    library: str  # the SDK's shared library: "libATSApi.so" (on the loader's path) or a full path
    # ATS-SDK board system and board: 1, 1 for a lone board (no SyncBoard; ATS-SDK guide,
    # "Addressing a board")
    system_id: int = _f(ge=1)
    board_id: int = _f(ge=1)
    channel: Literal["A", "B"]  # the input the balanced receiver drives
    input_range_mv: int = _f(gt=0)  # ± full scale; the ATS9360/ATS9373 have ±400 mV only
    # k-clock samples per sweep as the card records them (ATS9360/ATS9373: a multiple of 128,
    # ≥ 256). The engine processes its first `[oct] samples_per_ascan` (2752 on the rig, which is
    # not a multiple of 128: record 2816 = 22 × 128 and the adapter crops)
    samples_per_record: int = _f(ge=256, le=65536)
    # records (A-scans) per DMA buffer; one B-scan period (512 + 128 flyback = 640, SPEC §1) is
    # 640 × 2816 × 2 B = 3.6 MB, inside the SDK's advice of 1–16 MB a buffer
    records_per_buffer: int = _f(gt=0)
    buffers: int = _f(ge=2, le=1024)  # the ring of DMA buffers posted to the board
    # the sweep trigger's input range: ETR_TTL or ETR_2V5 (the ATS9360's two)
    trigger_range: Literal["TTL", "2V5"]
    trigger_slope: Literal["positive", "negative"]
    # AlazarSetTriggerOperation's level code: 0 = −full scale, 128 = 0 V, 255 = +full scale of
    # the external trigger range (AlazarApi.h)
    trigger_level_code: int = _f(ge=0, le=255)
    # sample clocks between the trigger and the record (0 to 9 999 999, a board-specific multiple:
    # AlazarApi.h, AlazarSetTriggerDelay)
    trigger_delay_samples: int = _f(ge=0, le=9_999_999)
    # the sweep rate, which times the records (SPEC §1: 100 kHz); the fastest swept sources
    # reach a few MHz (assumed)
    ascan_rate_hz: float = _f(ge=1e3, le=1e7)
    # AlazarOCTIgnoreBadClock: the k-clock's good and bad parts of each sweep cycle, s; both 0 =
    # off. Their sum must be shorter than the sweep period; it needs the TTL trigger range
    ignore_bad_clock_good_s: float = _f(ge=0, le=1e-3)
    ignore_bad_clock_bad_s: float = _f(ge=0, le=1e-3)
    timeout_s: float = _f(gt=0, le=10)  # no buffer for this long: no trigger or no k-clock

    def __post_init__(self) -> None:
        if not self.library:
            raise ValueError("library must name the ATS-SDK's shared library (libATSApi.so)")
        good, bad = self.ignore_bad_clock_good_s, self.ignore_bad_clock_bad_s
        if (good > 0) != (bad > 0):
            raise ValueError("ignore_bad_clock_good_s and ignore_bad_clock_bad_s: both or neither")
        if good > 0 and good + bad >= 1.0 / self.ascan_rate_hz:
            raise ValueError(
                f"ignore_bad_clock_good_s + ignore_bad_clock_bad_s must be shorter than the sweep "
                f"period ({1e6 / self.ascan_rate_hz:g} µs)"
            )
        if good > 0 and self.trigger_range != "TTL":
            raise ValueError('ignore_bad_clock needs trigger_range = "TTL" (AlazarApi.h)')


@dataclass(frozen=True)
class RigConfig:
    robot: SimBackend | EgmRobotBackend
    ref_arm: SimBackend | ZaberStageBackend
    galvo: SimBackend | DaqmxGalvoBackend
    eye_cameras: SimBackend | RealSenseBackend
    pupil_cameras: SimBackend | GenicamBackend
    digitizer: SimBackend | AlazarBackend


TOKEN_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_.~")
MIN_TOKEN_CHARS = 16


@dataclass(frozen=True)
class UiConfig:
    read_only_remote: bool
    token: str  # the console's session token; empty: a new random one each session

    def __post_init__(self) -> None:
        # it travels in a URL and a cookie unescaped, and it is all that guards control
        if self.token and (len(self.token) < MIN_TOKEN_CHARS or set(self.token) - TOKEN_CHARS):
            raise ValueError(
                f"token must be empty (random) or at least {MIN_TOKEN_CHARS} characters of "
                "A-Z a-z 0-9 - _ . ~"
            )


@dataclass(frozen=True)
class Config:
    control: ControlConfig
    safety: SafetyConfig
    tracking: TrackingConfig
    sim: SimConfig
    scan: ScanConfig
    experiments: ExperimentsConfig
    daemon: DaemonConfig
    oct: OctConfig
    ui: UiConfig
    rig: RigConfig
    record: RecordConfig
    behaviour: BehaviourConfig
    source: str = field(default="<built-in>", compare=False)

    @property
    def min_standoff_mm(self) -> float:
        """The closest the objective may come to the eye: working distance minus the margin."""
        return self.control.working_distance_mm - self.safety.standoff_margin_mm


# ------------------------------------------------------------------------------------ the loader
# The largest config file read: the built-in sim.toml, every key with its source, is ≈20 kB, so
# 1 MiB (assumed) is no config but a wrong file (and /dev/zero or a pipe would never end).
MAX_CONFIG_BYTES = 1 << 20


def read_input_text(path: Path, what: str, max_bytes: int) -> str:
    """The text of an input file the operator named (a config, a motion profile), or one
    ConfigError naming it: missing, not a regular file, too large, unreadable or not UTF-8 text."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what}: {exc.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{path}: is a directory, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{path}: not a regular file, so not a {what}")
    if st.st_size > max_bytes:
        raise ConfigError(
            f"{path}: {st.st_size} bytes, too large for a {what} ({max_bytes} at most)"
        )
    try:
        with path.open("rb") as fh:
            raw = fh.read(max_bytes + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what}: {exc.strerror}") from None
    if len(raw) > max_bytes:  # grew since stat
        raise ConfigError(f"{path}: too large for a {what} ({max_bytes} bytes at most)")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not a {what}: not UTF-8 text (byte {exc.start} is {raw[exc.start]:#04x})"
        ) from None


def _read_toml(path: Path) -> dict[str, Any]:
    text = read_input_text(path, "config file", MAX_CONFIG_BYTES)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def builtin_toml() -> dict[str, Any]:
    """The built-in simulated rig: sim.toml, then the OCT calibration that `octbot calibrate oct
    --write` made of its simulated mirrors (sim.toml's own [oct] processing keys are identity,
    an uncalibrated rig's)."""
    configs = resources.files("octbot").joinpath("configs")
    data = tomllib.loads(configs.joinpath("sim.toml").read_text(encoding="utf-8"))
    calibration = tomllib.loads(
        configs.joinpath("sim-oct-calibration.toml").read_text(encoding="utf-8")
    )
    return _merge(data, calibration)


def _check_keys(cls: type, data: dict[str, Any], prefix: str, source: str) -> None:
    """Reject keys the schema does not know, before merging, so the error names the user's file."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{source}: unknown key '{dotted}'")
        tp = hints[key]
        if _tagged(tp) and isinstance(value, dict) and "kind" in value:
            tp = _variant(tp, value["kind"], dotted, source)
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: '{dotted}' must be a table")
            _check_keys(tp, value, dotted + ".", source)


def _tagged(tp: Any) -> bool:
    """A union of config tables told apart by their `kind` (`[rig.robot] kind = "egm"`)."""
    args = get_args(tp)
    return get_origin(tp) in (typing.Union, types.UnionType) and all(
        dataclasses.is_dataclass(a) for a in args
    )


def _variant(tp: Any, kind: Any, dotted: str, source: str) -> Any:
    by_kind = {get_args(typing.get_type_hints(a)["kind"])[0]: a for a in get_args(tp)}
    if kind not in by_kind:
        allowed = ", ".join(repr(k) for k in by_kind)
        raise ConfigError(f"{source}: '{dotted}.kind' must be one of {allowed}, got {kind!r}")
    return by_kind[kind]


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        was = out.get(key)
        if isinstance(value, dict) and isinstance(was, dict):
            # another backend (`kind`) is another table: nothing of the old one carries over
            changed = "kind" in value and was.get("kind") != value["kind"]
            out[key] = dict(value) if changed else _merge(was, value)
        else:
            out[key] = value
    return out


def _number(value: Any, dotted: str, source: str, *, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"{source}: '{dotted}' must be {kind}, got {value!r}")
    if integer and not isinstance(value, int):
        raise ConfigError(f"{source}: '{dotted}' must be an integer, got {value!r}")
    if value != value or value in (float("inf"), float("-inf")):
        raise ConfigError(f"{source}: '{dotted}' must be finite, got {value!r}")
    return value if integer else float(value)


def _check_range(value: float, meta: Any, dotted: str, source: str) -> None:
    ge, gt, le = meta.get("ge"), meta.get("gt"), meta.get("le")
    if ge is not None and value < ge:
        raise ConfigError(f"{source}: '{dotted}' = {value} is below its minimum {ge}")
    if gt is not None and value <= gt:
        raise ConfigError(f"{source}: '{dotted}' = {value} must be greater than {gt}")
    if le is not None and value > le:
        raise ConfigError(f"{source}: '{dotted}' = {value} is above its maximum {le}")


def _convert(tp: Any, value: Any, meta: Any, dotted: str, source: str) -> Any:
    origin = get_origin(tp)
    if _tagged(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{dotted}' must be a table")
        if "kind" not in value:
            raise ConfigError(f"{source}: missing key '{dotted}.kind'")
        tp = _variant(tp, value["kind"], dotted, source)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{dotted}' must be a table")
        return _build(tp, value, dotted + ".", source)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            allowed = ", ".join(repr(c) for c in choices)
            raise ConfigError(f"{source}: '{dotted}' must be one of {allowed}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{dotted}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{dotted}' must be a string, got {value!r}")
        return value
    if tp in (int, float):
        number = _number(value, dotted, source, integer=tp is int)
        _check_range(number, meta, dotted, source)
        return number
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}: '{dotted}' must be an array, got {value!r}")
        variadic = len(args) == 2 and args[1] is Ellipsis
        if not variadic and len(value) != len(args):
            raise ConfigError(f"{source}: '{dotted}' must have {len(args)} elements")
        elem = args[0]
        out = tuple(_number(v, dotted, source, integer=elem is int) for v in value)
        for v in out:
            _check_range(v, meta, dotted, source)
        return out
    raise TypeError(f"unsupported config type {tp}")  # pragma: no cover


def _build(cls: type, data: dict[str, Any], prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name == "source":
            continue
        dotted = f"{prefix}{f.name}"
        if f.name not in data:
            raise ConfigError(f"{source}: missing key '{dotted}'")
        kwargs[f.name] = _convert(hints[f.name], data[f.name], f.metadata, dotted, source)
    try:
        return cls(**kwargs)
    except ValueError as exc:  # a dataclass's own cross-field check
        raise ConfigError(f"{source}: '{prefix.rstrip('.') or 'config'}': {exc}") from None


def _check_consistency(cfg: Config, source: str) -> None:
    lo, hi = cfg.safety.workspace_min_mm, cfg.safety.workspace_max_mm
    for axis, a, b in zip("xyz", lo, hi, strict=True):
        if a >= b:
            raise ConfigError(
                f"{source}: 'safety.workspace_min_mm' {axis} must be below the maximum"
            )
    for axis, r, a, b in zip("xyz", cfg.control.recovery_mm, lo, hi, strict=True):
        if not a <= r <= b:
            raise ConfigError(
                f"{source}: 'control.recovery_mm' {axis} = {r} is outside the workspace"
            )
    if not cfg.safety.stage_min_mm < cfg.safety.stage_max_mm:
        raise ConfigError(f"{source}: 'safety.stage_min_mm' must be below 'safety.stage_max_mm'")
    if not cfg.safety.stage_min_mm <= cfg.control.stage_neutral_mm <= cfg.safety.stage_max_mm:
        raise ConfigError(f"{source}: 'control.stage_neutral_mm' is outside the stage range")
    for axis, a, b, size in zip("xyz", lo, hi, WORKSPACE_SIZE_MM, strict=True):
        if b - a > size:
            raise ConfigError(
                f"{source}: 'safety.workspace_max_mm' {axis}: the workspace spans {b - a:g} mm, "
                f"more than the {size:g} mm of SPEC §1"
            )
    if cfg.min_standoff_mm < STANDOFF_FLOOR_MM:
        raise ConfigError(
            f"{source}: 'safety.standoff_margin_mm' = {cfg.safety.standoff_margin_mm:g} leaves a "
            f"stand-off of {cfg.min_standoff_mm:g} mm (control.working_distance_mm − margin), "
            f"below the floor of {STANDOFF_FLOOR_MM:g} mm"
        )
    tr = cfg.tracking
    for axis, a, b in zip("xyz", tr.scanner_box_min_mm, tr.scanner_box_max_mm, strict=True):
        if a >= b:
            raise ConfigError(
                f"{source}: 'tracking.scanner_box_min_mm' {axis} must be below the maximum"
            )
    # an eye at the closest approach the supervisor allows must lie outside the masked volume,
    # or the eye tracker would drop the eye's own depth pixels
    if tr.scanner_box_max_mm[0] + tr.scanner_margin_mm >= cfg.min_standoff_mm:
        raise ConfigError(
            f"{source}: 'tracking.scanner_box_max_mm' x + 'tracking.scanner_margin_mm' reaches "
            f"the minimum stand-off ({cfg.min_standoff_mm} mm): the eye would be masked"
        )
    if cfg.sim.eye_camera.min_depth_mm >= cfg.sim.eye_camera.max_depth_mm:
        raise ConfigError(f"{source}: 'sim.eye_camera.min_depth_mm' must be below max_depth_mm")
    e = cfg.experiments
    if e.step_settling_hold_s >= e.step_observe_s:
        raise ConfigError(
            f"{source}: 'experiments.step_settling_hold_s' must be below 'step_observe_s' (the "
            "error must be seen staying in the band within the record)"
        )
    if not e.sweep_min_hz < e.sweep_max_hz:
        raise ConfigError(f"{source}: 'experiments.sweep_min_hz' must be below 'sweep_max_hz'")
    if e.sample_hz < 8 * e.sweep_max_hz:
        raise ConfigError(
            f"{source}: 'experiments.sample_hz' = {e.sample_hz:g} samples the sweep's "
            f"{e.sweep_max_hz:g} Hz fewer than 8 times a cycle, too few to fit its sine"
        )
    top_speed = 2 * math.pi * e.sweep_max_hz * e.sweep_amplitude_mm
    if top_speed > HEAD_MAX_SPEED_MM_S:
        raise ConfigError(
            f"{source}: 'experiments.sweep_amplitude_mm' at 'sweep_max_hz' moves the head at "
            f"{top_speed:.4g} mm/s, faster than a head ({HEAD_MAX_SPEED_MM_S:g} mm/s at most)"
        )
    if not cfg.experiments.pursuit_velocities_mm_s:
        raise ConfigError(f"{source}: 'experiments.pursuit_velocities_mm_s' is empty")
    if cfg.sim.motion.profile == "csv" and not cfg.sim.motion.csv_path:
        raise ConfigError(f"{source}: 'sim.motion.csv_path' is empty, but the profile is 'csv'")


def loads_check(text: str, source: str) -> Config:
    """Validate TOML text as a config file would be (before writing one)."""
    try:
        user = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    _check_keys(Config, user, "", source)
    return from_dict(_merge(builtin_toml(), user), source)


def from_dict(data: dict[str, Any], source: str = "<built-in>") -> Config:
    """Build a Config from a complete table (the built-in values with overrides laid over)."""
    cfg = _build(Config, data, "", source)
    cfg = dataclasses.replace(cfg, source=source)
    _check_consistency(cfg, source)
    return cfg


# the OCT processing keys an uncalibrated rig has: no k-linearization correction, no dispersion
# compensation (sim.toml's own; the built-in rig reads its calibration over them)
_IDENTITY_PROCESSING = {"klin_coeffs": [0.0, 1.0], "dispersion_c2_rad": 0.0,
                        "dispersion_c3_rad": 0.0}


def _warn_uncalibrated(user: dict[str, Any], source: str) -> None:
    """A file that sets the OCT processing keys back to identity (a whole copy of sim.toml does)
    gets an uncalibrated OCT: B-scans ≈ 10× blurred (README, issue 12). Deliberate for the
    calibration's own runs, a trap otherwise, so it is said, not refused."""
    o = user.get("oct", {})
    if o and all(o.get(k) == v for k, v in _IDENTITY_PROCESSING.items()):
        log.warning(
            "%s sets [oct] klin_coeffs, dispersion_c2_rad and dispersion_c3_rad to identity: the "
            "OCT is uncalibrated (the built-in rig's calibration is configs/sim-oct-calibration."
            "toml; `octbot calibrate oct --write FILE` makes one)", source)


def load(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """The built-in simulated rig, with the file at `path` (if any) and `overrides` laid over it."""
    data = builtin_toml()
    source = "<built-in>"
    if path is not None:
        path = Path(path)
        user = _read_toml(path)
        source = str(path)
        _check_keys(Config, user, "", source)
        data = _merge(data, user)
        _warn_uncalibrated(user, source)
    if overrides:
        _check_keys(Config, overrides, "", "<overrides>")
        data = _merge(data, overrides)
    return from_dict(data, source)


def replace(cfg: Config, **sections: dict[str, Any]) -> Config:
    """A copy of `cfg` with some keys changed, validated like a file (used by experiments)."""
    data = to_dict(cfg)
    _check_keys(Config, sections, "", "<overrides>")
    return from_dict(_merge(data, sections), cfg.source)


def to_dict(cfg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        if f.name == "source":
            continue
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out
