"""OCT volumes of an experiment, synthesised from the run's recorded geometry (robot, galvo,
reference arm, true apex; 1 kHz) and processed by the real pipeline, then scored by the image
metrics alone (no ground truth) — beside the ground-truth residuals of SPEC §4.

The virtual-time run cannot host the engine's real-time threads, so the volume is made after the
run from the same geometry the digitizer would have seen, B-scan by B-scan at its own time slot.
To keep experiments quick, every `oct_bscan_stride`-th B-scan of the 512 is synthesised with
`oct_ascans` A-scans (the timing is the full raster's); the best volume's middle B-scan is also made
at full resolution for the PNGs next to metrics.json.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from octbot.config import Config
from octbot.experiments.metrics import rounded
from octbot.oct import scan as scan_patterns
from octbot.oct.metrics import volume_metrics
from octbot.oct.processing import Processor
from octbot.sim.digitizer import BeamGeometry, GeometryRecorder, RigOptics, SimDigitizer


def _recorder(w: dict[str, np.ndarray]) -> GeometryRecorder:
    rec = GeometryRecorder(history=len(w["t_s"]) + 1)
    for i, t in enumerate(w["t_s"]):
        rec.record(
            BeamGeometry(
                t_s=float(t),
                scanner_mm=tuple(float(v) for v in w["robot_mm"][i]),
                galvo_offset_mm=tuple(float(v) for v in w["galvo_mm"][i]),
                ref_arm_mm=float(w["stage_mm"][i]),
                apex_mm=tuple(float(v) for v in w["apex_mm"][i]),
            )
        )
    return rec


def synthesize(cfg: Config, w: dict[str, np.ndarray], t_start_s: float, seed: int
               ) -> dict[str, Any]:
    """The volume acquired from `t_start_s`: its subsampled data, MIP and image metrics."""
    oc, e = cfg.oct, cfg.experiments
    rec = _recorder(w)
    digitizer = SimDigitizer(oc, rec, RigOptics.from_config(cfg), seed=seed)
    stride = e.oct_bscan_stride
    nb = cfg.scan.bscans_per_volume // stride
    pattern = scan_patterns.raster(oc, ascans=e.oct_ascans, bscans=nb)
    proc = Processor(oc)
    data = np.zeros((nb, e.oct_ascans, oc.depth_pixels), np.uint8)
    for b in range(nb):
        t_b = t_start_s + (b * stride) * cfg.scan.bscan_s
        raw = digitizer.read(pattern, b, t_b)
        proc.bscan(raw.data, out=data[b])
    mip = data.max(axis=2)
    m = volume_metrics(data, mip, oc, proc.pixel_mm, pattern.extent_mm)
    target = cfg.sim.scanner.apex_target_depth_mm
    metrics = {
        "apex_found": bool(m.apex.found),
        "apex_depth_mm": rounded(m.apex.depth_mm),
        "apex_axial_error_um": rounded((m.apex.depth_mm - target) * 1e3, 1),
        "apex_lateral_mm": [rounded(v) for v in m.apex.lateral_mm],
        "pupil_found": bool(m.pupil.found),
        "pupil_centre_mm": [rounded(v) for v in m.pupil.centre_mm],
        "pupil_offset_um": rounded(float(np.hypot(*m.pupil.centre_mm)) * 1e3, 1),
        "brightness_u8": rounded(m.brightness_u8, 2),
        "raster": f"{nb} x {e.oct_ascans} of 512 x 512",
    }
    return {"metrics": metrics, "mip": mip, "digitizer": digitizer, "proc": proc,
            "t_start_s": t_start_s}


def middle_bscan(cfg: Config, volume: dict[str, Any]) -> NDArray[np.uint8]:
    """The volume's middle B-scan at the full 512 A-scans, at its time slot."""
    oc = cfg.oct
    pattern = scan_patterns.raster(oc)
    mid = pattern.bscans // 2
    raw = volume["digitizer"].read(pattern, mid, volume["t_start_s"] + mid * cfg.scan.bscan_s)
    return volume["proc"].bscan(raw.data)


def save_pngs(cfg: Config, volume: dict[str, Any], out_dir: Path, stem: str) -> list[str]:
    """The MIP and the middle B-scan as the paper's Figs. 9–11 show them, with mm axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    oc = cfg.oct
    w, h = oc.scan_width_mm, oc.scan_height_mm
    panels = [
        ("mip", volume["mip"], (-w / 2, w / 2, h / 2, -h / 2), "z (mm)", "en-face MIP", (4.2, 4.2)),
        ("bscan", middle_bscan(cfg, volume).T,  # depth × lateral
         (-w / 2, w / 2, oc.depth_window_mm, 0), "depth (mm)", "middle B-scan", (6.0, 4.2)),
    ]
    names = []
    for suffix, image, extent, ylabel, title, size in panels:
        fig, ax = plt.subplots(figsize=size)
        ax.imshow(image, cmap="gray", extent=extent, aspect="equal")
        ax.set_xlabel("y (mm)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        fig.tight_layout()
        p = out_dir / f"{stem}_{suffix}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        names.append(p.name)
    return names
