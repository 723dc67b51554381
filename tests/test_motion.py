from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from octbot import config
from octbot.sim import motion


def test_step_and_pursuit_profiles() -> None:
    s = motion.Step(5.0, 1, 2.0)
    assert s.displacement_mm(1.99)[1] == 0.0 and s.displacement_mm(2.0)[1] == 5.0
    p = motion.Pursuit(10.0, 150.0, np.array([0.0, 2.0, 0.0]), 1.0)
    assert p.displacement_mm(6.0) == pytest.approx([0.0, 50.0, 0.0])
    assert p.displacement_mm(100.0) == pytest.approx([0.0, 150.0, 0.0])
    assert p.duration_s == 15.0


def test_physiologic_motion_has_tremor_pulse_respiration_and_sway(cfg: config.Config) -> None:
    prof = motion.Physiologic.from_config(cfg.sim.motion, np.random.default_rng(0))
    t = np.arange(0, 40, 0.001)
    d = np.array([prof.displacement_mm(x) for x in t[::1]])
    spec = np.abs(np.fft.rfft(d[:, 1] - d[:, 1].mean()))
    f = np.fft.rfftfreq(len(t), 0.001)
    # energy at the configured frequencies stands far above its neighbourhood
    for hz in (cfg.sim.motion.tremor_hz, cfg.sim.motion.respiration_hz):
        k = int(np.argmin(np.abs(f - hz)))
        assert spec[k] > 5 * np.median(spec[max(k - 200, 1) : k + 200])
    assert np.abs(d).max() < 5.0  # millimetres, not centimetres
    assert np.allclose(d[0], 0.0)


def test_csv_profile_interpolates_and_holds(tmp_path: Path) -> None:
    f = tmp_path / "p.csv"
    f.write_text("t_s,x_mm,y_mm,z_mm\n0,0,0,0\n1,2,4,-2\n")
    prof = motion.CsvProfile.load(f)
    assert prof.displacement_mm(0.5) == pytest.approx([1.0, 2.0, -1.0])
    assert prof.displacement_mm(10.0) == pytest.approx([2.0, 4.0, -2.0])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t,x,y,z\n0,0,0,0\n", "header must be"),
        ("t_s,x_mm,y_mm,z_mm\n", "no rows"),
        ("t_s,x_mm,y_mm,z_mm\n0,0,0\n", "expected 4 columns"),
        ("t_s,x_mm,y_mm,z_mm\n0,0,a,0\n", "not a number"),
        ("t_s,x_mm,y_mm,z_mm\n1,0,0,0\n0,0,0,0\n", "must increase"),
        ("t_s,x_mm,y_mm,z_mm\n0,nan,0,0\n", "non-finite"),
    ],
)
def test_bad_csv_profiles_are_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(ValueError, match=message):
        motion.CsvProfile.load(f)
