"""The report's page (report.html) and its data (report.json), from the runs' outcomes."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from octbot.report import sections
from octbot.report.html import esc, page, section, table
from octbot.report.sections import Context


def experiment_sections(names: Sequence[str]) -> list[tuple[str, str, Any]]:
    """(anchor, title, function) for each experiment of `names`: the dedicated sections first, in
    the paper's order (sections.DEDICATED's), then the generic ones in the runner's order."""
    out = []
    ordered = [n for n in sections.DEDICATED if n in names]
    ordered += [n for n in names if n not in sections.DEDICATED]
    for name in ordered:
        if name in sections.DEDICATED:
            title, fn = sections.DEDICATED[name]
            out.append((name, title, fn))
        else:
            out.append((name, f"{name} (metrics and plots)",
                        lambda ctx, n=name: sections.generic(ctx, n)))
    return out


def _overview(ctx: Context) -> str:
    n = len(ctx.outcomes)
    failed = [o for o in ctx.outcomes.values() if not o.ok]
    body = ""
    if ctx.quick:
        body += ('<p class="quick"><b>Quick run</b> (--quick): the experiments are shortened '
                 "(experiments.* keys: fewer pursuit velocities, sweep frequencies, physiologic "
                 "volumes and alignment positions; shorter observations): its figures are not the "
                 "paper's protocols.</p>")
    body += (f"<p>{n} runs: {n - len(failed)} done, {len(failed)} failed. Modes: "
             f"{esc(', '.join(ctx.modes))}; plants: {esc(', '.join(ctx.variants))}. Each run is "
             "in virtual time from the seed below; its metrics.json, plots and log are under "
             "runs/&lt;plant&gt;/&lt;experiment&gt;-&lt;mode&gt;/ beside this page.</p>")
    if failed:
        body += "<h3>Failed runs</h3>" + table(
            ["run", "error"], [[o.run.label, (o.error, "err")] for o in failed], left=2)
    return body


def render(ctx: Context, experiments: Sequence[str]) -> str:
    parts: list[tuple[str, str, Any]] = [("overview", "Overview", _overview)]
    parts += experiment_sections(experiments)
    parts += [
        ("oct", "Figs. 9–11: OCT B-scans and MIPs per mode", sections.oct_images),
        ("robustness", "Robustness: plant variants", sections.robustness),
        ("safety", "The safety block of every run", sections.safety),
        ("latency", "The latency chain", sections.latency),
        ("machine", "Machine, version, seed", sections.machine),
    ]
    body = "".join(section(a, t, fn(ctx)) for a, t, fn in parts)
    title = "octbot evaluation report" + (" (quick run)" if ctx.quick else "")
    return page(title, [(a, t.split(":")[0]) for a, t, _ in parts], body)


def report_json(ctx: Context, wall_s: float) -> dict[str, Any]:
    return {
        "machine": ctx.machine,
        "quick": ctx.quick,
        "wall_s": round(wall_s, 1),
        "runs": [
            {"plant": r.variant, "experiment": r.experiment, "mode": r.mode, "folder": r.folder,
             "ok": o.ok, "error": o.error, "wall_s": o.wall_s, "metrics": o.metrics}
            for r, o in ctx.outcomes.items()
        ],
        "robustness": sections.robustness_rows(ctx),
    }


def dumps(obj: Any) -> str:
    return json.dumps(obj, indent=1) + "\n"
