"""`ReplayConsole`: the operator console on a recorded session (`octbot replay FILE`).

The same `Panels` and `Scene` as the live console render the `Snapshot`s a `ReplaySource`
rebuilds from the file, so what a replay shows is what the operator saw (no second set of
panels). Under the banner a timeline: a slider for t, Play / Pause, the speed (0.25×–4×) and a
readout of t and the session's span. Every command is disabled and the banner says REPLAY.

Threads: viser's thread takes the timeline's clicks (they only move the `Player`, under a lock);
one worker thread ticks the player at the console's rate and renders. A seek (the slider, or a
jump back) forgets the panels' past and refills the plots' window from the recording, so the
plots at t are the same whichever way t was reached.
"""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import viser

from octbot.config import Config
from octbot.record.reader import Recording
from octbot.ui import door
from octbot.ui.commands import Caller
from octbot.ui.history import PlotHistory
from octbot.ui.panels import Panels
from octbot.ui.replay import SPEEDS, Player, ReplaySource
from octbot.ui.scene import Scene

TICK_HZ = 30.0  # as the live console
JUMP_S = 1.0  # a step forward longer than this is a seek: the plots are refilled, not appended
REPLAY_REFUSAL = "replay: a recording takes no commands"


class ReplayGate:
    """The command gate of a replay: refuses everything (the panels' buttons are disabled too;
    this is the second lock, for a click that arrives anyway)."""

    def standing(self, caller: Caller) -> str | None:
        return REPLAY_REFUSAL

    async def submit(self, name: str, value: str | None, caller: Caller) -> str | None:
        return REPLAY_REFUSAL


def speed_label(speed: float) -> str:
    return f"{speed:g}×"


