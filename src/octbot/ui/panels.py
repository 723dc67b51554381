"""The console's GUI: the status banner, the controls, the imaging panel, the plots and the health
view. Built once (shared by every browser: one encode serves all), updated from the worker thread.

Every control calls `CommandGate.submit`, i.e. `Daemon.command` on the daemon's loop, with who
clicked (`Caller`, from the door); what it refuses comes back as a red notification to the
operator who clicked."""

from __future__ import annotations

import html
import math
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import viser
from viser import uplot

from octbot.config import MODES, Config
from octbot.ui import imaging
from octbot.ui.commands import Caller, CommandGate
from octbot.ui.history import PlotHistory
from octbot.ui.snapshot import DeviceRow, Snapshot

STATE_CSS = {"Recovery": "#6b6b6b", "TrackEye": "#e07b00", "TrackPupil": "#1e9e3c"}
MODE_CSS = {"eye": "#2f6fd6", "pupil": "#0f8f8f", "pupil+aiming": "#7a3fc4"}
ESTOP_CSS = "#c62828"
MOTIONS = ("stationary", "step", "physiologic", "pursuit")
BSCAN_KINDS = ("raster", "cross-y", "cross-z")


def _badge(text: str, colour: str, test_id: str, big: bool = False) -> str:
    size = "1.25em" if big else "0.9em"
    return (
        f'<span data-testid="{test_id}" style="display:inline-block;background:{colour};'
        f"color:white;font-weight:700;font-size:{size};padding:3px 10px;border-radius:5px;"
        f'margin:0 4px 4px 0">{html.escape(text)}</span>'
    )


def cross_slot(kind: str, index: int) -> str | None:
    """Which of the aiming cross's two B-scans this is: "cross-y" / "cross-z" as SharedState
    documents them, or the OCT engine's "cross" pattern by its B-scan index (y first, then z)."""
    if kind in ("cross-y", "cross-z"):
        return kind
    if kind == "cross":
        return "cross-y" if index % 2 == 0 else "cross-z"
    return None


REPLAY_CSS = "#5e35b1"


def status_html(snap: Snapshot, replay: bool = False) -> str:
    """The banner: state machine state and mode, coloured, plus armed / aligned / e-stop; in a
    replay, a REPLAY badge first (what shows is a recording, nothing can be commanded)."""
    c = snap.control
    state = c.state if c is not None else "waiting for robot"
    parts = [_badge("REPLAY", REPLAY_CSS, "octbot-replay", big=True)] if replay else []
    parts += [
        _badge(state, STATE_CSS.get(state, "#444"), "octbot-state", big=True),
        _badge(f"mode {snap.mode}", MODE_CSS.get(snap.mode, "#444"), "octbot-mode"),
    ]
    if snap.estop:
        parts.append(_badge("EMERGENCY STOP (latched)", ESTOP_CSS, "octbot-estop", big=True))
    else:
        parts.append(
            _badge(
                "armed" if snap.armed else "disarmed",
                "#1565c0" if snap.armed else "#888",
                "octbot-armed",
            )
        )
    if c is not None and c.aligned:
        parts.append(_badge("aligned", "#1e9e3c", "octbot-aligned"))
    if c is not None and c.fault:
        parts.append(_badge(f"fault: {c.fault}", ESTOP_CSS, "octbot-fault"))
    return f'<div style="padding:4px 0">{"".join(parts)}</div>'


def _fmt(v: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v * scale:.{digits}f}"


class RateMeter:
    """Per-device sample rate from successive counts (Hz over the last update interval)."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[float, int]] = {}
        self.rate_hz: dict[str, float] = {}

    def update(self, t_s: float, rows: list[DeviceRow]) -> None:
        for r in rows:
            prev = self._last.get(r.name)
            if prev is not None and t_s - prev[0] > 0.2:
                self.rate_hz[r.name] = (r.samples - prev[1]) / (t_s - prev[0])
                self._last[r.name] = (t_s, r.samples)
            elif prev is None:
                self._last[r.name] = (t_s, r.samples)


def _drops(d: DeviceRow) -> str:
    """Errors, and a camera's frames dropped (never delivered) and skipped as late."""
    if not (d.dropped or d.late):
        return str(d.errors)
    return f"{d.errors} · {d.dropped} frames dropped, {d.late} late"


