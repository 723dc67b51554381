"""Patient behaviour (issue 14, item 3): the simulator's blinks, closures, head turns and absences;
the controller's blink hold and withdrawals; the spoiled B-scans re-acquired in the scoring."""

from __future__ import annotations

import asyncio
import dataclasses
import math
from collections import deque
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from octbot import config
from octbot.clock import LoopClock, run_virtual
from octbot.config import PREDICTIVE_MODE
from octbot.control.behaviour import yaw_deg
from octbot.control.controller import ControlInput, Controller, ControlOutput
from octbot.control.safety import SafetySupervisor
from octbot.control.state_machine import TrackingState, next_state
from octbot.experiments import reacquire
from octbot.experiments.harness import STATES
from octbot.sim.behaviour import Behaviour, HeadTurn
from octbot.sim.devices import SimEyeCamera, SimPupilCameras
from octbot.sim.world import SimWorld
from octbot.state import EyeEstimate, PupilEstimate, RobotFeedback, SharedState

S = TrackingState


# ------------------------------------------------------------------------------ the plant
def _behaviour(cfg: config.Config, **events: Any) -> Behaviour:
    b = dataclasses.replace(cfg.sim.behaviour, **events)
    return Behaviour.from_config(b, cfg.sim.seed)


def test_a_blink_closes_then_opens_the_lid_and_covers_the_pupil_in_between(
    cfg: config.Config,
) -> None:
    b = cfg.sim.behaviour
    beh = _behaviour(cfg, blink_times_s=(1.0,))
    d = b.blink_duration_ms * 1e-3
    t_shut = 1.0 + b.blink_closing_fraction * d
    assert beh.lid_closure(0.99) == 0.0 and beh.lid_closure(1.0 + d + 0.001) == 0.0
    assert beh.lid_closure(t_shut) == pytest.approx(1.0)
    # falls faster than it rises (the closing fraction < ½)
    assert beh.lid_closure(1.0 + 0.5 * b.blink_closing_fraction * d) == pytest.approx(0.5)
    covered = [t for t in np.arange(0.9, 1.5, 0.001) if beh.covered(float(t))]
    # covered from half closed to half open
    expect = (1 - b.lid_covers_pupil_at) * d
    assert covered[-1] - covered[0] == pytest.approx(expect, abs=0.002)
    assert beh.spoiled(t_shut) and not beh.spoiled(0.5)


def test_blinks_drawn_at_a_rate_follow_the_seed(cfg: config.Config) -> None:
    a = _behaviour(cfg, blink_rate_per_min=17.0)
    b = _behaviour(cfg, blink_rate_per_min=17.0)
    other = Behaviour.from_config(
        dataclasses.replace(cfg.sim.behaviour, blink_rate_per_min=17.0), cfg.sim.seed + 1
    )
    assert a.blinks == b.blinks and a.blinks != other.blinks
    per_min = len(Behaviour.from_config(
        dataclasses.replace(cfg.sim.behaviour, blink_rate_per_min=17.0), 3, run_s=600.0
    ).blinks) / 10
    assert 12 <= per_min <= 22  # a Poisson count of 170 in 10 min: within ±3.5σ


def test_a_head_turn_rotates_the_apices_about_the_neck_and_hides_one_eye(
    cfg: config.Config,
) -> None:
    world = SimWorld(cfg)
    b = cfg.sim.behaviour
    turn = HeadTurn(1.0, math.radians(b.head_turn_deg), math.radians(b.head_turn_speed_deg_s),
                    b.head_turn_hold_s)
    world.head.behaviour = dataclasses.replace(
        world.head.behaviour, turns=[turn], pivot_mm=np.array(b.neck_pivot_mm)
    )
    t_full = 1.0 + turn.ramp_s + 0.1
    est = EyeEstimate(t_full, "left", world.head.apex_mm("left", t_full),
                      world.head.apex_mm("right", t_full))
    before = EyeEstimate(0.5, "left", world.head.apex_mm("left", 0.5),
                         world.head.apex_mm("right", 0.5))
    assert yaw_deg(est) - yaw_deg(before) == pytest.approx(b.head_turn_deg, abs=1e-6)
    # the inter-apex distance is kept (a rigid rotation)
    assert np.linalg.norm(est.right_mm - est.left_mm) == pytest.approx(cfg.sim.head.ipd_mm)
    # +yaw turns the patient's left eye away (+x): that one is hidden beyond the angle
    assert world.head.eye_hidden("left", t_full) and not world.head.eye_hidden("right", t_full)
    assert not world.head.eye_hidden("left", 0.5)
    assert world.head.behaviour.yaw_rad(turn.end_s + 0.01) == 0.0