class ReplayConsole:
    """The console on `host`:`port` (or `listener`) replaying `rec` with `cfg` (the recorded
    config) from `start_s` (seconds into the session) at `speed`; `autoplay`: play at once."""

    def __init__(
        self,
        rec: Recording,
        cfg: Config,
        host: str,
        port: int,
        speed: float = 1.0,
        start_s: float = 0.0,
        autoplay: bool = True,
        token: str = "",
        listener: socket.socket | None = None,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        self.source = ReplaySource(rec)
        self.cfg = cfg
        self._wall = wall
        self.player = Player(self.source.t0_s, self.source.t1_s, speed,
                             self.source.t0_s + start_s)
        self._lock = threading.Condition()
        self._seek = True  # the first render fills the plots' window
        self._closed = False
        self.door, self.server = door.open_console(host, port, token, listener, verbose=False)
        self.server.initial_camera.position = (0.1, -1.25, 0.75)
        self.server.initial_camera.look_at = (0.2, 0.0, 0.3)
        self.panels = Panels(self.server, cfg, ReplayGate(), False, self.door.caller,  # type: ignore[arg-type]
                             timeline=self._build_timeline)
        self.scene = Scene(self.server, cfg)
        self.frames = 0  # renders done (tests wait on it)
        self.rendered_t_s: float | None = None
        self._last_t: float | None = None
        if autoplay:
            self.player.play(wall())
        self._sync_play_label()
        self._worker = threading.Thread(target=self._run, name="octbot-replay", daemon=True)
        self._worker.start()

    @property
    def url(self) -> str:
        return self.door.url

    @property
    def port(self) -> int:
        return self.door.port

    # ------------------------------------------------------------------------- the timeline
    def _build_timeline(self) -> None:
        gui = self.server.gui
        span = max(self.source.span_s, 0.01)
        self.slider = gui.add_slider("Replay t (s)", min=0.0, max=span, step=0.01,
                                     initial_value=self.player.t_s - self.source.t0_s)
        self.slider.on_update(self._on_slider)
        self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
        self.play_button.on_click(self._on_play)
        speeds = tuple(speed_label(s) for s in SPEEDS)
        initial = speed_label(self.player.speed)
        if initial not in speeds:  # a --speed between the menu's steps is offered as it is
            speeds = (*speeds, initial)
        self.speed_menu = gui.add_dropdown("Replay speed", speeds, initial_value=initial)
        self.speed_menu.on_update(self._on_speed)
        self.readout = gui.add_html(self._readout_html(self.player.t_s))

    def _readout_html(self, t_s: float) -> str:
        rel = t_s - self.source.t0_s
        note = " · file cut short (no summary)" if self.source.recording.truncated else ""
        state = "playing" if self.player.playing else "paused"
        return (
            f'<p data-testid="octbot-replay-time" style="font-size:0.85em;margin:0">'
            f"t = {rel:.2f} s of {self.source.span_s:.2f} s · {speed_label(self.player.speed)}"
            f" · {state}{note}</p>"
        )

    def _on_slider(self, event: Any) -> None:
        if event.client is None:  # the console moving the slider as it plays
            return
        self.seek(float(self.slider.value))

    def seek(self, rel_s: float) -> None:
        """Go to `rel_s` seconds into the session (what the slider does); the worker draws it."""
        with self._lock:
            self.player.seek(self.source.t0_s + rel_s, self._wall())
            self._seek = True
            self._lock.notify()

    def _on_play(self, event: Any) -> None:
        self.toggle_play()

    def toggle_play(self) -> None:
        """Play / Pause (the button)."""
        with self._lock:
            if self.player.playing:
                self.player.pause()
            else:
                self.player.play(self._wall())
                self._seek = True  # a restart from the end jumps back
            self._sync_play_label()
            self._lock.notify()

    def _on_speed(self, event: Any) -> None:
        if event.client is None:
            return
        self.set_speed(float(str(self.speed_menu.value).rstrip("×")))

    def set_speed(self, speed: float) -> None:
        """The speed menu: from now on, `speed` × real time."""
        with self._lock:
            self.player.set_speed(speed, self._wall())
            self._lock.notify()

    def _sync_play_label(self) -> None:
        if self.player.playing:
            self.play_button.label, self.play_button.icon = "Pause", viser.Icon.PLAYER_PAUSE
        else:
            self.play_button.label, self.play_button.icon = "Play", viser.Icon.PLAYER_PLAY

    # ------------------------------------------------------------------------- rendering
    def _run(self) -> None:
        period = 1.0 / TICK_HZ
        while True:
            with self._lock:
                if self._closed:
                    return
                was_playing = self.player.playing
                t = self.player.tick(self._wall())
                if was_playing and not self.player.playing:  # reached the end
                    self._sync_play_label()
                seek, self._seek = self._seek, False
                if t == self._last_t and not seek:
                    self._lock.wait(period)
                    continue
            self.render(t, seek)
            with self._lock:
                if not self._closed and self.player.playing:
                    self._lock.wait(period)

    def render(self, t_s: float, seek: bool) -> None:
        """Draw the panels at `t_s` (the worker's thread; a test may call it directly)."""
        src = self.source
        last = self._last_t
        if seek or last is None or t_s < last or t_s - last > JUMP_S:
            self.panels.reset()
            # the plots' window as the live console had it at t: every status, the position at
            # the console's rate
            start = t_s - PlotHistory.WINDOW_S - 2.0
            self.panels.history.add_control(src.statuses(start, t_s))
            for ts, p in src.positions(start, t_s, TICK_HZ):
                self.panels.history.add_position(ts, p)
            snap = src.snapshot(t_s)
            snap = dataclasses.replace(snap, faults_new=src.faults(t_s))
        else:
            snap = src.snapshot(t_s, last)
        self._last_t = t_s
        with self.server.atomic():
            self.panels.update(snap)
            self.scene.update(snap)
            self.readout.content = self._readout_html(t_s)
            value = round(t_s - src.t0_s, 2)
            if abs(float(self.slider.value) - value) >= 0.005:
                self.slider.value = value
        self.rendered_t_s = t_s
        self.frames += 1

    def close(self) -> None:
        """Stop rendering and serving (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._lock.notify_all()
        self._worker.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.server.stop()
