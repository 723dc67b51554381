"""`octbot report`: check the inputs, run the plan, write report.html and report.json."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from octbot.config import Config, ConfigError
from octbot.report import page
from octbot.report.execute import run_all
from octbot.report.machine import machine_block
from octbot.report.plan import VARIANTS, Variant, plan
from octbot.report.sections import Context


def make_report(
    cfg: Config,
    out: Path,
    *,
    experiments: str | None = None,
    modes: str | None = None,
    variants: str | None = None,
    jobs: int | None = None,
    quick: bool = False,
    resume: bool = False,
    known_variants: dict[str, Variant] = VARIANTS,
) -> dict[str, Any]:
    """Every input is checked before the first run (names, jobs, the output folder); then the
    runs, then the page. Returns report.json's content."""
    from octbot.experiments import runner

    runs = plan(experiments, modes, variants, runner.NAMES, known_variants)
    jobs = (os.cpu_count() or 1) if jobs is None else jobs
    if jobs < 1:
        raise ConfigError(f"--jobs {jobs}: must be ≥ 1")
    if runner.real_time(cfg):
        raise ConfigError("the report runs in virtual time: the config's rig drives a real "
                          "driver (a protocol twin); use `octbot experiment` for that")
    runner.check_out_dir(out)
    t0 = time.perf_counter()
    outcomes = run_all(runs, cfg, out, jobs=jobs, quick=quick, resume=resume,
                       variants=known_variants)
    wall = time.perf_counter() - t0
    ctx = Context(
        root=out, outcomes=outcomes, base=cfg, quick=quick,
        modes=list(dict.fromkeys(r.mode for r in runs if r.mode is not None)),
        variants=list(dict.fromkeys(r.variant for r in runs)),
        machine=machine_block(cfg, jobs=jobs, quick=quick), known_variants=known_variants,
    )
    exps = list(dict.fromkeys(runner.NAMES))
    (out / "report.html").write_text(page.render(ctx, exps))
    data = page.report_json(ctx, wall)
    (out / "report.json").write_text(page.dumps(data))
    return data
