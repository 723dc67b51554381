"""Issue 14 item 3, the engine's side: the B-scans a blink spoils are acquired again after the
volume's last slot (oct/spoil.py's rule), the volume completes after them with their data, a
re-scan spoiled too goes round again, the cap and a withdrawal abandon the volume, and without a
tracker the engine makes one pass as before. Unpaced, on a fixed clock: slot b starts at
b × the B-scan period, so the times are exact."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from octbot import config
from octbot.daemon import Daemon
from octbot.oct import config as oct_config
from octbot.oct import scan
from octbot.oct.engine import OctEngine
from octbot.oct.scan import RawBscan, ScanPattern
from octbot.oct.spoil import RescanQueue, SpoilTracker, with_margin
from octbot.oct.volume import Volume
from octbot.sim.digitizer import SimDigitizer, aligned_geometry, static_geometry
from octbot.state import Stamped
from virtual_rig import run_daemon_real
from waiting import stall_tolerant, wait_for_async

CFG = oct_config.default()
RASTER = scan.raster(CFG, ascans=48, bscans=16)
BS = RASTER.bscan_period_s
MARGIN = 2


class LidSource:
    """The simulated digitizer's eye, except during `lid` (slot-start times, in B-scan periods):
    a flat spectrum (the lid images no cornea). Records each read (index, start time)."""

    def __init__(self, lid: list[tuple[float, float]]) -> None:
        self.eye = SimDigitizer(CFG, static_geometry(aligned_geometry()), seed=3)
        self.lid = lid
        self.reads: list[tuple[int, float]] = []

    def read(self, pattern: ScanPattern, index: int, t_s: float, *,
             volume_id: int | None = None) -> RawBscan:
        self.reads.append((index, t_s))
        raw = self.eye.read(pattern, index, t_s, volume_id=volume_id)
        k = t_s / BS
        if any(a <= k < b for a, b in self.lid):
            flat = np.full_like(raw.data, 2048)
            return dataclasses.replace(raw, data=flat)
        return raw


def _tracker(blinks: list[tuple[float, float]], withdraw_at: float | None = None,
             max_fraction: float = 1.0) -> SpoilTracker:
    """TrackPupil from before the volume, BlinkHold over `blinks` (in B-scan periods)."""
    tr = SpoilTracker(MARGIN, max_fraction, keep_s=100.0)
    tr.update(-1.0, "TrackPupil", False)
    for a, b in blinks:
        tr.update(a * BS, "BlinkHold", False)
        tr.update(b * BS, "TrackPupil", False)
    if withdraw_at is not None:
        tr.update(withdraw_at * BS, "TrackPupil", True)
    return tr


def _acquire(tracker: SpoilTracker | None, source: LidSource) -> tuple[Volume, dict[str, float]]:
    with OctEngine(CFG, source, now=lambda: 0.0, pace=False, spoil=tracker) as eng:
        vol = eng.acquire_volume(RASTER).result(timeout=60)
        assert eng.drain(10.0)
        return vol, eng.stats()


def _row_means(vol: Volume) -> np.ndarray:
    return vol.data.reshape(vol.data.shape[0], -1).mean(axis=1)


def _rescan_reads(source: LidSource) -> list[int]:
    return [i for i, t in source.reads if t >= RASTER.bscans * BS - 1e-12]


def test_spoiled_bscans_and_their_margin_are_rescanned_after_the_pass():
    # the lid over slots 5 and 6: they, and MARGIN = 2 before them, are spoiled
    blink = [(5.2, 6.5)]
    src = LidSource(blink)
    vol, stats = _acquire(_tracker(blink), src)
    assert vol.reacquired == (3, 4, 5, 6) and stats["rescans"] == 4
    assert _rescan_reads(src) == [3, 4, 5, 6]
    # at the slots after the volume's last, in order
    assert [t / BS for i, t in src.reads[16:]] == pytest.approx([16, 17, 18, 19])
    assert vol.complete and vol.abandoned is None
    assert vol.t_end_s == pytest.approx(19 * BS)
    # the re-scans' data are in the rows: the lid's row (slot 6 started under it) is bright again
    assert _row_means(vol)[6] >= 0.7 * np.median(_row_means(vol))


def test_without_a_tracker_the_volume_is_one_pass_as_before():
    blink = [(5.2, 6.5)]
    src = LidSource(blink)
    vol, stats = _acquire(None, src)
    assert [i for i, _ in src.reads] == list(range(16))
    assert vol.reacquired == () and vol.complete and stats["rescans"] == 0
    assert _row_means(vol)[6] < 0.5 * np.median(_row_means(vol))  # the lid's row stays dark


def test_a_rescan_spoiled_again_goes_round_with_its_margin():
    # a second blink over the re-scan of 4 (at slot 17): 4 and the re-scan before it (3) again
    blinks = [(5.2, 6.5), (17.3, 17.6)]
    src = LidSource(blinks)
    vol, _ = _acquire(_tracker(blinks), src)
    assert vol.reacquired == (3, 4, 5, 6, 3, 4)
    assert vol.complete and vol.t_end_s == pytest.approx(21 * BS)


def test_rescans_past_the_limit_abandon_the_volume():
    blink = [(5.2, 6.5)]
    src = LidSource(blink)
    vol, stats = _acquire(_tracker(blink, max_fraction=3 / 16), src)  # 3 re-scans at most
    assert vol.reacquired == (3, 4, 5)
    assert vol.abandoned == "re-scans past the limit" and not vol.complete
    assert stats["volumes_abandoned"] == 1


def test_a_withdrawal_during_the_volume_abandons_it():
    src = LidSource([])
    vol, _ = _acquire(_tracker([(5.2, 6.5)], withdraw_at=10.0), src)
    assert vol.abandoned == "withdrawn during the volume" and not vol.complete
    assert vol.reacquired == () and len(src.reads) == 16


def test_a_withdrawal_during_the_rescans_abandons_it():
    src = LidSource([])
    vol, _ = _acquire(_tracker([(5.2, 6.5)], withdraw_at=17.5), src)
    assert vol.abandoned == "withdrawn during re-scans" and vol.reacquired == (3, 4)


@settings(max_examples=60, deadline=None)
@given(bad=st.lists(st.booleans(), min_size=1, max_size=40), margin=st.integers(0, 4),
       limit=st.integers(0, 60), again=st.lists(st.booleans(), max_size=80))
def test_the_rescan_queue_only_rescans_spoiled_slots_and_stops_at_its_limit(
        bad: list[bool], margin: int, limit: int, again: list[bool]) -> None:
    spoiled = with_margin(bad, margin)
    q = RescanQueue(bad, margin, limit)
    assert list(q.queue) == [int(k) for k in np.flatnonzero(spoiled)]
    for b in again:
        if not q or q.over_limit:
            break
        q.done(q.pop(), b)
    assert q.made <= limit
    assert set(q.order) <= set(np.flatnonzero(spoiled).tolist())
    assert all(k in q.order or k in q.queue for k in np.flatnonzero(spoiled))


class FailingSource(LidSource):
    """The card fails at its `fail_at`-th read (0-based) of the run."""

    def __init__(self, fail_at: int) -> None:
        super().__init__([])
        self.fail_at = fail_at

    def read(self, pattern: ScanPattern, index: int, t_s: float, *,
             volume_id: int | None = None) -> RawBscan:
        if len(self.reads) == self.fail_at:
            self.reads.append((index, t_s))
            raise OSError("card lost")
        return super().read(pattern, index, t_s, volume_id=volume_id)


@pytest.mark.parametrize("with_tracker", [True, False], ids=["tracker", "no-tracker"])
def test_a_card_that_fails_mid_volume_abandons_it_instead_of_hanging(with_tracker: bool) -> None:
    # the 6th read raises: the volume is delivered, flagged, its B-scans 5.. missing, the error
    # counted; before, its future never resolved (the volume waited on B-scans that never came)
    tracker = _tracker([]) if with_tracker else None
    with OctEngine(CFG, FailingSource(5), now=lambda: 0.0, pace=False, spoil=tracker) as eng:
        vol = eng.acquire_volume(RASTER).result(timeout=60)
        assert eng.drain(10.0)
        errors = eng.stats()["errors"]
    assert vol.abandoned is not None and "card lost" in vol.abandoned and not vol.complete
    assert vol.received.tolist() == [True] * 5 + [False] * (RASTER.bscans - 5)
    assert errors == 1


def test_a_card_that_fails_in_a_rescan_abandons_the_volume_with_its_first_pass() -> None:
    # a blink over slots 5–6 queues re-scans of 3..6; the first re-scan read (the 17th) fails
    source = FailingSource(RASTER.bscans)
    with OctEngine(CFG, source, now=lambda: 0.0, pace=False,
                   spoil=_tracker([(5, 7)])) as eng:
        vol = eng.acquire_volume(RASTER).result(timeout=60)
        assert eng.drain(10.0)
    assert vol.abandoned is not None and "card lost" in vol.abandoned
    assert vol.received.all()  # every row has its first pass's data
    assert vol.reacquired == (3,)  # the re-scan that was under way when the card failed


def test_the_tracker_keeps_bounded_memory():
    tr = SpoilTracker(MARGIN, 1.0, keep_s=1.0)
    for i in range(1000):
        tr.update(0.01 * i, "BlinkHold" if i % 2 else "TrackPupil", False)
    assert tr.intervals() <= 60  # a second's worth of 20 ms intervals, plus the open one
    # the last: BlinkHold [9.97, 9.98), TrackPupil [9.98, 9.99), BlinkHold from 9.99 (open)
    assert tr.spoiled(9.972, 9.978) and not tr.spoiled(9.982, 9.988) and tr.spoiled(9.995, 20.0)
    assert not tr.spoiled(0.012, 0.015)  # BlinkHold [0.01, 0.02), long pruned: forgotten
    assert not tr.withdrew(0.0, 10.0)


# --------------------------------------------------------------------- the process-mode pipe
@pytest.mark.parametrize("process", [True, False], ids=["own-process", "threads"])
def test_a_forced_blink_hold_is_rescanned_in_the_daemon(cfg: config.Config, process: bool) -> None:
    # our mode with the behaviour on; a BlinkHold status forced during the volume reaches the
    # engine (a pipe message to the child, or the tracker on the loop's thread) and is re-scanned
    c = config.replace(cfg, oct={"bscans_per_volume": 64, "ascans_per_bscan": 128,
                                 "queue_bscans": 64},
                       control={"mode": "pupil+aiming+compensated"},
                       behaviour={"compensated": True},
                       daemon={"oct_process": process})

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        def tracking() -> bool:
            s = d.state.control.get()
            return s is not None and s.aligned and s.state == "TrackPupil"

        await wait_for_async(tracking, 30.0, "alignment")
        d.command("acquire")

        def first_pass() -> bool:  # the volume's B-scans are coming in: its first pass is on
            b = d.state.bscan.get()
            return b is not None and b.kind == "raster"

        await wait_for_async(first_pass, 20.0, "the volume's first B-scan")
        latest = d.state.control.latest
        assert latest is not None
        forced = dataclasses.replace(latest.sample, t_s=d.clock.now(), state="BlinkHold")
        d.rig.oct._on_status(Stamped(latest.seq, latest.t_received_s, forced))  # type: ignore[union-attr]
        # the loop's next status (TrackPupil) closes the interval, 4 ms on
        await wait_for_async(lambda: d.state.volume.get() is not None, 20.0, "a volume")
        return d.state.volume.get()

    vol = run_daemon_real(stall_tolerant(c), script)
    assert vol is not None
    assert vol.metrics["reacquired_bscans"] >= 1.0  # without the forced status: none (tried)
    if vol.metrics["abandoned"] == 0.0:
        assert vol.metrics["missing_bscans"] == 0.0
