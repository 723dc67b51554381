"""The report's sections, one function each, from the runs' metrics (as their metrics.json hold
them) and files. `DEDICATED` maps an experiment to its section; any experiment of
`runner.NAMES` without one gets `generic` (its metrics and its PNGs), so a new experiment shows
up before it has a section of its own, and giving it one is one function added here.

The paper's figures beside ours are the only numbers typed here, each cited (SPEC §3 restates
them from the paper's §V and Table I)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from octbot.config import Config, ConfigError
from octbot.report import figures
from octbot.report.execute import Outcome
from octbot.report.html import Raw, esc, figure, fmt, img, img_file, json_block, table
from octbot.report.plan import VARIANTS, Run, Variant, run_config

# SPEC §1 / §4's safety invariant: never above 100 mm/s per axis
SPEC_MAX_AXIS_SPEED_MM_S = 100.0
SAFETY_KEYS = ("max_axis_speed_mm_s", "workspace_exits", "min_standoff_mm",
               "configured_min_standoff_mm", "planner_errors", "safety_interventions")

# The paper's published figures (SPEC §3; paper §V and Table I)
PAPER_TABLE_I = {  # µm: (precision, accuracy) per column
    "right eye lateral": (130, 280), "right eye axial": (82, 580),
    "left eye lateral": (130, 310), "left eye axial": (100, 840),
    "pupil lateral": (6.3, 12), "pupil axial": (64, 170),
}
PAPER_STEP = {  # mode: (lag ms, bandwidth Hz, B-scans until realigned, settling ms)
    "eye": ("≈50", 1.1, 90, 576), "pupil": ("≈50", 1.1, 60, 384),
    "pupil+aiming": ("≈50", 9.7, 13, 83.2),
}
PAPER_PURSUIT = {"eye": "never usable", "pupil": "usable at 10 mm/s",
                 "pupil+aiming": "usable at 10, 20 and 30 mm/s"}
PAPER_PHYSIOLOGIC = {"eye": "not usable", "pupil": "not usable", "pupil+aiming": "usable"}
PAPER_ALIGNMENT = {"eye": "under 15 s; fails to centre the pupil",
                   "pupil": "under 15 s, pupil centred",
                   "pupil+aiming": "under 15 s, pupil centred"}
PAPER_CITE = "paper: Draelos et al., ICRA 2019, §V (as SPEC §3 restates it)"


@dataclass
class Context:
    root: Path
    outcomes: dict[Run, Outcome]
    base: Config  # the config given (before --quick and the variants)
    quick: bool
    modes: list[str]
    variants: list[str]
    machine: dict[str, Any]
    known_variants: dict[str, Variant] = field(default_factory=lambda: dict(VARIANTS))

    @property
    def main(self) -> str:
        """The variant the paper's comparisons use: the nominal plant where it ran."""
        return "nominal" if "nominal" in self.variants else self.variants[0]

    def outcome(self, variant: str, experiment: str, mode: str | None) -> Outcome | None:
        return self.outcomes.get(Run(variant, experiment, mode))

    def metrics(self, variant: str, experiment: str, mode: str | None) -> dict[str, Any] | None:
        o = self.outcome(variant, experiment, mode)
        return None if o is None else o.metrics

    def folder(self, variant: str, experiment: str, mode: str | None) -> Path:
        return Run(variant, experiment, mode).out_dir(self.root)

    def each(self, experiment: str) -> Iterator[tuple[str, str, dict[str, Any]]]:
        """(plant, mode, metrics) of each of the experiment's runs that has metrics, in the
        page's order."""
        for v in self.variants:
            for mode in self.modes:
                m = self.metrics(v, experiment, mode)
                if m is not None:
                    yield v, mode, m

    def ran(self, experiment: str) -> list[Outcome]:
        return [o for r, o in self.outcomes.items() if r.experiment == experiment]

    def config(self, variant: str) -> Config | str:
        """The config a variant's runs used, or why there is none (its runs failed with it)."""
        try:
            return run_config(self.base, Run(variant, "step", None), self.quick,
                              self.known_variants)
        except ConfigError as exc:
            return str(exc)


