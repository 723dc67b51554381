"""The eye's state estimate for mode `predictive` (our own, not the paper's): a Kalman filter.

Pure and synchronous: no clock, no I/O. The controller feeds it the trackers' measurements of the
corneal apex in the robot frame, each with the time its frame was taken (not when it arrived), and
asks for the apex at any later time.

Motion model: per axis, a constant acceleration driven by white jerk of spectral density q
(mm²/s⁵, one per axis), the axes independent. Why acceleration and not only velocity: the aiming
chain has to predict ≈10 ms past the newest frame; a constant-velocity prediction of a sine errs
by a fraction that grows as (ωL)², a constant-acceleration one as (ωL)³, and the eye's own motions
(a stage step's 0.3 g ramps, physiologic tremor) do accelerate over that horizon.

Timestamps, not arrival order: the pupil tracker's frames arrive ≈5 ms after they were taken, the
eye cameras' ≈75 ms after, so every eye-camera measurement is older than the pupil samples fused
before it. Each fused measurement keeps its posterior; a late one is inserted where its timestamp
puts it and the measurements after it are fused again from the posterior before it. One older than
the kept history (`history_s`) is dropped and counted.

The process noise is raised on an axis whose innovation lies beyond a gate (a manoeuvre: the eye
starts a step): low noise while the eye holds still or drifts, the bandwidth of a fast filter
while it jumps.
The gate's σ is the noise each tracker shows, learned from its innovations
(control/innovation_noise.py), never below the configured figure: on noisier cameras than Table
I's, a 4σ gate on the configured noise would trip on noise. Innovations beyond the configured
noise's gate `maneuver_persist_frames` times in a row on one side are a manoeuvre too: noise is
white, motion the model misses is not.

A tracker that drops out leaves the estimate predicting from its last measurements; `predict`
extrapolates at most `max_horizon_s` past the newest one (beyond it, the position extrapolated so
far is held), so a lost eye does not drift away on its last velocity. Whether the eye or the pupil
is lost is the state machine's judgement from the measurements' ages (controller.py), not this
module's.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from octbot.control.innovation_noise import WEIGHTLESS_VAR_MM2, InnovationScale
from octbot.state import Vec

Arr = NDArray[np.float64]


def transition(h_s: float) -> Arr:
    """State transition over h for the state (position, velocity, acceleration)."""
    return np.array([[1.0, h_s, 0.5 * h_s * h_s], [0.0, 1.0, h_s], [0.0, 0.0, 1.0]])


def process_noise(h_s: float, q: Arr) -> Arr:
    """Discretized white-jerk noise over h (the exact integral for the constant-acceleration
    model), per axis: q holds each axis' spectral density, the result is (axes, 3, 3)."""
    h2, h3, h4, h5 = h_s**2, h_s**3, h_s**4, h_s**5
    return np.asarray(q, dtype=float)[:, None, None] * np.array(
        [
            [h5 / 20.0, h4 / 8.0, h3 / 6.0],
            [h4 / 8.0, h3 / 3.0, h2 / 2.0],
            [h3 / 6.0, h2 / 2.0, h_s],
        ]
    )


@dataclass(frozen=True)
class Measurement:
    t_s: float
    z_mm: Vec  # apex, robot frame
    var_mm2: Vec  # per-axis measurement variance
    reset_position: bool = False  # a tracker re-acquired: take its position, keep the velocity
    # which tracker measured it: the noise each one actually shows is learned apart
    # (control/innovation_noise.py)
    source: str = ""


@dataclass
class _Posterior:
    t_s: float
    x: Arr  # (3 axes, 3 states)
    p: Arr  # (3 axes, 3, 3)
    maneuver_until_s: Arr  # per axis: the raised process noise holds until then
    # per axis: ν / √(P⁻ + R), the innovation normalized by the configured noise's innovation
    # spread (None: no innovation, the first measurement or a reset)
    innovation: Arr | None = None
    gated: Arr | None = None  # per axis: the innovation lay beyond the gate
    # per axis: how many measurements in a row lay beyond the configured noise's gate, on one
    # side (signed: the side); None: none yet
    run: Arr | None = None


