"""The OCT's apex measurement in virtual time (issue 14 item 2): what the engine publishes from the
live cross in real time (oct/service.py), made in the loop for experiments and tests, where the
engine does not run (it paces itself on the real clock).

Every `every_n_bscans`-th slot of the cross's B-scan cadence ([oct] bscan_period_s) a SMALL B-scan
is synthesized from the world's geometry over its acquisition — `ascans` A-scans over `line_mm`
along y through the beam, the centre of the live cross's horizontal arm, which is all that the
apex finder reads of it — and goes through the real `Processor` and `oct.apex.measurement` with
the stage's read-backs from SharedState. It is published `processing_latency_ms` after the live
B-scan's end, stamped with its mid-time, as the engine's would be.

Cost: ≈4 ms of wall time per measurement (synthesis ≈1.5, processing ≈1.8, the finder ≈0.9;
measured at 48 A-scans), hence one in `every_n_bscans` slots.
"""

from __future__ import annotations

import asyncio

import numpy as np

from octbot.oct import apex as oct_apex
from octbot.oct import scan
from octbot.oct.processing import Processor, RollingBackground
from octbot.sim.devices import SimDevice
from octbot.sim.digitizer import (
    BeamGeometry,
    GeometryRecorder,
    RigOptics,
    SimDigitizer,
    world_geometry,
)
from octbot.state import SharedState

_RETRY_S = 0.001  # how often a measurement waiting for the stage's next poll looks again


class SimApexSource(SimDevice):
    name = "oct_apex"

    def __init__(self, world, clock) -> None:  # type: ignore[no-untyped-def]
        super().__init__(world, clock)
        cfg = world.cfg
        self.cfg = cfg
        a = cfg.sim.oct_apex
        self.pattern = scan.line(cfg.oct, length_mm=a.line_mm, ascans=a.ascans)
        self.recorder = GeometryRecorder(history=16)
        # a seed of its own: its speckle and noise are not the volumes' (experiments/oct_volumes)
        self.digitizer = SimDigitizer(cfg.oct, self.recorder, RigOptics.from_config(cfg),
                                      seed=cfg.sim.seed + 1009)
        self.processor = Processor(cfg.oct)
        # The background the live cross's B-scans are processed with: the rolling median over its
        # 512 A-scans across 12 mm, over which the corneal surface spans ≈2.5 mm of depth, so its
        # fringe drops out of the median and the reference arm's DC and fixed pattern remain. A
        # 2 mm line's median would keep the cornea's fringe (12 px of sag) and, rolled over
        # B-scans of a moving eye, subtract it where the eye was: a ghost surface. So the small
        # B-scan takes the no-eye spectra's median, which is what the cross's background holds.
        n = self.pattern.ascans
        empty = self.digitizer.spectra.synthesize(np.zeros((n, 1)), np.zeros((n, 1)))
        self.background = RollingBackground.block_median(empty)
        self.measured = 0  # B-scans measured
        self.found = 0  # ... in which the apex was found

    async def run(self, state: SharedState) -> None:
        a = self.cfg.sim.oct_apex
        health = state.device(self.name)
        health.link = "up"
        loop = asyncio.get_running_loop()
        period_s = self.cfg.oct.bscan_period_s * a.every_n_bscans
        acq_s = a.acquisition_ms * 1e-3
        small_s = self.pattern.active_s
        async for t in self._periodic(1.0 / period_s):
            # the small B-scan is the live one's centre: it starts where the live one's middle is
            t_mid = t + acq_s / 2
            t0 = t_mid - small_s / 2
            await self.clock.sleep_until(t0)
            self.recorder.record(world_geometry(self.world, t0))
            await self.clock.sleep_until(t0 + small_s)
            g1 = world_geometry(self.world, t0 + small_s)
            self.recorder.record(g1)
            if self._apex_in_window(g1):
                raw = self.digitizer.read(self.pattern, 0, t0)
                image = self.processor.bscan(raw.data, background=self.background,
                                             update_background=False)
                depth = oct_apex.image_depth(image, self.cfg.oct, self.processor.pixel_mm,
                                             self.pattern.extent_mm[0])
            else:
                depth = oct_apex.NOT_FOUND
            self.measured += 1
            self.found += int(depth.found)
            t_pub = t + acq_s + a.processing_latency_ms * 1e-3
            loop.call_at(t_pub, self._publish, state, depth, t_mid)
            health.samples += 1
            health.last_t_s = t_mid

    def _apex_in_window(self, g: BeamGeometry) -> bool:
        """Whether the apex lies within the window's depth (sim/digitizer.py's convention), where
        the cornea's apex can show at all. Outside it the B-scan would show no apex (none, or
        the iris and lens below a cornea above the window: dimmer than the finder's floor), and
        it is not synthesized: ≈4 ms of wall time each while the scanner approaches."""
        o = self.digitizer.optics
        depth = o.apex_target_depth_mm + (g.apex_mm[0] - g.scanner_mm[0] - o.working_distance_mm) \
            - (g.ref_arm_mm - o.stage_neutral_mm)
        return g.eye_present and 0.0 <= depth <= self.cfg.oct.depth_window_mm

    def _publish(self, state: SharedState, depth: oct_apex.ApexDepth, t_mid_s: float,
                 tries: int = 0) -> None:
        c = self.cfg
        stage = oct_apex.stage_samples(state.stage.recent())
        if not oct_apex.stage_covers(stage, t_mid_s) and tries * _RETRY_S < (
            c.oct.apex_stage_wait_ms * 1e-3
        ):
            # as the engine does: the stage's next poll is awaited, to interpolate to it
            asyncio.get_running_loop().call_later(
                _RETRY_S, self._publish, state, depth, t_mid_s, tries + 1
            )
            return
        m = oct_apex.measurement(depth, t_mid_s, stage, c.oct, c.control.working_distance_mm,
                                 c.control.stage_neutral_mm)
        state.apex.put(m, self.clock.now())