def health_html(snap: Snapshot, rates: dict[str, float]) -> str:
    rows = []
    for d in snap.devices:
        age = None if d.last_t_s is None else snap.t_s - d.last_t_s
        link_css = "#1e9e3c" if d.link == "up" else ESTOP_CSS
        err = html.escape(d.last_error or "")
        rows.append(
            f"<tr><td>{html.escape(d.name)}</td>"
            f'<td style="color:{link_css};font-weight:700">{html.escape(d.link)}</td>'
            f"<td>{_fmt(rates.get(d.name))}</td><td>{_fmt(d.latency_s, 1e3)}</td>"
            f'<td>{_fmt(age, 1e3, 0)}</td><td title="{err}">{_drops(d)}</td></tr>'
        )
    table = (
        '<table data-testid="octbot-health" style="width:100%;font-size:0.85em;'
        'border-collapse:collapse"><tr style="text-align:left"><th>device</th><th>link</th>'
        "<th>Hz</th><th>latency ms</th><th>age ms</th><th>drops</th></tr>"
        + "".join(rows)
        + "</table>"
    )
    loop = (
        f'<p style="font-size:0.85em;margin:6px 0">control loop: {snap.cycles} cycles, '
        f'<b style="color:{ESTOP_CSS if snap.missed else "inherit"}">{snap.missed} overruns</b>'
        f", {snap.control.interventions if snap.control else 0} safety interventions"
        f", {snap.control.planner_errors if snap.control else 0} planner fallbacks</p>"
    )
    if snap.control is not None and snap.control.hold:
        loop += (
            f'<p style="font-size:0.85em;margin:0;color:{ESTOP_CSS}">approach held: '
            f"{html.escape(snap.control.hold)}</p>"
        )
    if snap.control is not None and snap.control.withdrawal:
        loop += (
            f'<p style="font-size:0.85em;margin:0;color:{ESTOP_CSS}">withdrawn: '
            f"{html.escape(snap.control.withdrawal)}</p>"
        )
    if snap.interventions:
        items = "".join(
            f"<li>t={t:.2f} s: {html.escape(w)}</li>" for t, w in reversed(snap.interventions)
        )
        loop += f'<ul style="font-size:0.8em;margin:0;padding-left:16px">{items}</ul>'
    return table + loop


def faults_html(faults: list[str]) -> str:
    if not faults:
        return '<p style="font-size:0.85em;color:#1e9e3c">no faults</p>'
    items = "".join(f"<li>{html.escape(f)}</li>" for f in reversed(faults[-10:]))
    return (
        f'<ul data-testid="octbot-faults" style="font-size:0.85em;color:{ESTOP_CSS}">{items}</ul>'
    )


Callback = Callable[[Any], Awaitable[None]]
NOBODY = Caller(address=None, token=False)  # a change not made by a client: no control


