"""The frame contract's helpers (hw/frames.py) and the frame checks every tracker task applies
(tracking/frame_checks.py): properties over arbitrary delivery delays and frame counters."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from octbot.camera import Intrinsics
from octbot.hw.frames import ClockMap, Frame, SequenceCounter
from octbot.tracking.frame_checks import FrameChecks

K = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
delays = st.lists(st.floats(0.0, 0.5), min_size=1, max_size=60)


@given(delays, st.floats(0.0, 0.05), st.floats(-1e3, 1e3))
def test_the_clock_map_never_stamps_a_frame_after_its_arrival_less_the_fixed_delay(
    extra_s: list[float], min_delay_s: float, offset_s: float
) -> None:
    """Frames 10 ms apart on the camera's clock (which runs `offset_s` from the host's) arrive
    `min_delay_s` plus a variable delay later: each is stamped no later than its arrival less
    the fixed delay, and the least-delayed one seen so far maps exactly to its exposure."""
    m = ClockMap(min_delay_s)
    best = float("inf")
    for k, extra in enumerate(extra_s):
        t_hw = 0.01 * k
        t_exposure_host = t_hw - offset_s
        t_host = t_exposure_host + min_delay_s + extra
        t = m.to_host(t_hw, t_host)
        assert t <= t_host - min_delay_s + 1e-9
        best = min(best, extra)
        assert abs(t - (t_exposure_host + best)) < 1e-6  # off by the best delay seen, no more


def test_the_clock_map_restarts_when_the_camera_clock_goes_back() -> None:
    m = ClockMap(0.0)
    m.to_host(100.0, 5.0)  # offset −95
    assert m.to_host(0.5, 10.0) == 10.0  # a reset camera: a new offset, not the old minimum


@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=50))
def test_dropped_frames_are_the_forward_gaps(seqs: list[int]) -> None:
    c = SequenceCounter()
    want = 0
    for prev, seq in zip([None, *seqs], seqs, strict=False):
        lost = c.update(seq)
        gap = 0 if prev is None or seq <= prev + 1 else seq - prev - 1
        assert lost == gap
        want += gap
    assert c.dropped == want


def _frame(seq: int, pixels: np.ndarray, t_s: float = 1.0, age_s: float = 0.01) -> Frame:
    return Frame("cam", seq, t_s, t_s, t_s + age_s, pixels, K,
                 np.zeros(K.shape, np.uint16), 1.0)


def _noise(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, K.shape, dtype=np.uint8)


def test_repeats_late_and_malformed_frames() -> None:
    checks = FrameChecks(K.shape, max_age_s=0.1, frozen_after_frames=3, with_depth=True)
    assert checks.check(_frame(1, _noise(1))).problem is None
    # the same sequence number again (a driver re-delivering): lost, not yet frozen
    v = checks.check(_frame(1, _noise(2)))
    assert v.problem is not None and not v.frozen
    # the same pixels under a new number (a stuck sensor): the third in a row is frozen
    v = checks.check(_frame(2, _noise(2)))
    assert v.frozen and "3 times" in v.problem
    assert checks.check(_frame(3, _noise(3))).problem is None  # a new exposure: good again
    v = checks.check(_frame(4, _noise(4), age_s=0.2))
    assert v.late and checks.late == 1
    v = checks.check(_frame(5, np.zeros((10, 10), np.uint8)))
    assert v.problem.startswith("malformed") and checks.malformed == 1
    no_depth = Frame("cam", 6, 1.0, 1.0, 1.01, _noise(6), K, None, 1.0)
    assert checks.check(no_depth).problem.startswith("malformed")
    bad_time = _frame(7, _noise(7), t_s=float("nan"))
    assert checks.check(bad_time).problem.startswith("malformed")
    assert checks.repeated == 2
