"""The simulated OCT engine in a process of its own (`daemon.oct_process`).

Synthesis and processing hold the GIL for stretches of Python between their numpy/numba calls; in
the daemon's process every such stretch can delay the 4 ms loop's wake-up by up to the interpreter's
switch interval. In a child process they cannot: the two meet only through two pipes.

- parent → child: the beam geometry (recorded on the event loop's thread at the EGM rate, a small
  tuple each), the operator's commands (live on/off, acquire a volume, stop) and, when the engine
  re-scans spoiled B-scans (`rescan`), each change of the control status's state (`("status",
  t_s, state, withdrawing)`: the child's engine keeps its own `SpoilTracker`);
- child → parent: each processed B-scan (uint8 image + metadata), each volume's MIP, middle B-scan
  and image metrics, and the engine's counters twice a second.

A receiver thread in the parent takes them off the pipe and hops them onto the loop with one
`call_soon_threadsafe` each, so they reach SharedState on the event loop's thread, as with
`OctService`. Both processes read the same CLOCK_MONOTONIC, so timestamps agree.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing as mp
import threading
import time
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler as _ForkingPickler
from typing import TYPE_CHECKING, Any

import numpy as np

from octbot.clock import DAEMON_PRIORITY, enter_realtime
from octbot.config import Config
from octbot.oct.apex import ApexPublisher
from octbot.oct.processing import pixel_mm as processing_pixel_mm
from octbot.oct.service import bscan_image, publish_bscan
from octbot.state import BScanImage, ControlStatus, SharedState, Stamped, VolumeImages

if TYPE_CHECKING:
    from octbot.oct.engine import RawSource

log = logging.getLogger("octbot.oct")


# ------------------------------------------------------------------------------------ the child
# What the child builds its digitizer with: (digitizer, what takes a geometry sample). A module-
# level function (the spawned child imports it by name), chosen by the daemon where it assembles
# the rig (`sim.digitizer.process_digitizer` on the simulated one): this module never imports sim.
# A real digitizer takes no geometry (None): the engine then starts at once.
DigitizerFactory = Callable[[Config], "tuple[RawSource, Callable[[object], None] | None]"]


def _child(
    cfg: Config, make_digitizer: DigitizerFactory, geom: Connection, out: Connection,
    rescan: bool = False,
) -> None:
    from octbot.oct import scan as scan_patterns
    from octbot.oct.engine import BScan, OctEngine
    from octbot.oct.processing import Processor, RollingBackground
    from octbot.oct.service import volume_images
    from octbot.oct.spoil import tracker_for
    from octbot.oct.volume import Volume

    oc = cfg.oct
    send_lock = threading.Lock()

    def send(msg: tuple[Any, ...]) -> None:
        with send_lock, contextlib.suppress(BrokenPipeError, OSError):
            out.send(msg)

    def on_bscan(b: BScan) -> None:
        send(("bscan", b.t_s, b.pattern, b.index, np.ascontiguousarray(b.image.T)))

    def on_volume(v: Volume) -> None:
        send(("volume", volume_images(v, oc)))

    digitizer, on_geometry = make_digitizer(cfg)
    spoil = tracker_for(oc, cfg.behaviour) if rescan else None
    engine = OctEngine(oc, digitizer, on_bscan=on_bscan, on_volume=on_volume, spoil=spoil)
    # Compile the processing kernels before saying "ready": the parent starts its control loop
    # only then, so compilation (seconds on a cold cache, GIL held) is never inside a run.
    Processor(oc, RollingBackground(oc.samples_per_ascan, oc.background_bscans)).warm_up()
    send(("ready",))
    started = on_geometry is None
    if started:
        engine.start()
    last_stats = 0.0
    try:
        while True:
            msg = geom.recv() if geom.poll(0.5) else ("tick",)
            kind = msg[0]
            if kind == "geometry" and on_geometry is not None:
                on_geometry(msg[1])
                if not started:
                    engine.start()
                    started = True
            elif kind == "live":
                if msg[1]:
                    engine.live()
                else:
                    engine.pause()
            elif kind == "status" and spoil is not None:
                spoil.update(msg[1], msg[2], msg[3])
            elif kind == "acquire":
                engine.acquire_volume(scan_patterns.raster(oc))
            elif kind == "stop":
                break
            now = time.monotonic()
            if now - last_stats >= 0.5:
                last_stats = now
                send(("stats", engine.stats(), engine.last_error))
    except (EOFError, OSError, KeyboardInterrupt):
        pass  # the parent went away
    finally:
        engine.stop()
        close = getattr(digitizer, "close", None)  # a real card: abort its DMA, free its buffers
        if close is not None:
            close()


# ----------------------------------------------------------------------------------- the parent
PIPE_BYTES = 1 << 20  # Linux's default pipe-max-size: what an unprivileged process may ask for


def _widen_pipe(fd: int) -> None:
    """Ask for a `PIPE_BYTES` pipe buffer (F_SETPIPE_SZ, Linux); elsewhere keep the default."""
    with contextlib.suppress(ImportError, OSError):
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)


READY_TIMEOUT_S = 120.0  # a cold numba cache on a loaded 2-core machine: tens of seconds
OUTBOX_MAX = 2500  # geometry samples held for a slow child: 10 s at the 250 Hz EGM rate


class OctProcess:
    """The daemon's side: a Device-like object (connect/run/close) with the OCT commands."""

    name = "oct"

    def __init__(
        self,
        cfg: Config,
        state: SharedState,
        make_digitizer: DigitizerFactory,
        *,
        live: bool = True,
        realtime: bool = False,
        rescan: bool = False,
    ) -> None:
        self.cfg = cfg
        # the pipe threads take the GIL (pickles): under SCHED_FIFO (DAEMON_PRIORITY) where
        # permitted, so no other process preempts them while they hold it (daemon.realtime)
        self._realtime = realtime
        self.state = state
        self._live_on_start = live
        # the control status's state changes go to the child (`_on_status`): it re-scans
        self.rescan = rescan
        self._status_last: tuple[str, bool] | None = None
        ctx = mp.get_context("spawn")  # a clean interpreter: no inherited threads or locks
        self._geom_parent, geom_child = ctx.Pipe()
        # child → parent one way, an OS pipe of 1 MiB (Linux): a whole B-scan (0.7 MB) is written
        # in one go and read in one read, not 64 KiB at a time (each read hands the GIL over and
        # takes it back, which the loop's thread then waits for)
        self._out_parent, out_child = ctx.Pipe(duplex=False)
        _widen_pipe(self._out_parent.fileno())
        self._proc = ctx.Process(
            target=_child, args=(cfg, make_digitizer, geom_child, out_child, rescan),
            name="octbot-oct", daemon=True,
        )
        self._child_ends = (geom_child, out_child)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stats: dict[str, float] = {}
        self.last_error: str | None = None
        # the live cross's apex into state.apex (found on the receiving thread)
        c = cfg.control
        self.apex = ApexPublisher(cfg.oct, state, c.working_distance_mm, c.stage_neutral_mm)
        self._pixel_mm = processing_pixel_mm(cfg.oct)
        self._receiver: threading.Thread | None = None
        self._ready = threading.Event()
        # Messages to the child leave through a sender thread: a pipe whose reader is busy blocks
        # its writer, and the writer must never be the event loop's thread (a full 64 KiB pipe once
        # stalled the control loop for hundreds of ms at start-up).
        self._outbox: deque[tuple[Any, ...]] = deque()
        self._outbox_cond = threading.Condition()
        self._sender: threading.Thread | None = None
        self._closing = False
        self.dropped_geometry = 0
        # called by the pipe threads before their pickling (the GIL): the daemon sets it to the
        # control loop's `wait_clear`, so they hold back while a control cycle is in progress
        self.quiet: Callable[[], None] = lambda: None

    # --------------------------------------------------------------------------- lifecycle
    async def connect(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._proc.start()
        for end in self._child_ends:
            end.close()  # the child holds its own copies
        self._receiver = threading.Thread(target=self._receive, name="oct-receiver", daemon=True)
        self._receiver.start()
        self._sender = threading.Thread(target=self._send_forever, name="oct-sender", daemon=True)
        self._sender.start()
        # warm-up before the control loop starts: the child has imported and compiled
        ready = await asyncio.to_thread(self._ready.wait, READY_TIMEOUT_S)
        if not ready:
            raise RuntimeError(f"the OCT process did not start within {READY_TIMEOUT_S:.0f} s")
        if self._live_on_start:
            self._send(("live", True))
        if self.rescan:
            latest = self.state.control.subscribe(self._on_status)
            if latest is not None:
                self._on_status(latest)

    def _on_status(self, stamped: Stamped[ControlStatus]) -> None:
        """Every control status (the loop's thread, under the slot's lock): only a change of
        state is sent (a few per blink), through the sender thread (never blocks)."""
        s = stamped.sample
        key = (s.state, s.withdrawal is not None)
        if key != self._status_last:
            self._status_last = key
            self._send(("status", s.t_s, *key))

    async def close(self) -> None:
        if self.rescan:
            self.state.control.subscribe(None)
        self._send(("stop",))
        with self._outbox_cond:
            self._closing = True
            self._outbox_cond.notify()
        if self._sender is not None:
            await asyncio.to_thread(self._sender.join, 5.0)
        await asyncio.to_thread(self._proc.join, 5.0)
        if self._proc.is_alive():
            self._proc.terminate()
        with contextlib.suppress(OSError):
            self._geom_parent.close()

    async def run(self, state: SharedState) -> None:
        """Watch the child: its death is a device failure (the daemon reports it)."""
        h = state.device(self.name)
        h.link = "up"
        while True:
            await asyncio.sleep(0.5)
            if not self._proc.is_alive():
                raise RuntimeError(f"the OCT process exited (code {self._proc.exitcode})")
            if self.last_error:
                h.last_error = self.last_error
                h.errors = int(self._stats.get("errors", 0))

    # ------------------------------------------------------------------------ geometry feed
    def feed(self, geometry: object) -> None:
        """One `BeamGeometry` sample for the child's digitizer (a small pickle, ~30 µs)."""
        self._send(("geometry", geometry))

    def _send(self, msg: tuple[Any, ...]) -> None:
        """Queue a message for the child; never blocks (see `_outbox`)."""
        with self._outbox_cond:
            if len(self._outbox) >= OUTBOX_MAX and msg[0] == "geometry":
                self.dropped_geometry += 1  # a child stalled for seconds: drop, never block
                return
            self._outbox.append(msg)
            self._outbox_cond.notify()

    def _send_forever(self) -> None:
        if self._realtime:
            enter_realtime(DAEMON_PRIORITY)
        while True:
            with self._outbox_cond:
                while not self._outbox and not self._closing:
                    self._outbox_cond.wait()
                if not self._outbox:
                    return
                batch = list(self._outbox)
                self._outbox.clear()
            self.quiet()
            try:
                for msg in batch:
                    self._geom_parent.send(msg)
            except (BrokenPipeError, OSError):
                return

    # ----------------------------------------------------------------------------- receive
    def _receive(self) -> None:
        if self._realtime:
            enter_realtime(DAEMON_PRIORITY)
        while True:
            try:
                self._out_parent.poll(None)  # a message has begun to arrive (or EOF)
                self.quiet()  # not in the middle of a control cycle: then read it whole
                buf = self._out_parent.recv_bytes()
            except (EOFError, OSError):
                return
            msg = _ForkingPickler.loads(buf)
            loop = self._loop
            if loop is None or loop.is_closed():
                return
            kind = msg[0]
            if kind == "ready":
                self._ready.set()
            elif kind == "bscan":
                img = bscan_image(self.cfg.oct, *msg[1:])
                loop.call_soon_threadsafe(self._publish_bscan, img)
                depth = self.apex.depth(img.kind, img.index, img.image_u8.T, self._pixel_mm)
                if depth is not None:
                    loop.call_soon_threadsafe(self.apex.publish, loop, depth,
                                              self.apex.mid_time_s(img.t_s))
            elif kind == "volume":
                loop.call_soon_threadsafe(self._publish_volume, msg[1])
            elif kind == "stats":
                self._stats, self.last_error = msg[1], msg[2]

    def _publish_bscan(self, img: BScanImage) -> None:
        assert self._loop is not None
        publish_bscan(self.state, self.name, img, self._loop.time())

    def _publish_volume(self, images: VolumeImages) -> None:
        assert self._loop is not None  # stamped on the event loop's thread, like the B-scans
        self.state.volume.put(images, self._loop.time())

    # ---------------------------------------------------------------------------- commands
    def live(self, on: bool) -> None:
        self._send(("live", bool(on)))

    def acquire_volume(self) -> None:
        self._send(("acquire",))

    def stats(self) -> dict[str, float]:
        return dict(self._stats)