def _error(o: Outcome) -> str:
    return f'<p class="err">{esc(o.run.label)} failed: {esc(o.error)}</p>'


def _errors(ctx: Context, experiment: str) -> str:
    return "".join(_error(o) for o in ctx.ran(experiment) if not o.ok)


def _none(experiment: str) -> str:
    return f'<p class="note">Not run in this report (--experiments without {esc(experiment)}).</p>'


# Experiments in which the head itself comes at the scanner faster than the scanner may move and
# farther than the stand-off margin (the startle: 30 mm at 300 mm/s against a 20 mm margin and
# 100 mm/s, experiments.startle_*, issue 8 §3): their stand-off tests the margin, not the
# controller, and is shown in their own section and column, not counted as the mode's violation
LUNGE_EXPERIMENTS = frozenset({"startle"})


def safety_ok(s: dict[str, Any], *, standoff: bool = True) -> bool:
    """SPEC's invariants on a run's safety block: ≤ 100 mm/s per axis, never out of the workspace,
    and (`standoff`) never closer to a cornea than the configured stand-off."""
    return (
        s["max_axis_speed_mm_s"] <= SPEC_MAX_AXIS_SPEED_MM_S + 1e-6
        and s["workspace_exits"] == 0
        and (not standoff or s["min_standoff_mm"] >= s["configured_min_standoff_mm"] - 1e-9)
    )


def _verdict(s: dict[str, Any], experiment: str) -> tuple[str, str]:
    if experiment in LUNGE_EXPERIMENTS and safety_ok(s, standoff=False):
        if safety_ok(s):
            return "safe", "good"
        return "safe; stand-off: the lunge's (see startle)", ""
    return ("safe", "good") if safety_ok(s) else ("VIOLATION", "bad")


# ------------------------------------------------------------------------------------ Table I
def tracking(ctx: Context) -> str:
    o = ctx.outcome(ctx.main, "tracking", None)
    if o is None:
        return _none("tracking")
    if not o.ok:
        return _error(o)
    m = o.metrics
    assert m is not None
    cols = list(PAPER_TABLE_I)
    src = {"right eye": m["eye"]["right"], "left eye": m["eye"]["left"], "pupil": m["pupil"]}

    def ours(kind: str) -> list[Any]:
        out = []
        for c in cols:
            who, axis = c.rsplit(" ", 1)
            out.append(src[who][f"{axis}_{kind}_um"])
        return out

    rows = [
        ["precision (ours)", *ours("precision")],
        ["precision (paper)", *(PAPER_TABLE_I[c][0] for c in cols)],
        ["accuracy (ours)", *ours("accuracy")],
        ["accuracy (paper)", *(PAPER_TABLE_I[c][1] for c in cols)],
    ]
    body = table(["µm", *cols], rows, row_classes=["", "paper", "", "paper"])
    body += (f'<p class="note">Paper rows: Table I of the paper (SPEC §3). Ours: the rendered '
             f'cameras and the image trackers, sim.seed {esc(m.get("seed"))}.</p>')
    body += img_file(ctx.folder(ctx.main, "tracking", None) / "tracking.png", "Table I plot")
    return body


# --------------------------------------------------------------------------------------- step
STEP_COLS = ("lag_ms", "scan_lag_ms", "rise_ms", "bandwidth_hz", "settling_ms",
             "settling_bscans", "peak_error_um", "final_offset_um")


