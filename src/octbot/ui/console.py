"""`Console`: the viser operator console, run as a task beside the daemon's tasks.

Threads, and why:
- the daemon's asyncio loop runs `Console.run`: at ≤ 30 Hz it takes a `Snapshot` (references and a
  few numbers, tens of µs) and hands it to the worker. Nothing else of the console touches that
  loop, which the 4 ms control loop shares.
- the console's worker thread renders: image re-mapping, resampling and JPEG encoding (numpy,
  Pillow and OpenCV release the GIL), the robot's pose, plots and tables. It keeps only the newest
  snapshot: when it falls behind it skips, it never queues.
- viser's own thread serves the browsers (HTTP + websocket); its state is shared, so each image is
  encoded once whatever the number of browsers, and a browser that closes changes nothing here.
Clicks come in on viser's thread and go to `Daemon.command` on the daemon's loop (`CommandGate`).
Who may open the page's websocket and who may command is the door's business (`door.py`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import sys
import threading
import time
from typing import TYPE_CHECKING

import viser

from octbot.ui import door, snapshot
from octbot.ui.commands import CommandGate
from octbot.ui.panels import Panels
from octbot.ui.scene import Scene

if TYPE_CHECKING:
    from octbot.daemon import Daemon

log = logging.getLogger("octbot.ui")

TICK_HZ = 30.0  # snapshots per second (the console's display rate; SPEC: ≥ 20 Hz B-scans)
# While the console runs, Python switches threads every 0.5 ms instead of 5 ms: the worker and
# viser's thread run Python too, and the control loop must get the GIL back promptly when its
# timer fires (the same setting as `octbot bench loop`).
SWITCH_INTERVAL_S = 0.0005


class Console:
    """The console on `host`:`port` (or on `listener`, a socket already bound there), with the
    session's `token` (empty: a random one). `door.BindError` if the address cannot be bound,
    `door.DoorError` if viser cannot be started behind the door."""

    def __init__(
        self,
        daemon: Daemon,
        host: str,
        port: int,
        read_only_remote: bool,
        token: str = "",
        listener: socket.socket | None = None,
    ) -> None:
        self.daemon = daemon
        self.gate = CommandGate(daemon.command, read_only_remote, journal=daemon.journal_command)
        self.door, self.server = door.open_console(host, port, token, listener, verbose=False)
        self.server.initial_camera.position = (0.1, -1.25, 0.75)
        self.server.initial_camera.look_at = (0.2, 0.0, 0.3)
        self.panels = Panels(
            self.server, daemon.cfg, self.gate, daemon.rig.world is not None, self.door.caller
        )
        self.server.on_client_connect(self._greet)
        self.scene = Scene(self.server, daemon.cfg)
        self._latest: snapshot.Snapshot | None = None
        self._wake = threading.Condition()
        self._closed = False
        self._worker = threading.Thread(
            target=self._render_forever, name="octbot-console", daemon=True
        )
        self._worker.start()
        self.frames = 0  # snapshots rendered (for tests and the bench)
        self.skipped = 0  # snapshots superseded before the worker got to them
        self.snapshot_s: list[float] = []  # time each snapshot took on the daemon's loop
        self.render_errors = 0

    @property
    def port(self) -> int:
        return self.door.port

    @property
    def url(self) -> str:
        """The console URL with the session's token: the one to open to control."""
        return self.door.url

    @property
    def watch_url(self) -> str:
        """The console URL without the token: a browser that opens it watches."""
        return self.door.watch_url

    def _greet(self, client: viser.ClientHandle) -> None:
        """Tell a browser that may only watch (and STOP / Withdraw) so, before it clicks."""
        why = self.gate.standing(self.door.caller(client.client_id))
        if why is not None:
            client.add_notification("Watching only", why, color="yellow")

    async def run(self) -> None:
        """Snapshot at TICK_HZ until cancelled (or `close`d)."""
        loop = asyncio.get_running_loop()
        self.gate.attach(loop)
        clock = self.daemon.clock
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(min(old_switch, SWITCH_INTERVAL_S))
        period = 1.0 / TICK_HZ
        seq, faults = 0, 0
        t0 = clock.now()
        k = 1
        try:
            while not self._closed:
                w0 = time.perf_counter()
                snap = snapshot.take(self.daemon, seq, faults)
                seq, faults = snap.control_seq, snap.faults_seen
                with self._wake:
                    if self._latest is not None:
                        self.skipped += 1
                    self._latest = snap
                    self._wake.notify()
                self.snapshot_s.append(time.perf_counter() - w0)
                del self.snapshot_s[:-1000]
                # an ordinary (1 ms-grid) wake-up: the console must not take the precise timer
                next_t = t0 + k * period
                now = clock.now()
                if next_t < now:  # fell behind (a stalled machine): skip, do not catch up
                    k += int((now - next_t) / period) + 1
                    next_t = t0 + k * period
                k += 1
                await clock.sleep_until(next_t)
        finally:
            self.gate.attach(None)
            sys.setswitchinterval(old_switch)

    def _render_forever(self) -> None:
        while True:
            with self._wake:
                while self._latest is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                snap, self._latest = self._latest, None
            try:
                # one tick's messages go out together: one wake-up of viser's thread, not dozens
                with self.server.atomic():
                    self.panels.update(snap)
                    self.scene.update(snap)
            except Exception:  # a drawing bug must not end the console; say so once a second
                self.render_errors += 1
                if self.render_errors == 1 or self.render_errors % int(TICK_HZ) == 0:
                    log.exception("console: rendering a snapshot failed")
            self.frames += 1

    def close(self) -> None:
        """Stop rendering and serving (idempotent). The daemon is not affected."""
        if self._closed:
            return
        self._closed = True
        self.gate.attach(None)
        with self._wake:
            self._wake.notify_all()
        self._worker.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.server.stop()
