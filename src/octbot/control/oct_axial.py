"""The OCT's axial measurement of the apex into mode predictive's estimate (issue 14 item 2).

What the OCT measures is the axial distance from the scanner to the apex (state.ApexMeasurement:
its depth in the window plus the reference arm's read-back, oct/apex.py), of the scanner as it
truly was at the B-scan, wander and all. The estimate is of the apex in the robot frame, so the
measurement is fused as the apex's x = the scanner's x at the B-scan's mid-time (its feedback
interpolated there, or the predictor's beyond the newest feedback: `scanner_at`) + that distance.
The reference arm's command is the estimate against the scanner's prediction over the stage's
lead (controller `_predicted_aim`), the same feedback on both sides: what the robot's feedback
misses of the tool's true position (its repeatability wander, which the OCT sees) then enters the
command as the OCT measured it, so the arm nulls the distance the OCT sees.

Fused with its timestamp (the estimator re-fuses later measurements), its age is its latency:
acquisition, processing, the wait for the stage's next poll and the hop to the loop (10–35 ms in
virtual time, sim.oct_apex, [oct] apex_stage_wait_ms). The pupil tracker's depth goes on being
fused beside it; while the OCT leads the axis (it found the apex within
`predictive_oct_lost_after_s`, and the beam has stayed on the apex since) at its accuracy
(`predictive_oct_pupil_noise_um`, 170 µm: its error is not white, in a pursuit it lags the eye by
≈0.2 mm) rather than its 64 µm precision, and the estimate's x axis takes the OCT's own jerk
density (`predictive_oct_jerk_psd_mm2_s5`): the OCT's precision buys a lower bandwidth's
averaging (the manoeuvre gate still raises it for a step). Leaving the pupil's depth out
altogether made the loop ring after steps (measured: 120–340 µm axial accuracy, `experiment
axial`), the OCT's 39 Hz then the only axial input. Without the OCT, the pupil tracker's density
and depth carry the axis as before. A B-scan without a surface (out of the window, no eye, a
blink), farther than `predictive_oct_gate_mm` from the estimate, or taken while the pupil lies
with the beam more than `predictive_oct_beam_offset_mm` off the apex is not fused, and the last
of these releases the axis to the pupil at once. The beam's offset is the galvos' aim against the
pupil, not the pupil against the robot's axis (control/oct_beam.py): a pursuit's onset throws the
pupil off the axis while the galvos keep the beam on the apex, and releasing the OCT there left
the onset to the pupil tracker's lagging depth. Within the gate the B-scan's surface is deeper
than the apex by the cornea's sag across the line, which is taken off (oct_beam.sag_mm).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from octbot.config import ControlConfig
from octbot.control.estimator import EyeEstimator, Measurement
from octbot.state import ApexMeasurement, RobotFeedback, Vec

# a measurement's variance on an axis it does not measure (as controller.UNMEASURED_VAR)
_UNMEASURED_VAR = 1e6


class OctAxial:
    def __init__(self, c: ControlConfig) -> None:
        self.enabled = c.predictive_oct_axial
        self._var_mm2 = np.array([(c.predictive_oct_noise_um * 1e-3) ** 2, _UNMEASURED_VAR,
                                  _UNMEASURED_VAR])
        self._lost_after_s = c.predictive_oct_lost_after_s
        self._gate_mm = c.predictive_oct_gate_mm
        self._base_q = float(c.predictive_jerk_psd_mm2_s5[0])
        self._oct_q = c.predictive_oct_jerk_psd_mm2_s5
        self._pupil_var_mm2 = (c.predictive_oct_pupil_noise_um * 1e-3) ** 2
        self._seq: int | None = None
        self.last_found_t_s: float | None = None
        self.fused = 0  # measurements fused
        self.not_found = 0  # B-scans without an apex
        self.rejected = 0  # ... with one too far from the estimate

    def reset(self) -> None:
        self._seq = None
        self.last_found_t_s = None

    def release(self) -> None:
        """The beam is off the apex: the pupil tracker leads the axis from now on."""
        self.last_found_t_s = None

    def tune(self, estimator: EyeEstimator, t_s: float) -> None:
        """The x axis' jerk density: the OCT's own while it leads the axis, else the pupil
        tracker's (control.predictive_jerk_psd_mm2_s5[0])."""
        estimator.q[0] = self._oct_q if self.leads(t_s) else self._base_q

    def pupil_depth_var(self, t_s: float, var_mm2: float) -> float:
        """The pupil tracker's depth variance at `t_s`: its own (its Table I precision) unless the
        OCT leads the axis; then its accuracy (`predictive_oct_pupil_noise_um`), which holds its
        bias too: in a pursuit it lags the eye by ≈0.2 mm (measured), which at its precision's
        weight pulled the fused estimate 211 µm off the OCT's unbiased measurements."""
        return self._pupil_var_mm2 if self.leads(t_s) else var_mm2

    def leads(self, t_s: float) -> bool:
        """Whether the OCT measured the apex recently enough at `t_s` to lead the axial axis."""
        t = self.last_found_t_s
        return self.enabled and t is not None and t_s <= t + self._lost_after_s

    def take(self, item: tuple[int, ApexMeasurement], estimator: EyeEstimator,
             scanner_at: Callable[[float, RobotFeedback], Vec | None],
             robot: RobotFeedback, sag_mm: float = 0.0) -> bool:
        """A new apex measurement into the estimate; True when fused. `sag_mm`: how much deeper
        than the apex the B-scan's surface lay, the beam being off it (control/oct_beam.py)."""
        if not self.enabled:
            return False
        seq, m = item
        if seq == self._seq:
            return False
        self._seq = seq
        if not (m.found and math.isfinite(m.distance_mm)):
            self.not_found += 1
            return False
        scanner = scanner_at(m.t_s, robot)
        if scanner is None:
            return False
        pred = estimator.predict(m.t_s)
        if pred is None:
            return False
        z = pred[0].copy()  # y, z: the estimate's own (they carry no weight)
        z[0] = float(scanner[0]) + m.distance_mm - sag_mm
        if abs(z[0] - pred[0][0]) > self._gate_mm:
            # another surface than the apex (the window holds the iris or the lens when the
            # cornea has left it at the top), or a mirror image: not this eye's apex
            self.rejected += 1
            return False
        var = self._var_mm2.copy()
        # the stage's position at the B-scan is interpolated between its polls; it moves in a
        # burst after each command, so it may lie anywhere in between: uniformly, span/√12 (1σ;
        # measured in a 20 mm/s pursuit: 26 µm sd for a 164 µm mean span, a sixth)
        var[0] += m.stage_span_mm**2 / 12.0
        if not estimator.add(Measurement(m.t_s, z, var, source="oct")):
            return False
        self.fused += 1
        self.last_found_t_s = (m.t_s if self.last_found_t_s is None
                               else max(self.last_found_t_s, m.t_s))
        return True
