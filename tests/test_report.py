"""`octbot report`: a --quick report on a subset (two experiments, two modes, two plants) is one
self-contained page with every section, whose figures are the runs' own metrics.json; bad input
is refused before any run; a failing run is an error in the page, not the end of the report."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import pytest

from octbot import cli, config
from octbot.config import ConfigError
from octbot.experiments import runner
from octbot.report import page, plan, sections
from octbot.report.build import make_report
from octbot.report.execute import run_all
from octbot.report.html import fmt
from octbot.report.machine import machine_block
from octbot.report.sections import Context

MODES = "eye,pupil+aiming"


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("report")
    data = make_report(config.load(), out, experiments="step,sweep", modes=MODES,
                       variants="nominal,lag80", jobs=2, quick=True)
    return out, data


class _Tables(HTMLParser):
    """Each section's table rows (cell texts), and every tag's attributes."""

    def __init__(self) -> None:
        super().__init__()
        self.section: str | None = None
        self.rows: dict[str, list[tuple[bool, list[str]]]] = {}  # (a header row?, cells)
        self.attrs: list[tuple[str, dict[str, str | None]]] = []
        self._row: list[str] | None = None
        self._cell: list[str] | None = None
        self._header = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self.attrs.append((tag, a))
        if tag == "section":
            self.section = a["id"]
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []
            self._header = tag == "th"

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._row is not None and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None and self.section is not None:
            self.rows.setdefault(self.section, []).append((self._header, self._row))
            self._row = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def _parse(path: Path) -> _Tables:
    p = _Tables()
    p.feed(path.read_text())
    return p


def _row(t: _Tables, section: str, *first: str) -> dict[str, str]:
    """The section's first row that starts with `first`, by its table's column names."""
    header: list[str] = []
    for is_header, r in t.rows[section]:
        if is_header:
            header = r
        elif r[: len(first)] == list(first):
            return dict(zip(header, r, strict=True))
    raise AssertionError(f"no row {first} in {section}")


def test_the_page_is_one_self_contained_file(report: tuple[Path, dict[str, Any]]) -> None:
    out, _ = report
    text = (out / "report.html").read_text()
    assert not re.search(r"https?:", text)
    assert "<script" not in text and "<link" not in text and "@import" not in text
    t = _parse(out / "report.html")
    images = [a for tag, a in t.attrs if tag == "img"]
    # both combined plots and each mode's own step.png and sweep.png
    assert len(images) >= 2 + 2 * 2
    for tag, a in t.attrs:
        if "src" in a:
            assert (a["src"] or "").startswith("data:image/png;base64,"), (tag, a["src"][:40])
        if "href" in a:
            assert (a["href"] or "").startswith("#")


def test_the_page_has_every_section(report: tuple[Path, dict[str, Any]]) -> None:
    out, _ = report
    ids = {a["id"] for tag, a in _parse(out / "report.html").attrs if tag == "section"}
    assert ids >= {"overview", "oct", "robustness", "safety", "latency", "machine"}
    assert ids >= set(runner.NAMES)  # every experiment, run or not, dedicated section or not
    assert "Quick run" in (out / "report.html").read_text()


def test_the_figures_shown_are_the_runs_metrics(report: tuple[Path, dict[str, Any]]) -> None:
    out, data = report
    t = _parse(out / "report.html")
    for variant in ("nominal", "lag80"):
        for mode in MODES.split(","):
            folder = out / "runs" / variant
            step = json.loads((folder / f"step-{mode.replace('+', '_')}" / "metrics.json")
                              .read_text())
            row = _row(t, "step", variant, mode)
            for key in ("lag_ms", "rise_ms", "settling_ms", "peak_error_um"):
                assert row[key] == fmt(step[key])
            sweep = json.loads((folder / f"sweep-{mode.replace('+', '_')}" / "metrics.json")
                               .read_text())
            r = _row(t, "sweep", variant, mode)
            assert r["rejection_bandwidth_hz"] == fmt(sweep["rejection_bandwidth_hz"])
            rob = _row(t, "robustness", variant, mode)
            assert rob["step_settling_ms"] == fmt(step["settling_ms"])
            worst = max(step["safety"]["max_axis_speed_mm_s"],
                        sweep["safety"]["max_axis_speed_mm_s"])
            assert rob["max_axis_speed_mm_s"] == fmt(worst)
            lat = _row(t, "latency", variant, mode)
            assert lat["lag_ms (robot)"] == fmt(step["lag_ms"])
    # the latency chain is the configs' own: the variant's robot lag beside the nominal one
    chain = _row(t, "latency", "robot onset, all three (ms to 5 % of a step)")
    assert chain["nominal"] == fmt(config.load().sim.robot.lag_ms)
    assert chain["lag80"] == fmt(plan.LAG80_ROBOT_LAG_MS)
    # report.json: every run with the metrics on disk, and the machine block
    assert len(data["runs"]) == 8 and all(r["ok"] for r in data["runs"])
    for r in data["runs"]:
        assert r["metrics"] == json.loads((out / "runs" / r["folder"] / "metrics.json")
                                          .read_text())
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["machine"]["seed"] == config.load().sim.seed
    assert on_disk["quick"] is True


def test_the_plant_variants_change_the_plant_only() -> None:
    base = config.load()
    b = config.to_dict(base)
    for name in plan.VARIANTS:
        c = config.to_dict(plan.run_config(base, plan.Run(name, "step", "eye"), quick=False))
        assert {k: v for k, v in c.items() if k != "sim"} == {
            k: v for k, v in b.items() if k != "sim"}
    lag = plan.run_config(base, plan.Run("lag80", "step", "eye"), quick=False)
    assert lag.sim.robot.lag_ms == plan.LAG80_ROBOT_LAG_MS != base.sim.robot.lag_ms
    assert lag.control.predictive_robot_lag_ms == base.control.predictive_robot_lag_ms
    noisy = plan.run_config(base, plan.Run("noise2x", "step", "eye"), quick=False)
    for cam in ("eye_camera", "pupil_camera"):
        for k in ("lateral_precision_um", "axial_precision_um"):
            assert getattr(getattr(noisy.sim, cam), k) == 2 * getattr(getattr(base.sim, cam), k)
    assert noisy.control.predictive_pupil_noise_um == base.control.predictive_pupil_noise_um
    q = plan.run_config(base, plan.Run("nominal", "step", "eye"), quick=True)
    assert {k: v for k, v in config.to_dict(q).items() if k != "experiments"} == {
        k: v for k, v in b.items() if k != "experiments"}


def test_bad_input_is_refused_before_any_run(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    cfg = config.load()
    out = tmp_path / "r"
    for kw, what in (({"modes": "eye,turbo"}, "'turbo'"), ({"experiments": "dance"}, "'dance'"),
                     ({"variants": "lag999"}, "'lag999'"), ({"modes": ","}, "empty"),
                     ({"jobs": 0}, "--jobs")):
        with pytest.raises(ConfigError, match=what):
            make_report(cfg, out, **kw)  # type: ignore[arg-type]
    assert not out.exists()  # refused before anything was made
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ConfigError, match="not a folder"):
        make_report(cfg, blocker, experiments="step")
    assert cli.main(["report", "--out", str(out), "--modes", "turbo"]) == 2
    assert "unknown 'turbo'" in capsys.readouterr().err
    assert not out.exists()


def _broken(cfg: config.Config) -> dict[str, Any]:
    # a robot onset shorter than its own interpolation and servo: the plant's config refuses it
    return {"sim": {"robot": {"lag_ms": 0.5}}}


def test_a_failing_run_is_an_error_in_the_page(report: tuple[Path, dict[str, Any]],
                                               tmp_path: Path) -> None:
    variants = {**plan.VARIANTS, "broken": plan.Variant("broken", "a broken plant", _broken)}
    data = make_report(config.load(), tmp_path, experiments="step", modes="eye",
                       variants="nominal,broken", jobs=1, quick=True, known_variants=variants)
    by = {r["plant"]: r for r in data["runs"]}
    assert by["nominal"]["ok"] and not by["broken"]["ok"]
    assert "lag_ms" in by["broken"]["error"]
    text = (tmp_path / "report.html").read_text()
    assert "broken step eye failed" in text and "1 failed" in text
    assert (tmp_path / "runs" / "broken" / "step-eye" / "error.txt").exists()
    # the run that did not fail is the same, in-process, as in the report's two workers
    out, _ = report
    assert (tmp_path / "runs/nominal/step-eye/metrics.json").read_bytes() == (
        out / "runs/nominal/step-eye/metrics.json").read_bytes()


def test_resume_reads_the_runs_back_and_generic_sections_show_any_experiment(
        report: tuple[Path, dict[str, Any]]) -> None:
    out, data = report
    cfg = config.load()
    runs = plan.plan("step,sweep", MODES, "nominal,lag80", runner.NAMES)
    outcomes = run_all(runs, cfg, out, jobs=2, quick=True, resume=True)
    assert all(o.wall_s is None and o.ok for o in outcomes.values())  # none run again
    assert [o.metrics for o in outcomes.values()] == [r["metrics"] for r in data["runs"]]
    ctx = Context(out, outcomes, cfg, True, MODES.split(","), ["nominal", "lag80"],
                  machine_block(cfg, jobs=2, quick=True))
    # an experiment the report has no section for (a later branch's) still gets one
    names = [a for a, _, _ in page.experiment_sections([*runner.NAMES, "blinks"])]
    assert names[-1] == "blinks" and set(names) == {*runner.NAMES, "blinks"}
    assert "Not run" in sections.generic(ctx, "blinks")
    html = sections.generic(ctx, "step")  # the generic section on a real run
    m = outcomes[plan.Run("nominal", "step", "eye")].metrics
    assert m is not None and f"&quot;lag_ms&quot;: {m['lag_ms']}" in html
    assert html.count('src="data:image/png;base64,') == 4  # each run's step.png


def test_the_machine_block_names_the_machine_and_the_seed() -> None:
    cfg = config.replace(config.load(), sim={"seed": 7})
    m = machine_block(cfg, jobs=3, quick=False)
    assert m["seed"] == 7 and m["jobs"] == 3 and m["quick"] is False
    assert m["cpu_count"] and m["python"] and m["numpy"] and m["octbot_version"]
    assert m["git_commit"] is None or re.fullmatch(r"[0-9a-f]{40}", m["git_commit"])


def test_the_page_renders_in_a_headless_browser(report: tuple[Path, dict[str, Any]],
                                                tmp_path: Path) -> None:
    from octbot.ui import bench

    if shutil.which(bench.CHROMIUM) is None:
        pytest.skip(f"needs Debian's chromium at {bench.CHROMIUM}")
    out, _ = report
    shot = tmp_path / "report.png"
    r = subprocess.run(
        [bench.CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
         "--disable-background-networking", f"--user-data-dir={tmp_path / 'profile'}",
         f"--screenshot={shot}", "--window-size=1300,3000", (out / "report.html").as_uri()],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert shot.stat().st_size > 50_000  # a page of tables and plots, not a blank one


def _dies_in_a_worker(cfg: config.Config) -> dict[str, Any]:
    # a worker process that dies outright (as one killed for memory would); the report's own
    # process, which builds this variant's config for the latency chain, is left alone
    import multiprocessing
    import os

    if multiprocessing.parent_process() is not None:
        os._exit(9)
    return {}


def test_a_worker_that_dies_is_reported_not_fatal(tmp_path: Path) -> None:
    variants = {"dies": plan.Variant("dies", "a worker that dies", _dies_in_a_worker)}
    data = make_report(config.load(), tmp_path, experiments="startle", modes="eye,pupil",
                       variants="dies", jobs=2, quick=True, known_variants=variants)
    assert [r["ok"] for r in data["runs"]] == [False, False]
    assert all(r["error"] for r in data["runs"])
    assert "2 failed" in (tmp_path / "report.html").read_text()


def test_the_startles_lunge_is_the_margins_test_a_fast_axis_is_a_violation() -> None:
    block = {"max_axis_speed_mm_s": 100.0, "workspace_exits": 0, "min_standoff_mm": 64.0,
             "configured_min_standoff_mm": 73.0, "planner_errors": 0, "safety_interventions": 0}
    assert sections._verdict(block, "step")[0] == "VIOLATION"  # a stand-off the scanner made
    assert sections._verdict(block, "startle")[0].startswith("safe; stand-off")
    fast = {**block, "max_axis_speed_mm_s": 100.5}
    assert sections._verdict(fast, "startle")[0] == "VIOLATION"
    ok = {**block, "min_standoff_mm": 80.0}
    assert sections._verdict(ok, "step") == ("safe", "good")


def test_a_fixed_mode_experiment_runs_once_per_plant_in_its_mode() -> None:
    # `axial` measures mode predictive's own estimate: one run per plant, and none when --modes
    # leaves predictive out; the modes' experiments still run per mode
    runs = plan.plan("axial,step", "eye,predictive", "nominal,lag80", runner.NAMES)
    assert [r for r in runs if r.experiment == "axial"] == [
        plan.Run("nominal", "axial", "predictive"), plan.Run("lag80", "axial", "predictive")]
    assert len([r for r in runs if r.experiment == "step"]) == 4
    assert [r.experiment for r in plan.plan("axial,step", "eye", "nominal", runner.NAMES)] == [
        "step"]