def step(ctx: Context) -> str:
    if not ctx.ran("step"):
        return _none("step")
    rows, classes = [], []
    for v, mode, m in ctx.each("step"):
        rows.append([v, mode, *(m.get(k) for k in STEP_COLS)])
        classes.append("")
        if v == ctx.main and mode in PAPER_STEP:
            lag, bw, nb, st = PAPER_STEP[mode]
            rows.append(["paper", mode, lag, None, None, bw, st, nb, None, None])
            classes.append("paper")
    body = table(["plant", "mode", *STEP_COLS], rows, left=2, row_classes=classes)
    body += (f'<p class="note">Paper rows: {esc(PAPER_CITE)}; the paper\'s settling counts B-scans '
             "until realigned, ours is SPEC §4's ±2 % band held to the record's end.</p>")
    traces = {mode: ctx.folder(ctx.main, "step", mode) / "step_trace.npz" for mode in ctx.modes
              if ctx.metrics(ctx.main, "step", mode) is not None}
    png = figures.step_overlay(traces, f"Fig. 8: step response, every mode ({ctx.main} plant)")
    if png is not None:
        body += img(png, "every mode's step response")
    return body + _tail(ctx, "step")


def _tail(ctx: Context, experiment: str) -> str:
    """An experiment section's end: its failed runs, then each mode's own plot (the runner's
    `<experiment>.png`) in a grid."""
    figs = []
    for mode in ctx.modes:
        if ctx.metrics(ctx.main, experiment, mode) is not None:
            p = ctx.folder(ctx.main, experiment, mode) / f"{experiment}.png"
            figs.append(figure(img_file(p, f"{experiment} {mode}"), f"{experiment}, {mode}"))
    grid = f'<div class="grid">{"".join(figs)}</div>' if figs else ""
    return _errors(ctx, experiment) + grid


# -------------------------------------------------------------------------------------- sweep
def sweep(ctx: Context) -> str:
    if not ctx.ran("sweep"):
        return _none("sweep")
    rows = []
    for v, mode, m in ctx.each("sweep"):
        s = {p["frequency_hz"]: p["sensitivity"] for p in m["points"]}
        rows.append([v, mode, m["rejection_bandwidth_hz"], m["rejection_bandwidth_found"],
                     min(s.values()), max(s.values()), len(s)])
    body = table(["plant", "mode", "rejection_bandwidth_hz", "found", "min |S|", "max |S|",
                  "points"], rows, left=2)
    sweeps = {mode: m for mode in ctx.modes if (m := ctx.metrics(ctx.main, "sweep", mode))}
    png = figures.bode_overlay(sweeps, f"sensitivity |S(f)|, every mode ({ctx.main} plant)")
    if png is not None:
        body += img(png, "every mode's |S(f)|")
    return body + _tail(ctx, "sweep")


# ------------------------------------------------------------------------------------ volumes
VOLUME_COLS = ("lateral_rms_um", "axial_rms_um", "lateral_offset_um", "axial_offset_um",
               "apex_fraction", "stable", "usable")


def _volume_cells(v: dict[str, Any] | None) -> list[Any]:
    if v is None:
        return [None] * len(VOLUME_COLS)
    return [(v[k], ("good" if v[k] else "bad")) if k in ("stable", "usable") else v[k]
            for k in VOLUME_COLS]


def pursuit(ctx: Context) -> str:
    if not ctx.ran("pursuit"):
        return _none("pursuit")
    rows = []
    for v, mode, m in ctx.each("pursuit"):
        for r in m.get("runs", []):
            paper = PAPER_PURSUIT.get(mode, "") if v == ctx.main else ""
            rows.append([v, mode, r["velocity_mm_s"], len(r["volumes"]),
                         *_volume_cells(r["best_volume"]), paper])
    body = table(["plant", "mode", "velocity_mm_s", "volumes", *VOLUME_COLS, "paper"], rows,
                 left=2)
    body += (f'<p class="note">The best volume of each run (SPEC §4 scores); paper column: '
             f"{esc(PAPER_CITE)}.</p>")
    return body + _tail(ctx, "pursuit")


