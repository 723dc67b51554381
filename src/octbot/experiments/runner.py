"""`octbot experiment NAME`: run a protocol in virtual time, write metrics.json and the plots. On a
rig of protocol twins (configs/sim-protocols.toml) it runs on the real clock (`harness.real_time`),
without the OCT engine (the experiments make their volumes from the recorded run)."""

from __future__ import annotations

import asyncio
import json
import sys
import tempfile
from collections.abc import Coroutine
from pathlib import Path
from typing import Any

from octbot import config
from octbot.clock import run_virtual
from octbot.config import MODES, Config, ConfigError
from octbot.experiments import behaviour as behaviour_protocol
from octbot.experiments import oct_volumes, plots, protocols, traces
from octbot.experiments.harness import real_time, volume_duration_s
from octbot.sim import motion

NAMES = (
    "tracking", "step", "pursuit", "alignment", "physiologic", "startle", "sweep", "behaviour",
    "axial",
)


def run(
    name: str, cfg: Config, *, mode: str, out_dir: Path, profile: Path | None = None
) -> dict[str, Any]:
    if name not in NAMES:
        raise ValueError(f"unknown experiment {name!r} (available: {', '.join(NAMES)})")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if profile is not None and name != "pursuit":
        raise ValueError("--profile applies to the pursuit experiment")
    # every input is checked before a run of minutes: the profile, then the output folder
    prof = None if profile is None else motion.CsvProfile.load(profile)
    check_out_dir(out_dir)
    real = real_time(cfg)
    if real:
        cfg = config.replace(cfg, daemon={"oct": False})

    def execute(run: Coroutine[Any, Any, Any]) -> Any:
        if not real:
            return run_virtual(run)
        sys.setswitchinterval(0.0005)  # as `serve`: worker threads hand the GIL back sooner
        return asyncio.run(run)

    match name:
        case "tracking":
            return _tracking(cfg, out_dir)
        case "step":
            result, data = execute(protocols.step(cfg, mode))
        case "pursuit":
            result, data = execute(protocols.pursuit(cfg, mode, prof))
        case "alignment":
            result, data = execute(protocols.alignment(cfg, mode))
        case "physiologic":
            result, data = execute(protocols.physiologic(cfg, mode))
        case "startle":
            result, data = execute(protocols.startle(cfg, mode))
        case "sweep":
            result, data = execute(protocols.sweep(cfg, mode))
        case "behaviour":
            result, data = execute(behaviour_protocol.behaviour(cfg, mode))
        case "axial":  # mode predictive's axial estimate, OCT fused and not (experiments/axial.py)
            from octbot.experiments import axial

            result, data = execute(axial.axial(cfg))
    # where it ran: virtual time (deterministic for a seed) or the real clock through the
    # protocol twins (not deterministic: the machine's timing enters)
    result["clock"] = "real (protocol twins)" if real else "virtual"
    result["sensors"] = cfg.sim.sensors
    result["seed"] = cfg.sim.seed
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    if name == "step":
        plots.step_plot(out_dir / "step.png", data, result)
        traces.save_step_trace(out_dir / "step_trace.npz", data)
    elif name == "startle":
        plots.startle_plot(out_dir / "startle.png", data, result)
    elif name == "sweep":
        plots.sweep_plot(out_dir / "sweep.png", result)
    elif name == "axial":
        pass  # its figures are the JSON's
    else:
        plots.runs_plot(
            out_dir / f"{name}.png", data["runs"], f"{name}, mode {mode}", volume_duration_s(cfg)
        )
        images = []
        for stem, synth in data.get("oct", []):
            if synth is not None:
                images += oct_volumes.save_pngs(cfg, synth, out_dir, stem)
        if images:
            result["images"] = images
            (out_dir / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def check_out_dir(out_dir: Path) -> None:
    """Create the output folder and write a probe file into it, so that a folder octbot cannot
    write is one error before the run rather than a traceback after it."""
    try:
        if out_dir.exists() and not out_dir.is_dir():
            raise ConfigError(f"{out_dir}: the output folder exists and is not a folder")
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out_dir, prefix=".octbot-probe-") as fh:
            fh.write(b"probe")
    except OSError as exc:
        raise ConfigError(f"{out_dir}: cannot write the output folder: {exc.strerror}") from None


def _tracking(cfg: Config, out_dir: Path) -> dict[str, Any]:
    """Table I (paper §IV-A): the rendered cameras and the image trackers, the head on a stage. The
    scanner stays put (away for the eye trackers, aligned at the working distance for the pupil
    tracker), so the safety block records a scanner at rest."""
    from octbot.experiments import table1

    out_dir.mkdir(parents=True, exist_ok=True)
    table = table1.run(cfg, plot_path=out_dir / "tracking.png", seed=cfg.sim.seed)
    result: dict[str, Any] = {"experiment": "tracking", **table}
    result["safety"] = {
        "max_axis_speed_mm_s": 0.0,
        "workspace_exits": 0,
        "min_standoff_mm": cfg.sim.scanner.working_distance_mm,
        "configured_min_standoff_mm": cfg.min_standoff_mm,
        "planner_errors": 0,
        "safety_interventions": 0,
    }
    result["sensors"] = "image"
    result["seed"] = cfg.sim.seed
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
