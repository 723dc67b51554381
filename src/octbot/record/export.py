"""`octbot export FILE --volumes DIR`: a recording's OCT volumes as NumPy arrays with a JSON
sidecar giving their voxel sizes.

A volume is the run of raster B-scans the engine published while acquiring it (`/oct/bscan_info`
kind "raster", index rising from 0), stacked slow axis × depth × fast axis as displayed (uint8,
log magnitude over the sidecar's `db_range`), paired with the volume's `/oct/volume_info` (its
extent) and MIP. Voxel size: depth window / rows, scan width / columns, scan height / B-scans.
B-scans the recorder dropped (a full image queue, counted in `/health/recorder`) leave their
slices zero and are listed in the sidecar (`missing`).

NumPy + JSON needs no library beyond numpy and reads anywhere; NIfTI (nibabel) is not added: the
sidecar carries what a NIfTI header would (voxel sizes, axes) and a viewer that needs NIfTI can
be fed from the .npy in two lines.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from octbot.record.reader import Recording
from octbot.record.schema import image_bytes


def decode_image(message: dict[str, Any]) -> np.ndarray:
    buf = np.frombuffer(image_bytes(message), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("an image in the recording could not be decoded")
    return img


def volumes(rec: Recording) -> list[dict[str, Any]]:
    """The volumes of a recording: each {"bscans": {index: image}, "info": …, "mip": …}."""
    runs: list[dict[str, Any]] = []
    pending: dict[str, Any] | None = None
    infos: list[dict[str, Any]] = []
    mips: list[tuple[float, np.ndarray]] = []
    last_index = -1
    for m in rec.messages:
        if m.topic == "/oct/bscan":
            pending = m.message
        elif m.topic == "/oct/bscan_info" and pending is not None:
            info = m.message
            if info["kind"] == "raster":
                if info["index"] <= last_index or not runs:
                    runs.append({"bscans": {}, "first": info, "info": None, "mip": None})
                runs[-1]["bscans"][int(info["index"])] = decode_image(pending)
                last_index = int(info["index"])
            pending = None
        elif m.topic == "/oct/volume_info":
            infos.append(m.message)
        elif m.topic == "/oct/mip":
            mips.append((m.t_s, decode_image(m.message)))
    for run in runs:
        t0 = float(run["first"]["t_s"])
        if infos:
            run["info"] = min(infos, key=lambda i: abs(float(i["t_s"]) - t0))
        if mips:
            run["mip"] = min(mips, key=lambda x: abs(x[0] - t0))[1]
    return runs


def export_volumes(rec: Recording, folder: Path) -> list[Path]:
    """Write `volume-NNN.npy` (+ `.json`, + `-mip.npy`) per volume; returns the .npy paths."""
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for n, run in enumerate(volumes(rec)):
        scans = run["bscans"]
        count = max(scans) + 1
        rows, cols = next(iter(scans.values())).shape[:2]
        vol = np.zeros((count, rows, cols), dtype=np.uint8)
        for i, img in scans.items():
            vol[i] = img
        first, info = run["first"], run["info"]
        height_mm = float(info["height_mm"]) if info is not None else float("nan")
        sidecar = {
            "axes": ["slow (z, B-scan)", "depth (x, from the top of the OCT window)",
                     "fast (y, lateral)"],
            "shape": list(vol.shape),
            "voxel_mm": [height_mm / count, float(first["depth_mm"]) / rows,
                         float(first["width_mm"]) / cols],
            "extent_mm": [height_mm, float(first["depth_mm"]), float(first["width_mm"])],
            "dtype": "uint8", "db_range": first["db_range"],
            "t_s": float(first["t_s"]),
            "missing": sorted(set(range(count)) - set(scans)),
            "metrics": None if info is None else info["metrics"],
            "source": str(rec.path), "schema_version": rec.schema_version,
        }
        path = folder / f"volume-{n:03d}.npy"
        np.save(path, vol)
        path.with_suffix(".json").write_text(json.dumps(sidecar, indent=1) + "\n")
        if run["mip"] is not None:
            np.save(folder / f"volume-{n:03d}-mip.npy", run["mip"])
        written.append(path)
    return written
