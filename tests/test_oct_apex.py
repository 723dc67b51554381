"""The apex's axial measurement from a B-scan (oct/apex.py) through the simulated chain (digitizer →
the real Processor → the finder): known depths found to a few µm, its precision measured, no
surface or an apex out of the window not found; the window ↔ robot-frame conversion against the
simulator's convention; the stage's read-back interpolated."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from octbot.oct import apex, scan
from octbot.oct import config as oct_config
from octbot.oct.processing import Processor, RollingBackground
from octbot.sim.digitizer import (
    BeamGeometry,
    RigOptics,
    SimDigitizer,
    aligned_geometry,
    static_geometry,
)

CFG = oct_config.default()
LINE_MM = 2.0
ASCANS = 32


def _depths(geometry: BeamGeometry, n: int = 12, seed: int = 5) -> list[apex.ApexDepth]:
    """n B-scans of a still scene (fresh noise each), as sim/oct_apex.py makes them."""
    dig = SimDigitizer(CFG, static_geometry(geometry), seed=seed)
    proc = Processor(CFG)
    line = scan.line(CFG, length_mm=LINE_MM, ascans=ASCANS)
    bg = RollingBackground.block_median(
        dig.spectra.synthesize(np.zeros((ASCANS, 1)), np.zeros((ASCANS, 1))))
    out = []
    for _ in range(n):
        img = proc.bscan(dig.read(line, 0, 0.0).data, background=bg, update_background=False)
        out.append(apex.image_depth(img, CFG, proc.pixel_mm, LINE_MM))
    return out


@pytest.mark.parametrize("axial_mm", [-0.6, 0.0, 0.0371, 1.5, 2.5])
def test_a_known_depth_is_found_within_a_few_um(axial_mm: float) -> None:
    # the scanner moved back by axial_mm (and 0.2 mm aside, 0.1 mm down: the line passes 0.1 mm
    # from the apex, whose surface there is 0.6 µm deeper): the apex shows that much deeper
    g = aligned_geometry(scanner_offset_mm=(-axial_mm, 0.2, -0.1))
    d = _depths(g)
    assert all(x.found for x in d)
    z = np.array([x.depth_mm for x in d])
    expected = RigOptics().apex_target_depth_mm + axial_mm
    assert abs(z.mean() - expected) < 3e-3  # 3 µm: half a pixel of 5.38 µm
    # its precision, as the module argues it: well under a micrometre (the image alone)
    assert z.std(ddof=1) < 1e-3


def test_no_eye_is_not_found() -> None:
    g = BeamGeometry(0.0, (347.0, -31.5, 400.0), (0.0, 0.0), 75.0, (440.0, -31.5, 400.0),
                     eye_present=False)
    assert not any(x.found for x in _depths(g, n=3))


@pytest.mark.parametrize("axial_mm", [-1.5, 7.0])
def test_an_apex_out_of_the_window_is_not_found(axial_mm: float) -> None:
    # above the window's top (the iris and lens may show below it) or beyond its bottom
    g = aligned_geometry(scanner_offset_mm=(-axial_mm, 0.0, 0.0))
    assert not any(x.found for x in _depths(g, n=3))


def test_the_distance_is_the_scanner_to_apex_one_whatever_the_stage() -> None:
    # the stage 0.8 mm longer shows the eye 0.8 mm shallower; the distance is the same
    o = RigOptics()
    for stage_mm, scanner_dx in ((75.0, 0.0), (75.8, -1.1), (74.3, 0.45)):
        g = aligned_geometry(scanner_offset_mm=(scanner_dx, 0.1, 0.0), ref_arm_mm=stage_mm)
        d = _depths(g, n=3)
        z = float(np.mean([x.depth_mm for x in d]))
        m = apex.measurement(apex.ApexDepth(True, z, ASCANS, 0.0), 1.0,
                             [(0.9, stage_mm), (1.1, stage_mm)], CFG, o.working_distance_mm,
                             o.stage_neutral_mm)
        assert m.found
        assert m.distance_mm == pytest.approx(g.apex_mm[0] - g.scanner_mm[0], abs=3e-3)
        assert m.stage_span_mm == 0.0


def test_without_a_stage_read_back_it_is_not_found() -> None:
    m = apex.measurement(apex.ApexDepth(True, 1.0, ASCANS, 0.0), 1.0, [], CFG, 93.0, 75.0)
    assert not m.found and math.isnan(m.distance_mm)


@given(t0=st.floats(0, 10), dt=st.floats(0.001, 0.05), p0=st.floats(0, 150),
       p1=st.floats(0, 150), f=st.floats(-0.5, 2.0))
def test_the_stage_is_interpolated_between_its_polls_and_extrapolated_past_them(
    t0: float, dt: float, p0: float, p1: float, f: float
) -> None:
    samples = [(t0, p0), (t0 + dt, p1)]
    t = t0 + f * dt
    got = apex.stage_at(samples, t)
    if f <= 0:
        assert got == p0  # before the first: held
    else:  # between them or past the last: along the line through both
        assert got == pytest.approx(p0 + (p1 - p0) * f, abs=1e-9 * (1 + abs(p1 - p0)))
        assert apex.stage_span(samples, t) == pytest.approx(abs(p1 - p0))
    assert apex.stage_covers(samples, t) == (t <= t0 + dt)
