"""Running a report's runs: in worker processes (`jobs` at a time), each through
`experiments.runner.run` into its own folder, with one progress bar over them all. Each run is in
virtual time from its config's seed, so its metrics.json is the same whatever the number of
workers or the order they finish in. A run that raises is kept as its error (the others go on);
its folder gets error.txt. With `resume`, a run whose metrics.json already exists is read back,
not run again."""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from octbot.config import Config
from octbot.report.plan import VARIANTS, Run, Variant, run_config


@dataclass
class Outcome:
    run: Run
    metrics: dict[str, Any] | None  # None: it failed
    error: str | None
    wall_s: float | None  # None: read back from an earlier report (--resume)

    @property
    def ok(self) -> bool:
        return self.metrics is not None


@dataclass(frozen=True)
class Job:
    run: Run
    base: Config
    quick: bool
    root: Path
    variants: dict[str, Variant]


def execute(job: Job) -> Outcome:
    """One run (in a worker). Its own progress bars are silenced: stderr, where tqdm draws, goes to
    the run's log.txt (not a terminal, so the bars stay off; warnings are kept there)."""
    from octbot.experiments import runner

    out = job.run.out_dir(job.root)
    out.mkdir(parents=True, exist_ok=True)
    (out / "error.txt").unlink(missing_ok=True)
    t0 = time.perf_counter()
    with open(out / "log.txt", "w") as log, contextlib.redirect_stderr(log):
        try:
            cfg = run_config(job.base, job.run, job.quick, job.variants)
            mode = job.run.mode or cfg.control.mode
            metrics = runner.run(job.run.experiment, cfg, mode=mode, out_dir=out)
            return Outcome(job.run, metrics, None, round(time.perf_counter() - t0, 2))
        except Exception as exc:  # a failed run is reported in the page, not fatal to the rest
            text = f"{type(exc).__name__}: {exc}"
            traceback.print_exc(file=log)
            (out / "error.txt").write_text(text + "\n")
            return Outcome(job.run, None, text, round(time.perf_counter() - t0, 2))


def _resumed(run: Run, root: Path) -> Outcome | None:
    p = run.out_dir(root) / "metrics.json"
    try:
        return Outcome(run, json.loads(p.read_text()), None, None)
    except (OSError, ValueError):
        return None


def run_all(
    runs: list[Run],
    base: Config,
    root: Path,
    *,
    jobs: int,
    quick: bool,
    resume: bool = False,
    variants: dict[str, Variant] = VARIANTS,
) -> dict[Run, Outcome]:
    done: dict[Run, Outcome] = {}
    todo = []
    for r in runs:
        old = _resumed(r, root) if resume else None
        if old is not None:
            done[r] = old
        else:
            todo.append(Job(r, base, quick, root, variants))
    bar = tqdm(total=len(runs), initial=len(done), desc="report", unit="run", disable=None,
               file=sys.stderr, dynamic_ncols=True)
    try:
        if jobs <= 1:
            for job in todo:
                bar.set_postfix_str(job.run.label)
                done[job.run] = execute(job)
                bar.update(1)
        else:
            _in_pool(todo, jobs, done, bar)
    finally:
        bar.close()
    return {r: done[r] for r in runs}


def _in_pool(todo: list[Job], jobs: int, done: dict[Run, Outcome], bar: tqdm) -> None:
    # fork: the workers start at once with the parent's imports (spawn would import octbot,
    # numpy, numba and matplotlib again in each); nothing in the parent runs threads of ours yet
    ctx = multiprocessing.get_context("fork" if sys.platform == "linux" else "spawn")
    queue = list(todo)
    running: dict[Future[Outcome], Job] = {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        while queue or running:
            while queue and len(running) < jobs:  # at most `jobs` in flight: the bar names them
                job = queue.pop(0)
                try:
                    running[pool.submit(execute, job)] = job
                except BrokenProcessPool as exc:  # a worker died: the runs left cannot start
                    done[job.run] = Outcome(job.run, None, f"not run: {exc}", None)
                    bar.update(1)
            if not running:
                continue
            bar.set_postfix_str(", ".join(j.run.label for j in running.values()))
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                job = running.pop(f)
                try:
                    done[job.run] = f.result()
                except Exception as exc:  # the worker itself died (killed, out of memory)
                    done[job.run] = Outcome(job.run, None, f"{type(exc).__name__}: {exc}", None)
                bar.update(1)
