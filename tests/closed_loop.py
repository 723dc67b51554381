"""The controller in a closed loop against a toy plant, for the aiming and predictive tests: the
robot follows its commands 12 cycles late; the eye pursues at 20 mm/s from 0.2 s (and, where
asked, steps 2 mm upward); the eye cameras (every 7th cycle, their ≈38 fps together) and the pupil
tracker (every cycle, 5 ms old) report it until the given times."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from octbot import config
from octbot.control.controller import ControlInput, Controller
from octbot.control.safety import SafetySupervisor
from octbot.control.state_machine import TrackingState
from octbot.state import EyeEstimate, PupilEstimate, RobotFeedback

Log = list[tuple[float, TrackingState, tuple[float, ...]]]


def closed_loop(cfg: config.Config, mode: str, cycles: int, *, step_at_s: float = math.inf,
                pupil_until_s: float = math.inf, eye_until_s: float = math.inf) -> Log:
    """Every cycle's time, state and commands (robot xyz, galvo yz, stage)."""
    c = cfg.control
    ctl = Controller(cfg, SafetySupervisor(cfg))
    apex0 = np.array(cfg.sim.head.position_mm) + np.array([0.0, -cfg.sim.head.ipd_mm / 2, 0.0])
    start = apex0 - np.array([c.working_distance_mm, 0.0, 0.0])
    lag: deque[np.ndarray] = deque([start] * 12, maxlen=12)
    prev = start
    eye_est: tuple[int, EyeEstimate] | None = None
    pupil: tuple[int, PupilEstimate] | None = None
    log: Log = []
    for n in range(cycles):
        t = n * c.period_s
        eye = apex0 + np.array([0.0, 20.0 * max(t - 0.2, 0.0), 0.0])
        if t >= step_at_s:
            eye = eye + np.array([0.0, 0.0, 2.0])
        robot = lag[0]
        if n % 7 == 0 and t < eye_until_s:
            eye_est = (n, EyeEstimate(t, "left", eye.copy(), None))
        if t < pupil_until_s:
            focal = prev + np.array([c.working_distance_mm, 0.0, 0.0])
            rel = eye + np.array([c.apex_to_pupil_mm, 0.0, 0.0]) - focal
            pupil = (n, PupilEstimate(t - 0.005, True, rel))
        inp = ControlInput(
            t_s=t,
            robot=RobotFeedback(t, robot, (robot - prev) / c.period_s),
            eye=(eye_est, None),
            pupil=pupil,
            armed=True,
            mode=mode,
        )
        out = ctl.run_step(inp)
        assert out is not None
        prev = robot
        lag.append(out.command.robot_mm.copy())
        cmd = out.command
        log.append((t, out.state, (*cmd.robot_mm.tolist(), *cmd.galvo_mm, cmd.stage_mm)))
    return log