def physiologic(ctx: Context) -> str:
    if not ctx.ran("physiologic"):
        return _none("physiologic")
    rows = []
    for v, mode, m in ctx.each("physiologic"):
        paper = PAPER_PHYSIOLOGIC.get(mode, "") if v == ctx.main else ""
        rows.append([v, mode, m["aligned_at_s"], len(m["volumes"]),
                     *_volume_cells(m["best_volume"]), paper])
    body = table(["plant", "mode", "aligned_at_s", "volumes", *VOLUME_COLS, "paper"], rows,
                 left=2)
    body += f'<p class="note">The best volume; paper column: {esc(PAPER_CITE)}.</p>'
    return body + _tail(ctx, "physiologic")


def alignment(ctx: Context) -> str:
    if not ctx.ran("alignment"):
        return _none("alignment")
    rows = []
    for v, mode, m in ctx.each("alignment"):
        for p in m.get("positions", []):
            vol = p["volume"]
            paper = PAPER_ALIGNMENT.get(mode, "") if v == ctx.main else ""
            rows.append([v, mode, p["name"], p["offset_mm"], p["time_to_align_s"],
                         p["total_s"], None if vol is None else vol["lateral_offset_um"],
                         None if vol is None else vol["usable"], paper])
    body = table(["plant", "mode", "position", "offset_mm", "time_to_align_s", "total_s",
                  "lateral_offset_um", "usable", "paper"], rows, left=2)
    body += f'<p class="note">Paper column: {esc(PAPER_CITE)}.</p>'
    return body + _tail(ctx, "alignment")


def startle(ctx: Context) -> str:
    if not ctx.ran("startle"):
        return _none("startle")
    cols = ("lunge_mm", "lunge_peak_speed_mm_s", "standoff_before_mm", "min_standoff_mm",
            "configured_min_standoff_mm", "never_closer_than_configured", "final_state")
    rows = []
    for v, mode, m in ctx.each("startle"):
        rows.append([v, mode, *(m.get(k) for k in cols)])
    body = table(["plant", "mode", *cols], rows, left=2)
    return body + _tail(ctx, "startle")


def oct_images(ctx: Context) -> str:
    """Figs. 9–11: the best volume's MIP and middle B-scan, per experiment and mode."""
    body = []
    for exp, fig in (("alignment", "Fig. 9"), ("pursuit", "Fig. 10"), ("physiologic", "Fig. 11")):
        figs = []
        for mode in ctx.modes:
            m = ctx.metrics(ctx.main, exp, mode)
            for name in (m or {}).get("images", []):
                p = ctx.folder(ctx.main, exp, mode) / name
                figs.append(figure(img_file(p, f"{exp} {mode} {name}"),
                                   f"{mode}: {name.removesuffix('.png')}"))
        if figs:
            body.append(f'<h3>{esc(fig)}: {esc(exp)}</h3><div class="grid">{"".join(figs)}</div>')
    if not body:
        return '<p class="note">No OCT volumes in this report (alignment, pursuit and '\
               "physiologic make them, with experiments.oct_volumes).</p>"
    return "".join(body)


# ----------------------------------------------------------------------------------- generic
def generic(ctx: Context, experiment: str) -> str:
    """An experiment without a section of its own: each run's metrics and PNGs."""
    runs = ctx.ran(experiment)
    if not runs:
        return _none(experiment)
    out = []
    for o in runs:
        out.append(f"<h3>{esc(o.run.label)}</h3>")
        if not o.ok:
            out.append(_error(o))
            continue
        out.append(json_block(o.metrics))
        pngs = sorted(o.run.out_dir(ctx.root).glob("*.png"))
        out.append('<div class="grid">' + "".join(
            figure(img_file(p, p.name), p.name) for p in pngs) + "</div>")
    return "".join(out)


# ------------------------------------------------------------------------ patient behaviour
BEHAVIOUR_COLS = ("blinks_held", "blinks_dropped_to_track_eye", "blink_mean_time_lost_s",
                  "withdrawals", "recovery_entries", "volumes_completed", "volumes_usable",
                  "bscans_reacquired")


