"""Where the OCT's beam lies on the cornea, for mode predictive's OCT axial measurement (issue 14).

The OCT's B-scans are centred on the beam, which the galvos aim (their offset in the scanner
frame, 1:1 with the pupil's lateral error, control/laws.aiming), not on the robot's axis. In a
pursuit the robot trails the eye by its ≈50 ms chain (1.9 mm at 30 mm/s laterally, measured) and
the galvos take that: the pupil is far off the axis while the beam stays on the apex (the volumes'
lateral error stays under 0.1 mm). So whether a B-scan shows the apex is judged by the beam's
offset from the apex — the pupil's lateral error at its frame less the galvo offset in effect
then — not by the pupil's offset from the axis, which released the OCT at every pursuit's onset
and left the axis to the pupil tracker's lagging depth (the axial error of a pursuit's first
volume: 109–154 µm RMS, measured).

Off the apex the surface a B-scan shows is deeper by the cornea's sag, r²/(2R). The apex finder
(oct/apex.py) fits a parabola along the B-scan's line (y, ±1 mm) and takes its vertex: along the
line the apex is found where it lies; across it (z) the line runs beside the apex, and the vertex
it finds is deeper by z²/(2R) (R: the anterior corneal radius, `predictive_oct_cornea_radius_mm`).
That sag is taken off the measured distance. Past the fit's half-width along the line the finder
gives the depth at the centre, deeper by the same law in y.
"""

from __future__ import annotations

import math
from collections import deque

# the apex finder's fit spans ±1 mm of the B-scan's centre along its line (oct/apex.apex_depth's
# half_width_mm): within it the vertex is the apex along y
FIT_HALF_WIDTH_MM = 1.0
_HISTORY = 128  # ≈0.5 s of 250 Hz cycles; the OCT's measurements are ≤ 60 ms old when they arrive


def sag_mm(offset_y_mm: float, offset_z_mm: float, radius_mm: float) -> float:
    """How much deeper than the apex the B-scan's apex lies with the beam `offset` (y along the
    line, z across it) from the apex, on a cornea of `radius_mm`: z's sag, and y's beyond the
    fit's half-width (a sphere's exact sag, R − √(R² − r²); r²/(2R) to 0.1 % at 1 mm)."""
    y_out = max(abs(offset_y_mm) - FIT_HALF_WIDTH_MM, 0.0)
    r2 = offset_z_mm**2 + y_out**2
    if r2 >= radius_mm**2:
        return math.inf
    return radius_mm - math.sqrt(radius_mm**2 - r2)


class BeamHistory:
    """The galvo offsets sent and the beam's offsets from the apex, by time."""

    def __init__(self, galvo_lead_s: float) -> None:
        self._lead_s = galvo_lead_s
        self._galvo: deque[tuple[float, float, float]] = deque(maxlen=_HISTORY)
        self._offset: deque[tuple[float, float, float]] = deque(maxlen=_HISTORY)

    def reset(self) -> None:
        self._galvo.clear()
        self._offset.clear()

    def sent(self, t_s: float, galvo_mm: tuple[float, float]) -> None:
        """A galvo offset written at `t_s`: in effect from `t_s` + the galvo's lead."""
        self._galvo.append((t_s + self._lead_s, float(galvo_mm[0]), float(galvo_mm[1])))

    def galvo_at(self, t_s: float) -> tuple[float, float]:
        """The galvo offset in effect at `t_s` (the newest written by then; 0 before any)."""
        for t, y, z in reversed(self._galvo):
            if t <= t_s:
                return (y, z)
        return (0.0, 0.0)

    def pupil(self, t_s: float, error_y_mm: float, error_z_mm: float) -> tuple[float, float]:
        """A pupil frame at `t_s` with the apex's lateral error (y, z) from the focal point: the
        beam's offset from the apex then (apex − beam), kept by its time and returned."""
        gy, gz = self.galvo_at(t_s)
        off = (error_y_mm - gy, error_z_mm - gz)
        if not self._offset or t_s > self._offset[-1][0]:
            self._offset.append((t_s, off[0], off[1]))
        return off

    def offset_at(self, t_s: float) -> tuple[float, float] | None:
        """The beam's offset from the apex at `t_s`: from the pupil frame nearest in time (None
        before any)."""
        if not self._offset:
            return None
        best = min(self._offset, key=lambda o: abs(o[0] - t_s))
        return (best[1], best[2])