def _aligned_cfg(cfg: config.Config) -> config.Config:
    """The robot starts (its recovery pose) aligned on the left eye, so the pupil is in view."""
    c = cfg.control
    apex = np.array(cfg.sim.head.position_mm) + np.array([0.0, -cfg.sim.head.ipd_mm / 2, 0.0])
    at = apex - np.array([c.working_distance_mm, 0.0, 0.0])
    return config.replace(cfg, control={"recovery_mm": at.tolist()})


def test_the_measurement_sensors_honour_a_blink_and_the_face_leaving(cfg: config.Config) -> None:
    """During a blink the pupil cameras report no pupil while the eye cameras see both apices;
    while the face is away, no camera sees anything."""
    cfg = _aligned_cfg(cfg)
    state = SharedState()
    state.pupil.history = deque(maxlen=100_000)
    state.eye_left.history = deque(maxlen=100_000)
    world = SimWorld(cfg)
    world.head.behaviour = _behaviour(cfg, blink_times_s=(0.5,), leave_times_s=(1.5,))

    async def main() -> None:
        clock = LoopClock()
        devs = [SimPupilCameras(world, clock, 4), SimEyeCamera(world, clock, "left", 2)]
        tasks = [asyncio.ensure_future(d.run(state)) for d in devs]
        await clock.sleep_until(1.5 + cfg.sim.behaviour.away_s + 0.5)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    run_virtual(main)
    beh = world.head.behaviour
    pupils = [s.sample for s in state.pupil.history]
    eyes = [s.sample for s in state.eye_left.history]
    lid = [p for p in pupils if beh.covered(p.t_s)]
    assert lid and not any(p.found for p in lid)
    open_ = [p for p in pupils if p.t_s < 1.4 and beh.lid_closure(p.t_s) == 0.0 and p.t_s > 0.1]
    assert sum(p.found for p in open_) >= 0.9 * len(open_)  # depth needs the offset camera once
    d = cfg.sim.behaviour.blink_duration_ms * 1e-3
    blinking = [e for e in eyes if 0.5 < e.t_s < 0.5 + d]
    away = [e for e in eyes if 1.55 < e.t_s < 1.5 + cfg.sim.behaviour.away_s - 0.05]
    assert all(e.left_mm is not None and e.right_mm is not None for e in blinking)
    assert away and all(e.left_mm is None and e.right_mm is None for e in away)
    assert not any(p.found for p in pupils if 1.55 < p.t_s < 1.5 + cfg.sim.behaviour.away_s)


# ------------------------------------------------------------------------- the state machine
def test_the_hold_is_reachable_only_where_allowed() -> None:
    kw = {"armed": True, "eye_found": True, "pupil_found": False, "pupil_near": False,
          "use_pupil": True}
    assert next_state(S.TRACK_PUPIL, **kw) is S.TRACK_EYE  # Fig. 4, hold_ok defaults to False
    assert next_state(S.TRACK_PUPIL, **kw, hold_ok=True) is S.BLINK_HOLD
    assert next_state(S.BLINK_HOLD, **kw, hold_ok=True) is S.BLINK_HOLD
    assert next_state(S.BLINK_HOLD, **kw, hold_ok=False) is S.TRACK_EYE
    assert next_state(S.TRACK_EYE, **kw, hold_ok=True) is S.TRACK_EYE  # from TrackPupil only
    back = {**kw, "pupil_found": True, "pupil_near": True}
    assert next_state(S.BLINK_HOLD, **back, hold_ok=True) is S.TRACK_PUPIL
    gone = {**kw, "eye_found": False}
    assert next_state(S.BLINK_HOLD, **gone, hold_ok=True) is S.RECOVERY
    assert next_state(S.BLINK_HOLD, **{**kw, "armed": False}, hold_ok=True) is S.RECOVERY


