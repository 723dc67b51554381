"""What a report runs: experiment × mode × plant variant, each into its own folder.

The plant variants (issue 14's robustness target: "on a plant with 80 ms lag, or twice the camera
noise, the same modes never violate safety and degrade gracefully") change the simulator's keys
(`sim.*`) only, never the controller's: the controller keeps its model of a 50 ms robot
(`control.predictive_robot_lag_ms`) and its trackers' noise figures, as a real controller would
when the rig turns out worse than it was told."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from octbot.config import MODES, Config, ConfigError

Overrides = dict[str, Any]

# experiments whose result does not depend on the mode (the trackers alone: Table I); run once
MODE_INDEPENDENT = frozenset({"tracking"})
# experiments of one mode's own machinery, run once per plant in that mode (with --modes naming
# it): `axial` measures mode predictive's axial estimate with the OCT fused and without
FIXED_MODE = {"axial": "predictive"}

# issue 14: "a plant with 80 ms lag"
LAG80_ROBOT_LAG_MS = 80.0
# issue 14: "twice the camera noise"
NOISE_FACTOR = 2.0


@dataclass(frozen=True)
class Variant:
    """A plant variant: a name for folders and the command line, a title for the page, and the
    `sim.*` overrides it lays over the base config (made from the base config's own values)."""

    name: str
    title: str
    overrides: Callable[[Config], Overrides]
    # the mode-independent experiments (Table I: the trackers alone) run in the nominal plant only
    runs_mode_independent: bool = False


def _nominal(cfg: Config) -> Overrides:
    return {}


def _lag80(cfg: Config) -> Overrides:
    return {"sim": {"robot": {"lag_ms": LAG80_ROBOT_LAG_MS}}}


def _noise2x(cfg: Config) -> Overrides:
    """Twice the cameras' noise in both sensor models: the measurement model's white noise (the
    precision figures of Table I) and the rendered images' sensor noise (IR counts, read noise,
    the depth's subpixel disparity noise). The bias fields (Table I accuracy) stay: they are
    calibration, not noise."""
    s, f = cfg.sim, NOISE_FACTOR
    return {
        "sim": {
            "eye_camera": {
                "lateral_precision_um": s.eye_camera.lateral_precision_um * f,
                "axial_precision_um": s.eye_camera.axial_precision_um * f,
            },
            "pupil_camera": {
                "lateral_precision_um": s.pupil_camera.lateral_precision_um * f,
                "axial_precision_um": s.pupil_camera.axial_precision_um * f,
            },
            "image": {
                "ir_noise_dn": s.image.ir_noise_dn * f,
                "read_noise_e": s.image.read_noise_e * f,
                "depth_subpixel": s.image.depth_subpixel * f,
            },
        }
    }


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("nominal", "nominal plant", _nominal, runs_mode_independent=True),
        Variant("lag80", f"robot lag {LAG80_ROBOT_LAG_MS:g} ms (sim.robot.lag_ms)", _lag80),
        Variant("noise2x", f"{NOISE_FACTOR:g}× camera noise (sim.*_camera precision, "
                "sim.image noise)", _noise2x),
    )
}


def quick_overrides() -> Overrides:
    """`--quick`: the experiments shortened through their own `experiments.*` keys, for tests and
    a first look (one pursuit velocity over a shorter run, four sweep frequencies with short
    windows, one physiologic volume, one alignment position, shorter observations; coarser OCT
    synthesis). The figures are then not the protocols' and the page says so."""
    return {
        "experiments": {
            "pursuit_velocities_mm_s": [30.0],
            "pursuit_distance_mm": 110.0,
            "sweep_points": 4,
            "sweep_min_hz": 1.0,
            "sweep_max_hz": 20.0,
            "sweep_settle_cycles": 1.0,
            "sweep_settle_min_s": 0.5,
            "sweep_fit_min_s": 0.5,
            "physiologic_volumes": 1,
            "alignment_offsets_mm": [50.0],
            # eye mode settles in ≈0.6 s and settling needs a 0.5 s hold after it
            "step_observe_s": 2.0,
            "startle_observe_s": 1.0,
            "oct_ascans": 64,
            "oct_bscan_stride": 8,
        }
    }


@dataclass(frozen=True)
class Run:
    variant: str
    experiment: str
    mode: str | None  # None: a mode-independent experiment

    @property
    def folder(self) -> str:
        mode = "" if self.mode is None else "-" + self.mode.replace("+", "_")
        return f"{self.variant}/{self.experiment}{mode}"

    @property
    def label(self) -> str:
        return f"{self.variant} {self.experiment}" + ("" if self.mode is None else f" {self.mode}")

    def out_dir(self, root: Path) -> Path:
        return root / "runs" / self.folder


def _names(text: str | Sequence[str] | None, known: Sequence[str], what: str) -> list[str]:
    if text is None:
        return list(known)
    items = [s.strip() for s in text.split(",")] if isinstance(text, str) else list(text)
    items = [s for s in items if s]
    if not items:
        raise ConfigError(f"--{what}: empty (known: {', '.join(known)})")
    unknown = [s for s in items if s not in known]
    if unknown:
        raise ConfigError(
            f"--{what}: unknown {', '.join(repr(s) for s in unknown)} (known: {', '.join(known)})"
        )
    return list(dict.fromkeys(items))  # in the order given, once each


def plan(
    experiments: str | Sequence[str] | None,
    modes: str | Sequence[str] | None,
    variants: str | Sequence[str] | None,
    known_experiments: Sequence[str],
    known_variants: dict[str, Variant] = VARIANTS,
) -> list[Run]:
    """The runs, in a fixed order (variant, experiment, mode); unknown names are a ConfigError
    before anything runs."""
    exps = _names(experiments, known_experiments, "experiments")
    ms = _names(modes, MODES, "modes")
    vs = _names(variants, list(known_variants), "variants")
    runs = []
    for v in vs:
        for e in exps:
            if e in MODE_INDEPENDENT:
                if known_variants[v].runs_mode_independent:
                    runs.append(Run(v, e, None))
                continue
            if e in FIXED_MODE:
                runs += [Run(v, e, FIXED_MODE[e])] if FIXED_MODE[e] in ms else []
                continue
            runs += [Run(v, e, m) for m in ms]
    if not runs:
        raise ConfigError("nothing to run: the mode-independent experiments run in the nominal "
                          "plant only")
    return runs


def run_config(base: Config, run: Run, quick: bool,
               known_variants: dict[str, Variant] = VARIANTS) -> Config:
    """The config one run uses: the base, --quick's experiments.* keys, the variant's sim.* keys."""
    from octbot import config as config_mod

    cfg = base
    if quick:
        cfg = config_mod.replace(cfg, **quick_overrides())
    ov = known_variants[run.variant].overrides(base)
    if set(ov) - {"sim"}:
        raise ConfigError(f"plant variant {run.variant!r} may change sim.* keys only, not "
                          f"{', '.join(sorted(set(ov) - {'sim'}))}")
    return config_mod.replace(cfg, **ov) if ov else cfg
