"""The OCT engine inside the daemon: it runs the engine's threads, hops each processed B-scan and
volume onto the asyncio loop (one `call_soon_threadsafe` each, so SharedState is only written from
the loop's thread) and takes the operator's OCT commands (live B-scans on/off, acquire a volume).

Nothing here runs on the 4 ms path: acquisition, synthesis, processing and the volume metrics all
run in the engine's worker threads; the loop only stores references."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from concurrent.futures import Future

import numpy as np

from octbot.oct import scan as scan_patterns
from octbot.oct.apex import ApexDepth, ApexPublisher
from octbot.oct.config import OctConfig
from octbot.oct.engine import BScan, OctEngine, RawSource
from octbot.oct.metrics import volume_metrics
from octbot.oct.processing import Processor, RollingBackground
from octbot.oct.spoil import SpoilTracker
from octbot.oct.volume import Volume
from octbot.state import BScanImage, ControlStatus, SharedState, Stamped, VolumeImages

log = logging.getLogger("octbot.oct")


def bscan_image(cfg: OctConfig, t_s: float, pattern: str, index: int,
                image_depth_major: np.ndarray) -> BScanImage:
    """A processed B-scan as SharedState holds it (depth × lateral, as displayed)."""
    width = cfg.scan_width_mm if pattern == "raster" else cfg.cross_length_mm
    return BScanImage(t_s, pattern, index, image_depth_major, width, cfg.depth_window_mm,
                      (cfg.display_min_db, cfg.display_max_db))


def publish_bscan(state: SharedState, device: str, img: BScanImage, t_received_s: float) -> None:
    """Store a B-scan and count it against the OCT device's health (the event loop's thread)."""
    state.bscan.put(img, t_received_s)
    h = state.device(device)
    h.samples += 1
    h.last_t_s = img.t_s


def volume_images(v: Volume, cfg: OctConfig) -> VolumeImages:
    """What the daemon keeps of a volume: its MIP, middle B-scan (depth × lateral) and the image
    metrics, computed from the volume alone (on the engine's worker thread)."""
    m = volume_metrics(v.data, v.mip, cfg, v.pixel_mm, v.extent_mm)
    mid = v.data.shape[0] // 2
    return VolumeImages(
        t_s=v.t_start_s,
        mip_u8=v.mip,
        middle_bscan_u8=np.ascontiguousarray(v.data[mid].T),
        width_mm=v.extent_mm[0],
        height_mm=v.extent_mm[1],
        depth_mm=cfg.depth_window_mm,
        metrics={
            "apex_found": float(m.apex.found),
            "apex_depth_mm": m.apex.depth_mm,
            "apex_y_mm": m.apex.lateral_mm[0],
            "apex_z_mm": m.apex.lateral_mm[1],
            "pupil_found": float(m.pupil.found),
            "pupil_y_mm": m.pupil.centre_mm[0],
            "pupil_z_mm": m.pupil.centre_mm[1],
            "pupil_diameter_mm": m.pupil.diameter_mm,
            "brightness_u8": m.brightness_u8,
            "missing_bscans": float(v.missing),
            "reacquired_bscans": float(len(v.reacquired)),  # re-scans made (oct/spoil.py)
            "abandoned": float(v.abandoned is not None),
        },
    )


class OctService:
    name = "oct"

    def __init__(self, cfg: OctConfig, source: RawSource, state: SharedState, *,
                 live: bool = True, ready: Callable[[], bool] | None = None,
                 axial: tuple[float, float] | None = None,
                 spoil: SpoilTracker | None = None) -> None:
        self.cfg = cfg
        self.state = state
        # (working distance, stage neutral) mm: the live cross's apex into state.apex
        self.apex = None if axial is None else ApexPublisher(cfg, state, *axial)
        self._live_on_start = live
        self._ready = ready  # e.g. the simulated digitizer has its first geometry
        self._loop: asyncio.AbstractEventLoop | None = None
        # fed from the control status (`_on_status`): the engine re-scans spoiled B-scans
        self.spoil = spoil
        self.engine = OctEngine(cfg, source, on_bscan=self._on_bscan, on_volume=self._on_volume,
                                spoil=spoil)
        self._volume_futures: list[Future[Volume]] = []

    # ---------------------------------------------------------------------- worker threads
    def _on_bscan(self, b: BScan) -> None:
        img = bscan_image(self.cfg, b.t_s, b.pattern, b.index, np.ascontiguousarray(b.image.T))
        self._hop(self._publish_bscan, img)
        if self.apex is not None:
            depth = self.apex.depth(b.pattern, b.index, b.image, b.pixel_mm)
            if depth is not None:
                self._hop(self._publish_apex, (depth, self.apex.mid_time_s(b.t_s)))

    def _on_volume(self, v: Volume) -> None:
        self._hop(self._publish_volume, volume_images(v, self.cfg))

    def _hop(self, fn, arg) -> None:  # type: ignore[no-untyped-def]
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(fn, arg)

    # ------------------------------------------------------------------------- loop thread
    def _publish_bscan(self, img: BScanImage) -> None:
        publish_bscan(self.state, self.name, img, self._now())

    def _publish_volume(self, images: VolumeImages) -> None:
        self.state.volume.put(images, self._now())

    def _publish_apex(self, item: tuple[ApexDepth, float]) -> None:
        assert self.apex is not None and self._loop is not None
        self.apex.publish(self._loop, *item)

    def _on_status(self, stamped: Stamped[ControlStatus]) -> None:
        """Every control status (the loop's thread, under the slot's lock): the tracker only
        takes its lock and records on a change of state."""
        s = stamped.sample
        assert self.spoil is not None
        self.spoil.update(s.t_s, s.state, s.withdrawal is not None)

    def _now(self) -> float:
        return self._loop.time() if self._loop is not None else 0.0

    async def connect(self) -> None:
        self._loop = asyncio.get_running_loop()
        # warm-up before the control loop starts (as the OCT process does before "ready"): the
        # kernels' compilation or cache load holds the GIL for hundreds of ms on a cold start,
        # which inside a run starves the event loop that receives the robot's feedback
        cfg = self.cfg
        await asyncio.to_thread(
            Processor(cfg, RollingBackground(cfg.samples_per_ascan, cfg.background_bscans)).warm_up
        )

    async def close(self) -> None:
        await asyncio.to_thread(self.engine.stop)
        close = getattr(self.engine.source, "close", None)  # a real card: abort its DMA
        if close is not None:
            await asyncio.to_thread(close)

    async def run(self, state: SharedState) -> None:
        """The engine's own threads do the work; this task watches them for failures."""
        h = state.device(self.name)
        while self._ready is not None and not self._ready():
            await asyncio.sleep(0.01)
        if self.spoil is not None:
            latest = state.control.subscribe(self._on_status)
            if latest is not None:
                self._on_status(latest)
        self.engine.start()
        if self._live_on_start:
            self.engine.live()
        h.link = "up"
        errors = 0
        try:
            while True:
                await asyncio.sleep(0.5)
                s = self.engine.stats()
                if s.get("errors", 0) > errors:
                    errors = int(s["errors"])
                    h.errors = errors
                    h.last_error = self.engine.last_error
                    log.error("OCT acquisition error: %s", self.engine.last_error)
        finally:
            if self.spoil is not None:
                state.control.subscribe(None)
            await asyncio.to_thread(self.engine.stop)

    # ---------------------------------------------------------------------------- commands
    def live(self, on: bool) -> None:
        if on:
            self.engine.live()
        else:
            self.engine.pause()

    def acquire_volume(self) -> Future[Volume]:
        fut = self.engine.acquire_volume(scan_patterns.raster(self.cfg))
        self._volume_futures.append(fut)
        del self._volume_futures[:-4]
        return fut

    def stats(self) -> dict[str, float]:
        return self.engine.stats()