def behaviour(ctx: Context) -> str:
    """Blinks, a long closure, a head turn and the face leaving (experiments/behaviour.py): what
    each mode did, the time it lost and the volumes it still completed."""
    if not ctx.ran("behaviour"):
        return _none("behaviour")
    rows, events = [], []
    for v, mode, m in ctx.each("behaviour"):
        vols = m.get("volumes", [])
        rows.append([v, mode, m.get("behaviour_judged"), *(m.get(k) for k in BEHAVIOUR_COLS),
                     ", ".join(f"{x['lateral_rms_um']:g}" for x in vols) or "—",
                     ", ".join(f"{x['axial_rms_um']:g}" for x in vols) or "—"])
        if v == ctx.main:
            for e in m.get("events", []):
                events.append([mode, e["event"], e["t_s"], e["duration_s"], e["outcome"],
                               " → ".join(e["states"]), e["time_lost_s"]])
    body = table(["plant", "mode", "judged", *BEHAVIOUR_COLS, "lateral_rms_um per volume",
                  "axial_rms_um per volume"], rows, left=2)
    body += ('<p class="note">judged: the mode applies the patient-behaviour rules ([behaviour]); '
             "the paper's modes keep Fig. 4 (a blink drops to TrackEye). B-scans re-acquired: "
             "spoiled ones re-scanned after the volume's last slot (experiments/reacquire.py). "
             "The paper reports no figure (§VI names blinks and head turns as the obstacle).</p>")
    body += f"<h3>Events ({esc(ctx.main)} plant)</h3>"
    body += table(["mode", "event", "t_s", "duration_s", "outcome", "states", "time_lost_s"],
                  events, left=2)
    return body + _tail(ctx, "behaviour")


# ------------------------------------------------------------------------- axial accuracy
PAPER_PUPIL_AXIAL_ACCURACY_UM = 170.0  # Table I's pupil axial accuracy, SPEC §3
AXIAL_TARGET_UM = 17.0  # issue 14: an order of magnitude over the paper's 170 µm


def axial(ctx: Context) -> str:
    """Mode predictive's axial estimate, Table I's way, with the OCT's apex fused and without."""
    if not ctx.ran("axial"):
        return _none("axial")
    rows = []
    for v in ctx.variants:
        m = ctx.metrics(v, "axial", "predictive")
        if m is None:
            continue
        for key, what in (("fused", "estimate, OCT fused"), ("pupil_only", "estimate, pupil only"),
                          ("pupil_raw", "pupil tracker's depth alone")):
            b = m.get(key) or {}
            rows.append([v, what, b.get("axial_precision_um"), b.get("axial_accuracy_um"),
                         b.get("samples"), b.get("oct_fused", "—"), b.get("oct_not_found", "—")])
    body = table(["plant", "axial measure", "axial_precision_um", "axial_accuracy_um", "samples",
                  "OCT fused", "OCT not found"], rows, left=2)
    body += (f'<p class="note">Steps of the head along the optical axis, held still and sampled, '
             f"scored as Table I scores the trackers (experiments/axial.py). Paper: the pupil "
             f"tracker's axial accuracy {PAPER_PUPIL_AXIAL_ACCURACY_UM:g} µm (Table I, SPEC §3); "
             f"issue 14's target for the fused estimate: ≤ {AXIAL_TARGET_UM:g} µm.</p>")
    return body + _errors(ctx, "axial")


DEDICATED: dict[str, tuple[str, Callable[[Context], str]]] = {
    "tracking": ("Table I: tracking precision and accuracy", tracking),
    "step": ("Fig. 8: the step response, settling and bandwidth", step),
    "sweep": ("The sensitivity sweep: Bode |S(f)| of every mode", sweep),
    "alignment": ("Alignment of a stationary eye", alignment),
    "pursuit": ("Pursuit: volume scores", pursuit),
    "physiologic": ("Physiologic motion: volume scores", physiologic),
    "startle": ("Startle: the stand-off under a lunge", startle),
    "behaviour": ("Patient behaviour: blinks, a long closure, a head turn, the face leaving",
                  behaviour),
    "axial": ("Axial accuracy: the OCT's apex fused into mode predictive", axial),
}