# ------------------------------------------------------------------------- the controller
class Patient:
    """A still patient before the controller: the robot follows its commands one cycle late; two
    eye cameras (19 fps each, half a frame apart) see both apices, turned by `yaw_at(t)` about the
    neck; the pupil tracker reports every cycle, 5 ms old, no pupil while `closed(t)`."""

    def __init__(self, cfg: config.Config, mode: str, *, start_mm: np.ndarray | None = None,
                 start_velocity_mm_s: np.ndarray | None = None) -> None:
        self.cfg = cfg
        c = cfg.control
        self.mode = mode
        self.ctl = Controller(cfg, SafetySupervisor(cfg))
        self.apex0 = np.array(cfg.sim.head.position_mm)
        self.half = cfg.sim.head.ipd_mm / 2
        self.pivot = np.array(cfg.sim.behaviour.neck_pivot_mm)
        aligned = self.apex0 + np.array([0.0, -self.half, 0.0]) - [c.working_distance_mm, 0, 0]
        self.robot = aligned.copy() if start_mm is None else np.array(start_mm, dtype=float)
        self.velocity = np.zeros(3) if start_velocity_mm_s is None else start_velocity_mm_s
        self.eyes: list[tuple[int, EyeEstimate] | None] = [None, None]
        self.pupil: tuple[int, PupilEstimate] | None = None
        self.n = 0
        self.armed = True

    def apex(self, side: float, yaw_deg_: float) -> np.ndarray:
        arm = np.array([0.0, side * self.half, 0.0]) - self.pivot
        a = math.radians(yaw_deg_)
        turned = np.array([math.cos(a) * arm[0] - math.sin(a) * arm[1],
                           math.sin(a) * arm[0] + math.cos(a) * arm[1], arm[2]])
        return self.apex0 + self.pivot + turned

    def step(self, *, closed: bool = False, yaw: float = 0.0, face: bool = True) -> ControlOutput:
        c = self.cfg.control
        t = self.n * c.period_s
        left, right = self.apex(-1.0, yaw), self.apex(1.0, yaw)
        hidden_left = yaw > self.cfg.sim.behaviour.eye_hidden_beyond_deg
        frame = round(1 / (19.0 * c.period_s))  # cycles per camera frame
        for cam in (0, 1):
            if (self.n + cam * frame // 2) % frame == 0 and face:
                self.eyes[cam] = (self.n, EyeEstimate(
                    t, "left" if cam == 0 else "right", None if hidden_left else left.copy(),
                    right.copy()))
        focal = self.robot + np.array([c.working_distance_mm, 0.0, 0.0])
        rel = left + np.array([c.apex_to_pupil_mm, 0.0, 0.0]) - focal
        found = face and not closed and not hidden_left
        self.pupil = (self.n, PupilEstimate(t - 0.005, found, rel if found else np.full(3, np.nan)))
        inp = ControlInput(
            t_s=t, robot=RobotFeedback(t, self.robot.copy(), self.velocity.copy()),
            eye=tuple(self.eyes), pupil=self.pupil, armed=self.armed, mode=self.mode,
        )
        out = self.ctl.run_step(inp)
        assert out is not None
        cmd = out.command.robot_mm
        self.velocity = (cmd - self.robot) / c.period_s
        self.robot = cmd.copy()
        self.n += 1
        return out

    def run(self, seconds: float, **kw: Any) -> list[ControlOutput]:
        n = round(seconds / self.cfg.control.period_s)
        return [self.step(**kw) for _ in range(n)]

    def settle(self) -> None:
        """Until the pupil is tracked, and a second more (the head's yaw reference taken)."""
        for _ in range(2000):
            if self.step().state is S.TRACK_PUPIL:
                break
        self.run(1.0)
        assert self.ctl.state is S.TRACK_PUPIL


def test_a_blink_holds_then_tracks_the_pupil_again(cfg: config.Config) -> None:
    p = Patient(cfg, PREDICTIVE_MODE)
    p.settle()
    held = p.run(0.25, closed=True)
    assert {o.state for o in held[3:]} == {S.BLINK_HOLD}  # after the tracker's 5 ms
    assert all(o.hold and o.hold.startswith("blink") for o in held[3:])
    assert all(o.withdrawal is None for o in held)
    after = p.run(0.1)
    assert after[-1].state is S.TRACK_PUPIL
    assert S.TRACK_EYE not in {o.state for o in held + after}


def test_the_papers_mode_drops_to_track_eye_on_a_blink(cfg: config.Config) -> None:
    p = Patient(cfg, "pupil+aiming")
    p.settle()
    states = {o.state for o in p.run(0.25, closed=True)}
    assert S.TRACK_EYE in states and S.BLINK_HOLD not in states


def test_an_eye_closed_longer_withdraws_then_reapproaches_once_settled(
    cfg: config.Config,
) -> None:
    b = cfg.behaviour
    p = Patient(cfg, PREDICTIVE_MODE)
    p.settle()
    out = p.run(b.blink_max_s + 0.5, closed=True)
    k = next(i for i, o in enumerate(out) if o.state is S.RECOVERY)
    t_withdraw = k * cfg.control.period_s
    assert b.blink_max_s <= t_withdraw <= b.blink_max_s + 2 * cfg.control.period_s + 0.01
    assert out[k].withdrawal is not None and "closed" in out[k].withdrawal
    assert p.ctl.behaviour.withdrawals == 1
    # the patient is back at once (face seen, head straight; the lid is not seen from the
    # recovery pose): Recovery for reapproach_settle_s from the withdrawal, then the approach
    back = out[k:] + p.run(b.reapproach_settle_s)
    n_settle = round((b.reapproach_settle_s - 0.05) / cfg.control.period_s)
    assert all(o.state is S.RECOVERY and o.withdrawal for o in back[:n_settle])
    assert back[-1].state is not S.RECOVERY and back[-1].withdrawal is None


def test_without_auto_reapproach_a_withdrawal_waits_for_the_operator(cfg: config.Config) -> None:
    cfg = config.replace(cfg, behaviour={"auto_reapproach": False})
    p = Patient(cfg, PREDICTIVE_MODE)
    p.settle()
    p.run(cfg.behaviour.blink_max_s + 0.1, closed=True)
    out = p.run(cfg.behaviour.reapproach_settle_s + 1.0)
    assert all(o.state is S.RECOVERY and o.withdrawal for o in out)
    p.armed = False  # the operator disarms and arms again
    p.run(0.02)
    p.armed = True
    assert p.run(0.1)[-1].withdrawal is None


def test_the_face_leaving_withdraws(cfg: config.Config) -> None:
    p = Patient(cfg, PREDICTIVE_MODE)
    p.settle()
    out = p.run(cfg.control.eye_lost_after_s + 0.2, face=False)
    assert out[-1].state is S.RECOVERY
    assert out[-1].withdrawal == "face left the eye cameras' view"


@settings(max_examples=30, deadline=None)
@given(
    angle=st.floats(min_value=-60.0, max_value=60.0).filter(lambda a: abs(a) >= 10.0),
    speed=st.floats(min_value=20.0, max_value=400.0),
)
def test_a_head_turn_always_ends_in_recovery_within_a_bound(angle: float, speed: float) -> None:
    """Whatever the angle (beyond head_turn_deg) and speed: Recovery, withdrawn for a head turn,
    within two camera frames (and a cycle) of the yaw passing the threshold."""
    cfg = config.load()
    p = Patient(cfg, PREDICTIVE_MODE)
    p.settle()
    dt = cfg.control.period_s
    thr = cfg.behaviour.head_turn_deg
    t_cross: float | None = None
    for k in range(round((abs(angle) / speed + 0.6) / dt)):
        yaw = math.copysign(min(speed * k * dt, abs(angle)), angle)
        t = k * dt
        if t_cross is None and abs(yaw) > thr:
            t_cross = t
        out = p.step(yaw=yaw)
        if out.state is S.RECOVERY:
            break
    assert out.state is S.RECOVERY
    assert out.withdrawal is not None and out.withdrawal.startswith("head turn")
    assert t_cross is not None
    # the yaw is seen at the next frame of either camera (≤ half a frame), and the withdrawal
    # acts in the same cycle; two frames of margin for a frame that straddles the threshold
    assert t - t_cross <= 2 / 19.0 + dt


@settings(max_examples=40, deadline=None)
@given(
    vx=st.floats(min_value=-100.0, max_value=100.0),
    vy=st.floats(min_value=-100.0, max_value=100.0),
    vz=st.floats(min_value=-100.0, max_value=100.0),
    dx=st.floats(min_value=-5.0, max_value=3.0),
)
def test_in_a_hold_the_command_never_moves_toward_the_eye_nor_too_fast(
    vx: float, vy: float, vz: float, dx: float
) -> None:
    """Whatever the scanner's motion when the blink comes (any velocity up to the limit, an axial
    error either way): no command of the hold steps toward the eye (+x), and none moves faster
    than the speed limit on any axis."""
    cfg = config.load()
    p = Patient(cfg, PREDICTIVE_MODE)
    p.settle()
    c = cfg.control
    # the state at the blink: the scanner displaced and moving (as fed back by the robot)
    p.robot = p.robot + np.array([dx, 0.0, 0.0])
    p.velocity = np.array([vx, vy, vz])
    p.ctl.trajectory.reset(p.robot)
    p.ctl.trajectory.velocity_mm_s = p.velocity.copy()
    p.ctl.supervisor.reset(p.robot)
    prev = p.robot.copy()
    held = 0
    for _ in range(round(0.3 / c.period_s)):
        out = p.step(closed=True)
        cmd = out.command.robot_mm
        assert np.all(np.abs(cmd - prev) <= c.max_speed_mm_s * c.period_s + 1e-9)
        if out.state is S.BLINK_HOLD:
            held += 1
            assert cmd[0] <= prev[0] + 1e-12
        prev = cmd.copy()
    assert held > 0


# --------------------------------------------------------------------- re-acquired B-scans
def _trace(cfg: config.Config, t_end: float, bad: list[tuple[float, float]],
           withdrawn: list[tuple[float, float]] = ()) -> dict[str, np.ndarray]:
    t = np.arange(0.0, t_end, 0.001)
    state = np.full(len(t), STATES.index("TrackPupil"))
    for a, b in bad:
        state[(t >= a) & (t < b)] = STATES.index("BlinkHold")
    w = np.zeros(len(t), dtype=bool)
    for a, b in withdrawn:
        w[(t >= a) & (t < b)] = True
        state[(t >= a) & (t < b)] = STATES.index("Recovery")
    return {"t_s": t, "state": state, "withdrawn": w, "spoiled": np.zeros(len(t), dtype=bool),
            "lateral_mm": np.zeros((len(t), 2)), "axial_mm": np.zeros(len(t))}


def test_spoiled_bscans_are_reacquired_after_the_last_slot(cfg: config.Config) -> None:
    bs, n = cfg.scan.bscan_s, cfg.scan.bscans_per_volume
    margin = cfg.behaviour.reacquire_margin_bscans
    # a hold over slots 100..119 (exactly): 20 spoiled + the margin before them
    a = _trace(cfg, 6.0, [(0.5 + 100 * bs, 0.5 + 120 * bs - 1e-6)])
    acq = reacquire.acquire(a, 0.5, cfg, reacquire=True)
    assert acq.complete and acq.reacquired == 20 + margin
    assert acq.t_end_s == pytest.approx(0.5 + (n + 20 + margin) * bs)
    redone = np.flatnonzero(acq.times_s >= 0.5 + n * bs - 1e-9)
    assert redone.tolist() == list(range(100 - margin, 120))
    v = reacquire.score_slots(a, acq, cfg)
    assert v["bscans_reacquired"] == 20 + margin and v["usable"]
    assert v["time_lost_s"] == pytest.approx((20 + margin) * bs, abs=1e-4)
    # without re-acquisition (the paper's modes) the volume keeps its slots
    plain = reacquire.acquire(a, 0.5, cfg, reacquire=False)
    assert plain.reacquired == 0 and plain.t_end_s == pytest.approx(0.5 + n * bs)


def test_a_rescan_spoiled_again_goes_round_and_a_withdrawal_abandons_the_volume(
    cfg: config.Config,
) -> None:
    bs, n = cfg.scan.bscan_s, cfg.scan.bscans_per_volume
    t_end = 0.5 + n * bs
    a = _trace(cfg, 8.0, [(0.5 + 10 * bs, 0.5 + 11 * bs - 1e-6), (t_end, t_end + bs - 1e-6)])
    acq = reacquire.acquire(a, 0.5, cfg, reacquire=True)
    margin = cfg.behaviour.reacquire_margin_bscans
    assert acq.complete and acq.reacquired > 1 + margin  # the first re-scan was spoiled too
    w = _trace(cfg, 8.0, [], withdrawn=[(1.0, 2.0)])
    gone = reacquire.acquire(w, 0.5, cfg, reacquire=True)
    assert not gone.complete and gone.why_incomplete == "withdrawn during the volume"
    assert not reacquire.score_slots(w, gone, cfg)["usable"]


def test_bscans_of_the_lid_show_no_apex(cfg: config.Config) -> None:
    bs, n = cfg.scan.bscan_s, cfg.scan.bscans_per_volume
    a = _trace(cfg, 6.0, [])
    a["spoiled"][(a["t_s"] >= 0.5) & (a["t_s"] < 0.5 + 40 * bs - 1e-6)] = True
    acq = reacquire.acquire(a, 0.5, cfg, reacquire=False)
    v = reacquire.score_slots(a, acq, cfg)
    assert v["bscans_on_lid"] == 40
    assert v["apex_fraction"] == pytest.approx(1 - 40 / n, abs=1e-4)
    assert not v["stable"]


def test_the_rendered_pupil_camera_draws_the_patients_lid(cfg: config.Config) -> None:
    """Image sensors: the inline camera's frame shows the pupil with the lid open and none while
    the behaviour's blink holds the lid shut."""
    from octbot.sim.rendered_cameras import PupilScene
    from octbot.tracking.pupil import detect_pupil

    cfg = _aligned_cfg(cfg)
    world = SimWorld(cfg)
    world.head.behaviour = _behaviour(cfg, blink_times_s=(1.0,))
    b = cfg.sim.behaviour
    t_shut = 1.0 + b.blink_closing_fraction * b.blink_duration_ms * 1e-3
    scene = PupilScene(world, cfg.sim.image, world.rng(4))
    px_per_mm = scene.inline.intrinsics.fx_px / cfg.control.working_distance_mm
    exposure = cfg.sim.pupil_camera.inline_exposure_ms * 1e-3
    shut = scene.prepare("inline", t_shut, exposure)()
    open_ = scene.prepare("inline", 0.5, exposure)()
    assert detect_pupil(open_, px_per_mm) is not None
    assert detect_pupil(shut, px_per_mm) is None
