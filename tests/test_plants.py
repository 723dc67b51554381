from __future__ import annotations

import numpy as np
import pytest

from octbot import config
from octbot.sim.plants import GalvoPlant, RobotPlant, StagePlant


def _quiet_robot(cfg: config.Config) -> RobotPlant:
    c = config.replace(cfg, sim={"robot": {"repeatability_um": 0.0}})
    return RobotPlant(c.sim.robot, np.zeros(3), np.random.default_rng(0))


def test_robot_moves_only_after_its_lag(cfg: config.Config) -> None:
    r = _quiet_robot(cfg)
    r.command(0.0, np.array([1.0, 0.0, 0.0]))
    r.advance(0.049)
    assert r.position_mm[0] == 0.0
    r.advance(0.2)
    assert r.position_mm[0] == pytest.approx(1.0, abs=1e-6)


def test_robot_never_outruns_its_commanded_speed(cfg: config.Config) -> None:
    """Commands on a 100 mm/s ramp at 250 Hz: the servo's motion stays at or below 100 mm/s (the
    reference is interpolated between setpoints, not stepped)."""
    r = _quiet_robot(cfg)
    dt = 0.004
    for k in range(200):
        r.command(k * dt, np.array([100.0 * k * dt, 0.0, 0.0]))
    ts = np.arange(0, 0.9, 0.0005)
    xs = []
    for t in ts:
        r.advance(t)
        xs.append(r.nominal_mm[0])
    v = np.diff(xs) / np.diff(ts)
    assert v.max() <= 100.0 + 1e-6
    assert v.max() > 95.0


def test_robot_repeatability_noise_has_its_configured_size(cfg: config.Config) -> None:
    r = RobotPlant(cfg.sim.robot, np.zeros(3), np.random.default_rng(1))
    samples = []
    for k in range(1, 20000):
        r.advance(k * 0.004)
        samples.append(r.position_mm - r.nominal_mm)
    std_um = np.std(np.array(samples), axis=0) * 1e3
    assert np.all((std_um > 6) & (std_um < 14))  # 10 µm configured


def test_galvo_is_fast_and_clamped(cfg: config.Config) -> None:
    g = GalvoPlant(cfg.sim.galvo)
    g.command(0.0, (3.0, 40.0))
    g.advance(0.005)
    assert g.offset_mm == pytest.approx([3.0, cfg.sim.galvo.range_mm], abs=1e-4)


def test_stage_respects_speed_and_stops_on_target(cfg: config.Config) -> None:
    s = StagePlant(cfg.sim.ref_arm, 75.0)
    s.command(0.0, 95.0)
    ts = np.arange(0, 1.5, 0.001)
    xs = []
    for t in ts:
        s.advance(t)
        xs.append(s.position_mm)
    v = np.diff(xs) / 0.001
    assert v.max() <= cfg.sim.ref_arm.max_speed_mm_s + 1e-6
    assert xs[-1] == pytest.approx(95.0)
    # 20 mm at 40 mm/s with 400 mm/s² ramps takes 0.6 s: not there yet at 0.5 s
    assert xs[500] < 95.0
