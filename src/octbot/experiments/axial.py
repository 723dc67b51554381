"""`octbot experiment axial`: the axial estimate of mode predictive scored Table I's way
(experiments/table1.py, SPEC §3), in the closed loop (issue 14 item 2).

The head is stepped along x (the axial axis) through `axial_steps` positions `axial_step_mm` apart
about its start, each held `axial_hold_s`, while mode predictive tracks it; in the last half of
each hold the apex relative to the focal point (along x: what the reference arm nulls) is sampled
`axial_samples` times:

- "fused": the controller's own estimate (`Controller.axial_estimate_mm`: the Kalman estimate
  against the scanner's prediction), with the OCT's apex measurement fused (the config as given);
- "pupil_only": the same estimate in a second run with `control.predictive_oct_axial` off;
- "pupil_raw": the pupil tracker's latest depth as it reports it (the first run's), no filter;

each against the truth (true apex − true tool position − working distance). Precision = the
standard deviation at a step, averaged over steps; accuracy = the standard deviation of the error
in the displacement from the first step, over all samples (table1._score, x only). The robot
tracks meanwhile, so its repeatability wander (in the tool, not in its feedback) is in the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from octbot import config as config_mod
from octbot.config import PREDICTIVE_MODE, Config
from octbot.experiments import metrics as m
from octbot.experiments.harness import Session, progress_bar
from octbot.sim import motion

Samples = dict[str, list[list[float]]]  # name -> per step, the samples (mm)


@dataclass
class StepSequence:
    """Stage steps one after another (their displacements add)."""

    steps: list[motion.StageStep] = field(default_factory=list)
    onset_s: float = 0.0

    def displacement_mm(self, t_s: float) -> np.ndarray:
        out = np.zeros(3)
        for s in self.steps:
            out += s.displacement_mm(t_s)
        return out


def score(est: list[list[float]], truth: list[list[float]]) -> dict[str, float]:
    """Table I's axial precision and accuracy (µm) of per-step samples (table1._score's, x)."""
    e = [np.asarray(x) for x in est]
    t = [np.asarray(x) for x in truth]
    prec = [float(np.std(x, ddof=1)) for x in e]
    e0, t0 = float(e[0].mean()), float(t[0].mean())
    err = np.concatenate([(x - e0) - (y - t0) for x, y in zip(e, t, strict=True)])
    return {
        "axial_precision_um": round(float(np.mean(prec)) * 1e3, 2),
        "axial_accuracy_um": round(float(np.std(err)) * 1e3, 2),
        "axial_mean_error_um": round(float(np.mean(np.concatenate(e) - np.concatenate(t))) * 1e3,
                                     2),
        "samples": int(err.size),
    }


async def _run(cfg: Config, label: str) -> tuple[Samples, dict[str, Any]]:
    e = cfg.experiments
    n = e.axial_steps
    total = e.warmup_max_s + 1.0 + n * e.axial_hold_s
    bar = progress_bar(total, f"axial {label}")
    out: Samples = {"est": [], "raw": [], "truth": []}
    async with Session(cfg, progress=bar) as s:
        aligned = await s.wait_for(s.aligned, e.warmup_max_s) is not None
        await s.sleep(1.0)
        ctl = s.daemon.loop.controller
        mc = cfg.sim.motion
        seq = StepSequence()
        s.world.head.profile = seq
        c = cfg.control
        a2p = c.apex_to_pupil_mm
        for k in range(n):
            amp = -(n - 1) / 2 * e.axial_step_mm if k == 0 else e.axial_step_mm
            seq.steps.append(motion.StageStep(amp, 0, s.now, mc.step_speed_mm_s,
                                              mc.step_accel_mm_s2))
            await s.sleep(e.axial_hold_s / 2)
            est, raw, truth = [], [], []
            dt = e.axial_hold_s / 2 / e.axial_samples
            for _ in range(e.axial_samples):
                await s.sleep(dt)
                t = s.now
                x = ctl.axial_estimate_mm(t)
                p = s.daemon.state.pupil.get()
                w = s.world
                with w.lock:
                    w.advance(t)
                    apex = w.head.apex_mm(w.target_eye, t)
                    tool = w.robot.position_mm
                if x is None or p is None or not p.found:
                    continue
                est.append(x)
                raw.append(float(p.position_mm[0]) - a2p)
                truth.append(float(apex[0] - tool[0]) - c.working_distance_mm)
            if len(est) < 2:
                raise RuntimeError(f"axial {label}: no estimate at step {k}")
            out["est"].append(est)
            out["raw"].append(raw)
            out["truth"].append(truth)
        a = s.trace.arrays()
        info = {
            "aligned_before_steps": aligned,
            "oct_fused": ctl.oct_axial.fused,
            "oct_not_found": ctl.oct_axial.not_found,
            "oct_rejected": ctl.oct_axial.rejected,
            "safety": m.safety(a, cfg),
        }
    bar.close()
    return out, info


async def axial(cfg: Config) -> tuple[dict[str, Any], dict[str, Any]]:
    """Both runs (OCT fused; pupil only) in one session's virtual time each."""
    base = {"mode": PREDICTIVE_MODE, "auto_arm": True}
    on = config_mod.replace(cfg, control={**base, "predictive_oct_axial": True})
    off = config_mod.replace(cfg, control={**base, "predictive_oct_axial": False})
    fused, info_on = await _run(on, "fused")
    pupil, info_off = await _run(off, "pupil only")
    e = cfg.experiments
    result: dict[str, Any] = {
        "experiment": "axial",
        "mode": PREDICTIVE_MODE,
        "steps": e.axial_steps,
        "step_mm": e.axial_step_mm,
        "hold_s": e.axial_hold_s,
        "fused": {**score(fused["est"], fused["truth"]), **_info(info_on)},
        "pupil_only": {**score(pupil["est"], pupil["truth"]), **_info(info_off)},
        "pupil_raw": score(fused["raw"], fused["truth"]),
        "safety": info_on["safety"],
    }
    f, p = result["fused"]["axial_accuracy_um"], result["pupil_only"]["axial_accuracy_um"]
    result["accuracy_gain"] = None if f <= 0 or math.isnan(f) else round(p / f, 1)
    return result, {"fused": fused, "pupil": pupil}


def _info(info: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in info.items() if k != "safety"}