class Panels:
    """Every GUI element, and the callbacks that turn clicks into commands."""

    def __init__(
        self,
        server: viser.ViserServer,
        cfg: Config,
        gate: CommandGate,
        simulated: bool,
        who: Callable[[int], Caller],
        timeline: Callable[[], None] | None = None,
    ) -> None:
        """`timeline`: builds a replay's timeline controls (under the banner); given, this is
        a replay console: every command is disabled and the banner says REPLAY."""
        self.server = server
        self.replaying = timeline is not None
        self.cfg = cfg
        self.gate = gate
        self.who = who  # a viser client id -> who that client is (the door knows)
        gui = server.gui
        gui.configure_theme(
            control_width="medium", show_share_button=False, brand_color=(30, 90, 160)
        )
        gui.set_panel_label("octbot console")
        main = gui.main_panel
        main.dock_right()
        main.set_width(400)

        # ---------------------------------------------------------------- status and controls
        self.status = gui.add_html(status_html_placeholder())
        if timeline is not None:
            timeline()
        self.buttons: dict[str, viser.GuiButtonHandle] = {}
        self.buttons["arm"] = gui.add_button("Align (arm)", color="green", icon=viser.Icon.TARGET)
        self.buttons["withdraw"] = gui.add_button(
            "Withdraw", color="yellow", icon=viser.Icon.ARROW_BACK_UP
        )
        self.buttons["stop"] = gui.add_button(
            "STOP (emergency)", color="red", icon=viser.Icon.HAND_STOP
        )
        self.buttons["reset"] = gui.add_button("Reset emergency stop", color="gray")
        # the daemon's `clear-fault`: acknowledges a latched device fault (the daemon decides
        # whether it may; a refusal shows as any other)
        self.buttons["clear-fault"] = gui.add_button(
            "Clear fault", color="orange", icon=viser.Icon.ALERT_TRIANGLE
        )
        for name, button in self.buttons.items():
            button.on_click(self._send(name))
        self.mode = gui.add_dropdown("Mode", MODES, initial_value=cfg.control.mode)
        self.mode.on_update(self._on_mode)
        self.acquire = gui.add_button("Acquire volume", icon=viser.Icon.CUBE)
        self.acquire.on_click(self._send("acquire"))
        live = bool(getattr(cfg.daemon, "oct", False) and getattr(cfg.daemon, "oct_live", False))
        self.live = gui.add_checkbox("Live B-scans (aiming cross)", initial_value=live)
        self.live.on_update(self._toggle(self.live, "live"))
        # the session into one MCAP file in `record.dir` (`record on|off`); the recorder's
        # counters and its error are its row in the health table ("recorder")
        self.record = gui.add_checkbox(f"Record session (into {cfg.record.dir})",
                                       initial_value=False)
        self.record.on_update(self._toggle(self.record, "record"))
        if self.replaying:  # shown as they were, never clickable: a recording takes no commands
            for handle in (*self.buttons.values(), self.mode, self.acquire, self.live,
                           self.record):
                handle.disabled = True
        self.motion = self.speed = None
        if simulated and not self.replaying:
            with gui.add_folder("Simulation (mannequin)"):
                self.motion = gui.add_dropdown("Motion", MOTIONS, initial_value="stationary")
                self.speed = gui.add_number(
                    "Pursuit speed (mm/s)",
                    cfg.sim.motion.pursuit_velocity_mm_s,
                    min=1.0,
                    max=100.0,
                    step=1.0,
                )
                apply = gui.add_button("Apply motion")
                apply.on_click(self._on_motion)
                leave = gui.add_button("Patient leaves", color="gray")
                leave.on_click(self._send("leave"))
                back = gui.add_button("Patient returns", color="gray")
                back.on_click(self._send("return"))

        # ---------------------------------------------------------------- plots and health
        monitor = gui.add_panel()
        # a fixed x range (seconds before now): uPlot does not re-range an axis that started empty
        window = PlotHistory.WINDOW_S
        x_scale: dict[str, uplot.Scale] = {
            "x": {"time": False, "auto": False, "range": (-window, 0.0)}
        }
        with monitor.add_tab("Tracking", viser.Icon.CHART_LINE):
            empty = np.zeros(0)
            self.error_plot = gui.add_uplot(
                (empty, empty, empty),
                (
                    uplot.Series(label="t (s)"),
                    uplot.Series(label="lateral mm", stroke="#d62728", width=1.5),
                    uplot.Series(label="axial mm", stroke="#1f77b4", width=1.5),
                ),
                title="tracking error (controller's estimate)",
                scales=x_scale,
                aspect=2.0,
            )
            self.position_plot = gui.add_uplot(
                (empty, empty, empty, empty),
                (
                    uplot.Series(label="t (s)"),
                    uplot.Series(label="x mm", stroke="#d62728", width=1.5),
                    uplot.Series(label="y mm", stroke="#2ca02c", width=1.5),
                    uplot.Series(label="z mm", stroke="#1f77b4", width=1.5),
                ),
                title="scanner position − recovery pose",
                scales=x_scale,
                aspect=2.0,
            )
        with monitor.add_tab("Health", viser.Icon.HEART_RATE_MONITOR):
            self.health = gui.add_html("<p>waiting for the first snapshot</p>")
            self.faults = gui.add_html(faults_html([]))
        monitor.dock_below(main)

        # ---------------------------------------------------------------- imaging
        imaging_panel = gui.add_panel()
        bw, bd = 12.0, cfg.sim.scanner.depth_window_mm  # raster field until a B-scan says
        with imaging_panel.add_tab("Live", viser.Icon.PHOTO):
            self.bscan = gui.add_image(
                imaging.placeholder("no B-scan yet", bw, bd),
                label="latest B-scan",
                format="jpeg",
                jpeg_quality=85,
            )
            self.contrast = gui.add_multi_slider(
                "Contrast (dB)",
                min=-60.0,
                max=100.0,
                step=1.0,
                initial_value=(-25.0, 45.0),
                min_range=5.0,
                marks=((-50.0, "-50"), (0.0, "0"), (50.0, "50"), (100.0, "100")),
            )
            with gui.add_folder("Cross-aiming B-scans", expand_by_default=True):
                self.cross = {
                    k: gui.add_image(
                        imaging.placeholder(f"no {k} scan yet", bw, bd),
                        label=k,
                        format="jpeg",
                        jpeg_quality=85,
                    )
                    for k in ("cross-y", "cross-z")
                }
        with imaging_panel.add_tab("Volume", viser.Icon.CUBE):
            self.mip = gui.add_image(
                imaging.placeholder("no volume yet", 12.0, 12.0),
                label="en-face MIP",
                format="jpeg",
                jpeg_quality=85,
            )
            self.middle = gui.add_image(
                imaging.placeholder("no volume yet", bw, bd),
                label="middle B-scan",
                format="jpeg",
                jpeg_quality=85,
            )
            self.volume_metrics = gui.add_markdown("")
        with imaging_panel.add_tab("Replay", viser.Icon.PLAYER_PLAY):
            gui.add_markdown(
                "Replaying a recording: its timeline is under the banner."
                if self.replaying
                else "A recorded session (`serve --record`) plays here with `octbot replay FILE`."
            )
        imaging_panel.dock_left()
        imaging_panel.set_width(520)

        self._status_text = ""
        self._health_text = ""
        self.reset()

    def reset(self) -> None:
        """Forget the past (plots, rates, faults, when each part was last drawn): a replay that
        seeks starts from the new time, which may be earlier than the last one drawn."""
        self.history = PlotHistory(1.0 / self.cfg.control.period_s)
        self.rates = RateMeter()
        self._faults: list[str] = []
        if self.replaying:
            self.faults.content = faults_html([])
        self._shown: dict[str, tuple[int, tuple[float, float]]] = {}
        self._last_plot_s = -math.inf
        self._last_health_s = -math.inf
        self._cross_drawn_s: dict[str, float] = {}

    # ------------------------------------------------------------------------- callbacks
    def _caller(self, event: Any) -> Caller:
        return NOBODY if event.client is None else self.who(event.client_id)

    async def _run(self, event: Any, name: str, value: str | None = None) -> str | None:
        err = await self.gate.submit(name, value, self._caller(event))
        if err is not None and event.client is not None:
            event.client.add_notification(
                f"'{name}' refused", err, color="red", auto_close_seconds=8.0
            )
        return err

    def _send(self, name: str) -> Callback:
        async def on_click(event: Any) -> None:
            await self._run(event, name)

        return on_click

    async def _on_mode(self, event: Any) -> None:
        if event.client is None:  # the console itself synchronising the dropdown
            return
        await self._run(event, "mode", str(self.mode.value))

    def _toggle(self, box: viser.GuiCheckboxHandle, name: str) -> Callback:
        """A checkbox that sends `name on|off`; if refused, it falls back to show the truth."""

        async def on_update(event: Any) -> None:
            if event.client is None:  # the console's own fall-back below
                return
            want = bool(box.value)
            if await self._run(event, name, "on" if want else "off") is not None:
                box.value = not want

        return on_update

    async def _on_motion(self, event: Any) -> None:
        assert self.motion is not None and self.speed is not None
        kind = str(self.motion.value)
        value = f"pursuit:{float(self.speed.value):g}" if kind == "pursuit" else kind
        await self._run(event, "motion", value)

    # ------------------------------------------------------------------------- updates
    def update(self, snap: Snapshot) -> None:
        """One worker-thread tick: cheap things every tick, plots at 10 Hz, health at 2 Hz."""
        text = status_html(snap, self.replaying)
        if text != self._status_text:
            self.status.content = text
            self._status_text = text
        if self.mode.value != snap.mode:
            self.mode.value = snap.mode
        self.history.add_control(snap.control_new)
        if snap.robot is not None:
            self.history.add_position(snap.t_s, snap.robot.position_mm)
        if snap.t_s - self._last_plot_s >= 0.1:
            self._last_plot_s = snap.t_s
            self._update_plots(snap.t_s)
        self.rates.update(snap.t_s, snap.devices)
        recording = any(d.name == "recorder" and d.link == "up" for d in snap.devices)
        if self.record.value != recording:  # started by --record, or ended by its own failure
            self.record.value = recording
        if snap.faults_new:
            self._faults.extend(snap.faults_new)
            self.faults.content = faults_html(self._faults)
            # a replay shows its faults in the list; a pop-up would say it is withdrawing now
            for client in [] if self.replaying else self.server.get_clients().values():
                for f in snap.faults_new:
                    client.add_notification("Fault — withdrawing", f, color="red")
        if snap.t_s - self._last_health_s >= 0.5:
            self._last_health_s = snap.t_s
            text = health_html(snap, self.rates.rate_hz)
            if text != self._health_text:
                self.health.content = text
                self._health_text = text
        self._update_images(snap)

    def _update_plots(self, now_s: float) -> None:
        win = self.history.WINDOW_S
        t, e = self.history.error.window(now_s, win, 500)
        self.error_plot.data = (t, e[:, 0], e[:, 1])
        t, p = self.history.position.window(now_s, win, 300)
        rec = np.asarray(self.cfg.control.recovery_mm)
        d = p - rec
        self.position_plot.data = (t, d[:, 0], d[:, 1], d[:, 2])

    def _fresh(self, key: str, seq: int) -> bool:
        """True when `key`'s image must be redrawn: a new sample or a new contrast."""
        db = tuple(self.contrast.value)
        if self._shown.get(key) == (seq, db):
            return False
        self._shown[key] = (seq, db)  # type: ignore[assignment]
        return True

    def _update_images(self, snap: Snapshot) -> None:
        db = tuple(float(v) for v in self.contrast.value)
        display_db = (db[0], db[-1])
        if snap.bscan is not None:
            b, seq = snap.bscan.sample, snap.bscan.seq
            # every kind shows as the latest B-scan; the aiming cross also fills its own pair
            # (at ≤ 10 Hz each: the live one already shows every tick)
            if self._fresh("latest", seq):
                self.bscan.image = imaging.render_gray(
                    b.image_u8, b.width_mm, b.depth_mm, b.db_range, display_db, f"{b.kind} B-scan"
                )
            slot = cross_slot(b.kind, b.index)
            if (
                slot is not None
                and snap.t_s - self._cross_drawn_s.get(slot, -math.inf) >= 0.1
                and self._fresh(slot, seq)
            ):
                self._cross_drawn_s[slot] = snap.t_s
                self.cross[slot].image = imaging.render_gray(
                    b.image_u8, b.width_mm, b.depth_mm, b.db_range, display_db, slot
                )
        if snap.volume is not None and self._fresh("volume", snap.volume.seq):
            v = snap.volume.sample
            # the MIP and the middle B-scan come display-mapped, with no dB range: shown as they are
            native = (0.0, 255.0)
            self.mip.image = imaging.render_gray(
                v.mip_u8, v.width_mm, v.height_mm, native, native, "en-face MIP"
            )
            self.middle.image = imaging.render_gray(
                v.middle_bscan_u8, v.width_mm, v.depth_mm, native, native, "middle B-scan"
            )
            rows = "".join(f"| {html.escape(k)} | {val:.4g} |\n" for k, val in v.metrics.items())
            self.volume_metrics.content = ("| metric | value |\n|---|---|\n" + rows) if rows else ""


def status_html_placeholder() -> str:
    return _badge("connecting…", "#444", "octbot-state", big=True)