class EyeEstimator:
    """Kalman filter of the apex (robot frame), measurements fused by their timestamps."""

    def __init__(
        self,
        jerk_psd_mm2_s5: Vec,
        history_s: float,
        max_horizon_s: float,
        maneuver_gate_sigma: float = 3.0,
        maneuver_q_factor: float = 1000.0,
        maneuver_hold_s: float = 0.02,
        initial_velocity_sd_mm_s: float = 100.0,
        initial_accel_sd_mm_s2: float = 3000.0,
        noise_window_s: float = 0.0,
        noise_min_samples: int = 1,
        maneuver_persist_frames: int = 0,
    ) -> None:
        self.q = np.broadcast_to(np.asarray(jerk_psd_mm2_s5, dtype=float), (3,)).copy()
        self.history_s = history_s
        self.max_horizon_s = max_horizon_s
        self.gate2 = maneuver_gate_sigma**2
        self.maneuver_q_factor = maneuver_q_factor
        self.maneuver_hold_s = maneuver_hold_s
        self._v0 = initial_velocity_sd_mm_s**2
        self._a0 = initial_accel_sd_mm_s2**2
        self._meas: list[Measurement] = []
        self._post: list[_Posterior] = []  # posterior after each of _meas
        self._base: _Posterior | None = None  # the state before the oldest kept measurement
        self.dropped_late = 0  # measurements older than the kept history
        # axes whose manoeuvre raises `coupled_axis` too (None: each axis on its own)
        self.coupled_from: tuple[int, ...] | None = None
        self.coupled_axis = 0
        # the noise the trackers show, learned from the innovations (0 s: not learned): the
        # gate's σ. Not the gain's: weighing the measurements by it as well was measured worse
        # (a 735 µm step peak for 528; 128 µm physiologic axial RMS for 46, in twice the noise)
        self.noise = (
            InnovationScale(noise_window_s, noise_min_samples) if noise_window_s > 0 else None
        )
        self.persist_frames = maneuver_persist_frames
        self.gated = 0  # innovations beyond the gate (axes × measurements)

    # ------------------------------------------------------------------------------ state
    @property
    def initialized(self) -> bool:
        return bool(self._post) or self._base is not None

    @property
    def newest_t_s(self) -> float | None:
        if self._post:
            return self._post[-1].t_s
        return None if self._base is None else self._base.t_s

    def reset(self) -> None:
        self._meas.clear()
        self._post.clear()
        self._base = None
        if self.noise is not None:
            self.noise.reset()

    def _newest(self) -> _Posterior | None:
        return self._post[-1] if self._post else self._base

    # ------------------------------------------------------------------------ measurements
    def add(self, m: Measurement) -> bool:
        """Fuse a measurement by its timestamp. False: it was dropped (older than the history,
        or not finite)."""
        if not (np.all(np.isfinite(m.z_mm)) and np.all(np.isfinite(m.var_mm2))):
            return False
        newest = self.newest_t_s
        if newest is None:
            self._meas.append(m)
            self._post.append(self._initial(m))
            return True
        if self._base is not None and m.t_s < self._base.t_s:
            self.dropped_late += 1
            return False
        times = [x.t_s for x in self._meas]
        i = bisect.bisect_right(times, m.t_s)
        self._meas.insert(i, m)
        del self._post[i:]
        rest = self._meas[i:]
        if i > 0:
            post = self._post[i - 1]
        elif self._base is not None:
            post = self._base
        else:  # older than every one so far, with nothing before them: it starts the filter
            post = self._initial(m)
            self._post.append(post)
            rest = rest[1:]
        for meas in rest:
            post = self._fuse(post, meas)
            self._post.append(post)
        # the new measurement's own innovation, once (those fused again after it are counted
        # when they arrived)
        new = self._post[i]
        if self.noise is not None and new.innovation is not None:
            self.noise.add(m.source, m.t_s, new.innovation, m.var_mm2)
        if new.gated is not None:
            self.gated += int(np.count_nonzero(new.gated))
        self._prune()
        return True

    def _initial(self, m: Measurement) -> _Posterior:
        x = np.zeros((3, 3))
        x[:, 0] = m.z_mm
        p = np.zeros((3, 3, 3))
        p[:, 0, 0] = m.var_mm2
        p[:, 1, 1] = self._v0
        p[:, 2, 2] = self._a0
        return _Posterior(m.t_s, x, p, np.full(3, -np.inf))

    def _fuse(self, prior: _Posterior, m: Measurement) -> _Posterior:
        h = max(m.t_s - prior.t_s, 0.0)
        f = transition(h)
        x = prior.x @ f.T  # each axis' state row, propagated
        fpf = f @ prior.p @ f.T
        p = fpf + process_noise(h, self.q)
        # manoeuvre: a measurement beyond the gate on an axis says the eye's jerk is not the
        # stationary eye's: that axis' process noise is raised for this step, so the estimate
        # follows a step within a frame or two instead of lagging it by the low-noise bandwidth
        # (held for a while: the first frames of a step correct the position, the acceleration
        # state needs a few more at the raised bandwidth)
        nu = m.z_mm - x[:, 0]
        nu2 = nu**2
        s_cfg = p[:, 0, 0] + m.var_mm2  # the innovation variance the configured noise implies
        # ... and the one the innovations show (control/innovation_noise.py): the gate's σ
        lam = None if self.noise is None else self.noise.factor(m.source)
        s_seen = s_cfg if lam is None else lam * s_cfg
        outside = nu2 > self.gate2 * s_seen
        # persistence: beyond the configured noise's gate on `persist_frames` measurements in a
        # row, on one side, is motion the model misses (a fast sine's lag), not noise, which is
        # white: a manoeuvre even when the learned noise has grown with that motion's innovations
        side = np.where(nu2 > self.gate2 * s_cfg, np.sign(nu), 0.0)
        run = np.zeros(3) if prior.run is None else prior.run
        run = np.where(side == 0.0, 0.0, np.where(np.sign(run) == side, run + side, side))
        # an axis the measurement does not measure neither extends nor breaks a run
        run = np.where(m.var_mm2 < WEIGHTLESS_VAR_MM2, run, prior.run if prior.run is not None
                       else 0.0)
        if self.persist_frames > 0:
            outside = outside | (np.abs(run) >= self.persist_frames)
        if self.coupled_from is not None and np.any(outside[list(self.coupled_from)]):
            outside[self.coupled_axis] = True
        until = np.where(outside, m.t_s + self.maneuver_hold_s, prior.maneuver_until_s)
        raised = until >= m.t_s
        if np.any(raised):
            q = np.where(raised, self.q * self.maneuver_q_factor, self.q)
            p = fpf + process_noise(h, q)
        if m.reset_position:
            # re-acquired after a gap: the other tracker's estimate may be off by its bias
            # (eye cameras: ≈0.5 mm); jumping the position, not the velocity, keeps that offset
            # from being read as motion
            x = x.copy()
            x[:, 0] = m.z_mm
            x[:, 2] = 0.0
            p = p.copy()
            p[:, 0, :] = 0.0
            p[:, :, 0] = 0.0
            p[:, 0, 0] = m.var_mm2
            return _Posterior(m.t_s, x, p, until, run=run)
        s = p[:, 0, 0] + m.var_mm2  # innovation variance per axis (H = [1, 0, 0])
        k = p[:, :, 0] / s[:, None]  # (3 axes, 3)
        x = x + k * (m.z_mm - x[:, 0])[:, None]
        p = p - k[:, :, None] * p[:, 0, None, :]
        p = 0.5 * (p + np.transpose(p, (0, 2, 1)))  # keep it symmetric against rounding
        return _Posterior(m.t_s, x, p, until, nu / np.sqrt(s_cfg), outside, run)

    def _prune(self) -> None:
        newest = self._post[-1].t_s
        n = 0
        while n < len(self._meas) - 1 and self._meas[n].t_s < newest - self.history_s:
            n += 1
        if n:
            self._base = self._post[n - 1]
            del self._meas[:n]
            del self._post[:n]

    # -------------------------------------------------------------------------- prediction
    def predict(self, t_s: float, order: int = 2) -> tuple[Vec, Vec] | None:
        """(position, velocity) of the apex at `t_s` by the motion model, the acceleration used up
        to `order` (1: constant velocity, 2: constant acceleration). None before any measurement."""
        post = self._newest()
        if post is None:
            return None
        h = min(t_s - post.t_s, self.max_horizon_s)
        x = post.x
        pos = x[:, 0] + x[:, 1] * h
        vel = x[:, 1].copy()
        if order >= 2:
            pos = pos + 0.5 * x[:, 2] * h * h
            vel = vel + x[:, 2] * h
        return pos, vel

    def maneuvering(self, axis: int, t_s: float) -> bool:
        """Whether `axis`' raised process noise (a manoeuvre) holds at `t_s` in the newest
        posterior."""
        post = self._newest()
        return post is not None and t_s <= float(post.maneuver_until_s[axis])

    def position_sd_mm(self) -> Vec | None:
        post = self._newest()
        return None if post is None else np.sqrt(post.p[:, 0, 0])