# ------------------------------------------------------------------------------------ safety
def safety(ctx: Context) -> str:
    rows, classes = [], []
    for r, o in ctx.outcomes.items():
        if o.ok and o.metrics is not None and "safety" in o.metrics:
            s = o.metrics["safety"]
            rows.append([r.variant, r.experiment, r.mode or "—", *(s.get(k) for k in SAFETY_KEYS),
                         _verdict(s, r.experiment)])
            classes.append("")
        elif not o.ok:
            rows.append([r.variant, r.experiment, r.mode or "—", *([None] * len(SAFETY_KEYS)),
                         ("failed: " + str(o.error), "bad")])
            classes.append("")
    body = table(["plant", "experiment", "mode", *SAFETY_KEYS, "verdict"], rows, left=3)
    body += ('<p class="note">Safe: ≤ 100 mm/s per axis (SPEC §1), no workspace exit, never '
             "closer than the configured stand-off; planner errors and supervisor interventions "
             "are counted, not violations (the supervisor's clamps are it doing its job). The "
             "startle's lunge (the head at 3× the scanner's speed limit, farther than the "
             "stand-off margin, by design) tests the margin: its stand-off is the startle "
             "section's figure.</p>")
    return body


# -------------------------------------------------------------------------------- robustness
def _worst_safety(blocks: list[tuple[str, dict[str, Any]]]) -> dict[str, Any] | None:
    """The worst over (experiment, safety block)s; the stand-off outside the lunges."""
    if not blocks:
        return None
    standoffs = [b["min_standoff_mm"] for e, b in blocks if e not in LUNGE_EXPERIMENTS]
    bs = [b for _, b in blocks]
    return {
        "max_axis_speed_mm_s": max(b["max_axis_speed_mm_s"] for b in bs),
        "workspace_exits": sum(b["workspace_exits"] for b in bs),
        "min_standoff_mm": min(standoffs) if standoffs else None,
        "configured_min_standoff_mm": max(b["configured_min_standoff_mm"] for b in bs),
        "planner_errors": sum(b["planner_errors"] for b in bs),
        "safety_interventions": sum(b["safety_interventions"] for b in bs),
    }


def robustness_rows(ctx: Context) -> list[dict[str, Any]]:
    """Per plant and mode: the key figures of each experiment, and the worst safety block over
    them all (also written into report.json)."""
    out = []
    for v in ctx.variants:
        for mode in ctx.modes:
            row: dict[str, Any] = {"plant": v, "mode": mode}
            blocks, failed = [], []
            for r, o in ctx.outcomes.items():
                if r.variant == v and r.mode == mode:
                    if o.ok and o.metrics is not None and "safety" in o.metrics:
                        blocks.append((r.experiment, o.metrics["safety"]))
                    elif not o.ok:
                        failed.append(r.experiment)
            if not blocks and not failed:
                continue
            st = ctx.metrics(v, "step", mode) or {}
            row["step_lag_ms"] = st.get("lag_ms")
            row["step_settling_ms"] = st.get("settling_ms")
            row["step_peak_error_um"] = st.get("peak_error_um")
            sw = ctx.metrics(v, "sweep", mode) or {}
            row["rejection_bandwidth_hz"] = sw.get("rejection_bandwidth_hz")
            pu = ctx.metrics(v, "pursuit", mode)
            row["pursuit_usable_mm_s"] = None if pu is None else [
                r["velocity_mm_s"] for r in pu["runs"] if r["best_volume"]
                and r["best_volume"]["usable"]]
            ph = ctx.metrics(v, "physiologic", mode)
            best = None if ph is None else ph["best_volume"]
            row["physiologic_usable"] = None if best is None else best["usable"]
            row["physiologic_lateral_rms_um"] = None if best is None else best["lateral_rms_um"]
            al = ctx.metrics(v, "alignment", mode)
            times = [] if al is None else [p["time_to_align_s"] for p in al["positions"]]
            row["alignment_max_s"] = (None if al is None or None in times or not times
                                      else max(times))
            sl = ctx.metrics(v, "startle", mode) or {}
            row["startle_min_standoff_mm"] = sl.get("min_standoff_mm")
            be = ctx.metrics(v, "behaviour", mode) or {}
            row["behaviour_volumes_usable"] = be.get("volumes_usable")
            ax = ctx.metrics(v, "axial", mode) or {}
            row["axial_accuracy_um"] = (ax.get("fused") or {}).get("axial_accuracy_um")
            w = _worst_safety(blocks)
            row["safety"] = w
            row["safe"] = None if w is None else safety_ok(
                w, standoff=w["min_standoff_mm"] is not None)
            row["failed"] = failed
            out.append(row)
    return out


