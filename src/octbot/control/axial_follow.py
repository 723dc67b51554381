"""The robot's axial setpoint in mode predictive, eased (issue 14: a pursuit's onset).

Axially the robot follows the estimate's position ≈50 ms late (its chain, control/predictor.py)
and the reference arm takes the difference. At a pursuit's onset that difference builds up while
the robot has not started, and once it starts the robot catches it up within its own ≈50 ms: the
arm must then reverse at once. It cannot: it moves to rest at each new target, one every 20 ms
(50 Hz, [sim.ref_arm] update_hz; rig-figures §1), at a bounded acceleration, and it overshot by
up to 1 mm (measured, 30 mm/s pursuit: −0.8 to −1.1 mm right after a +0.8 mm lobe). Low-passing
the robot's x setpoint over `predictive_robot_axial_tau_ms` (80 ms: four of the arm's updates, so
that each of its targets moves by at most 1 − e^(−1/4) ≈ 22 % of a change in the robot's) lets
the robot take the difference back gradually, as the arm can follow it.

Both ways, as a plain low-pass: easing toward the patient only (a retreating setpoint taken at
once) snaps the robot back at each dip of the estimate's noise, a discontinuity that the arm then
takes; measured, the one-sided version gave a 5 mm step's peak error 660 µm against 411 (and
first pursuit volumes of 41.5, 87.9, 92.8 µm axial RMS at 10, 20, 30 mm/s against 43.0, 92.8,
73.0). The stand-off stays the safety supervisor's: it bounds the eased setpoint as any other
(control/safety.py, applied after this).
"""

from __future__ import annotations


def eased_x_mm(prev_mm: float | None, target_mm: float, period_s: float, tau_s: float) -> float:
    """The robot's next x setpoint: `target_mm` low-passed over `tau_s` (one cycle of
    `period_s`); `target_mm` itself at the start or with `tau_s` 0."""
    if prev_mm is None or tau_s <= 0:
        return target_mm
    return prev_mm + period_s / (tau_s + period_s) * (target_mm - prev_mm)