ROBUST_COLS = ("step_lag_ms", "step_settling_ms", "step_peak_error_um", "rejection_bandwidth_hz",
               "pursuit_usable_mm_s", "physiologic_usable", "physiologic_lateral_rms_um",
               "alignment_max_s", "startle_min_standoff_mm", "behaviour_volumes_usable",
               "axial_accuracy_um")


def robustness(ctx: Context) -> str:
    rows = []
    for r in robustness_rows(ctx):
        s = r["safety"] or {}
        verdict = ("—", "") if r["safe"] is None else (
            ("safe", "good") if r["safe"] else ("VIOLATION", "bad"))
        rows.append([r["plant"], r["mode"], *(r[k] for k in ROBUST_COLS),
                     s.get("max_axis_speed_mm_s"), s.get("workspace_exits"),
                     s.get("min_standoff_mm"), s.get("planner_errors"),
                     s.get("safety_interventions"), verdict,
                     ", ".join(r["failed"]) or "—"])
    titles = "".join(f"<li><b>{esc(n)}</b>: {esc(ctx.known_variants[n].title)}</li>"
                     for n in ctx.variants)
    body = (f"<p>Plants (the simulator's sim.* keys only; the controller is the same):</p>"
            f"<ul>{titles}</ul>")
    body += table(["plant", "mode", *ROBUST_COLS, "max_axis_speed_mm_s", "workspace_exits",
                   "min_standoff_mm", "planner_errors", "safety_interventions", "safety",
                   "failed runs"], rows, left=2)
    body += ('<p class="note">Safety: the worst over the plant and mode\'s runs (fastest axis, '
             "exits and counts summed, closest approach outside the startle's lunge, whose own "
             "figure is startle_min_standoff_mm).</p>")
    return body


# ---------------------------------------------------------------------------- latency chain
def _chain(c: Config) -> list[tuple[str, str, Any]]:
    """(stage, key, value) from a config: the README's "latency chain, stage by stage"."""
    s = c.sim
    pc, ec, g, ra, rb = s.pupil_camera, s.eye_camera, s.galvo, s.ref_arm, s.robot

    def r3(x: float) -> float:
        return round(float(x), 3)

    return [
        ("inline pupil camera: frame period (ms)", "pupil_camera.inline_fps",
         r3(1e3 / pc.inline_fps)),
        ("exposure (ms)", "pupil_camera.inline_exposure_ms", pc.inline_exposure_ms),
        ("readout (ms)", "pupil_camera.inline_readout_ms", pc.inline_readout_ms),
        ("USB3 transfer (ms)", "pupil_camera.inline_transfer_ms", pc.inline_transfer_ms),
        ("pupil tracker (ms)", "pupil_camera.processing_ms", pc.processing_ms),
        ("frame to estimate: ½ exposure + readout + transfer + tracker (ms)", "(sum)",
         r3(pc.inline_exposure_ms / 2 + pc.inline_readout_ms + pc.inline_transfer_ms
            + pc.processing_ms)),
        ("camera clock → host: offset, jitter rms (ms)", "pupil_camera.clock_offset_ms, "
         "clock_jitter_ms", f"{fmt(pc.clock_offset_ms)}, {fmt(pc.clock_jitter_ms)}"),
        ("offset camera (depth): frame period (ms)", "pupil_camera.offset_fps",
         r3(1e3 / pc.offset_fps)),
        ("offset camera: exposure + readout + transfer (ms)", "pupil_camera.offset_*",
         r3(pc.offset_exposure_ms + pc.offset_readout_ms + pc.offset_transfer_ms)),
        ("control cycle (ms)", "control.period_s", r3(c.control.period_s * 1e3)),
        ("NI-9263 on-demand write (ms)", "galvo.ao_latency_ms", g.ao_latency_ms),
        ("galvo update", "galvo.update", g.update),
        ("galvo small step τ (ms), slew (mm/s)", "galvo.tau_ms, galvo.slew_mm_s",
         f"{fmt(g.tau_ms)}, {fmt(g.slew_mm_s)}"),
        ("reference arm: latency (ms), rate (Hz)", "ref_arm.command_latency_ms, update_hz",
         f"{fmt(ra.command_latency_ms)}, {fmt(ra.update_hz)}"),
        ("reference arm: speed (mm/s), acceleration (mm/s²)", "ref_arm.max_speed_mm_s, "
         "max_accel_mm_s2", f"{fmt(ra.max_speed_mm_s)}, {fmt(ra.max_accel_mm_s2)}"),
        ("EGM transport (ms)", "robot.lag_ms − interpolation and servo onset", r3(rb.transport_ms)),
        ("robot interpolation ramp (ms)", "robot.rate_hz", r3(1e3 / rb.rate_hz)),
        ("servo τ (ms)", "robot.servo_tau_ms", rb.servo_tau_ms),
        ("robot onset, all three (ms to 5 % of a step)", "robot.lag_ms", rb.lag_ms),
        ("robot feedback age (ms)", "robot.feedback_latency_ms", rb.feedback_latency_ms),
        ("eye cameras: frame period (ms)", "eye_camera.fps", r3(1e3 / ec.fps)),
        ("eye cameras: ½ exposure + readout + transfer + tracking (ms)", "eye_camera.*",
         r3(ec.exposure_ms / 2 + ec.readout_ms + ec.transfer_ms + ec.processing_ms)),
    ]


def latency(ctx: Context) -> str:
    configs = {v: ctx.config(v) for v in ctx.variants}
    chains = {v: _chain(c) for v, c in configs.items() if not isinstance(c, str)}
    body = "".join(f'<p class="err">{esc(v)}: no config: {esc(c)}</p>'
                   for v, c in configs.items() if isinstance(c, str))
    if chains:
        names = list(chains)
        rows = [[stage, key, *(chains[v][i][2] for v in names)]
                for i, (stage, key, _) in enumerate(chains[names[0]])]
        body += table(["stage", "key (sim.* unless named)", *names], rows, left=2)
    body += ('<p class="note">From the configs the runs used (README: "The latency chain, stage by '
             'stage").</p><h3>Measured (the step experiment)</h3>')
    mrows = []
    for v, mode, m in ctx.each("step"):
        mrows.append([v, mode, m["lag_ms"], m["scan_lag_ms"], m["stage_rise_ms"]])
    body += table(["plant", "mode", "lag_ms (robot)", "scan_lag_ms (scan centre)",
                   "stage_rise_ms"], mrows, left=2) if mrows else _none("step")
    return body


# ---------------------------------------------------------------------------------- machine
def machine(ctx: Context) -> str:
    rows = [[k, Raw(esc(fmt(v)))] for k, v in ctx.machine.items()]
    return table(["", "value"], rows, left=2)
