"""`octbot replay FILE --rerun`: the recorded controller inputs through a fresh controller.

The recording holds, for every step of the control loop, the `ControlInput` the step consumed
(robot feedback, the trackers' estimates with their sequence numbers, the operator's inputs, the
loop's lateness), the output it computed and the status it published, and, between steps, the
operator's clear-fault (record/recorder.py). The controller is a pure function of that sequence
(control/controller.py: no I/O, no clock, no randomness), so feeding the same inputs in the same
order to a controller built from the recorded config gives the same outputs, number for number
(JSON keeps a float's repr): any difference is a change of the controller's code or config. The
first one is reported — step, time, field, recorded and re-run values.

With `--config`, another controller runs on the recorded inputs and the differences of its
commands are summarised instead (how many steps differ, by how much at most, where first).

What remains: the trackers. Their inputs (the camera frames) are recorded decimated and lossy
(record.*_camera_every, JPEG), so the trackers are not re-run here; their recorded estimates are
the controller's inputs. A full tracker re-run needs every frame recorded losslessly.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from octbot.config import Config, from_dict
from octbot.control.controller import ControlInput, Controller
from octbot.control.safety import SafetySupervisor
from octbot.record.reader import Recording
from octbot.record.schema import jsonable
from octbot.state import ApexMeasurement, EyeEstimate, PupilEstimate, RobotFeedback


def _vec(v: Any) -> np.ndarray | None:
    return None if v is None else np.array([float(x) for x in v], dtype=np.float64)


def control_input(d: dict[str, Any]) -> ControlInput:
    """A recorded ControlInput (schema.jsonable's form) as the object the loop built."""
    r = d["robot"]
    robot = None if r is None else RobotFeedback(float(r["t_s"]), _vec(r["position_mm"]),  # type: ignore[arg-type]
                                                 _vec(r["velocity_mm_s"]))  # type: ignore[arg-type]
    eyes: list[tuple[int, EyeEstimate] | None] = []
    for item in d["eye"]:
        if item is None:
            eyes.append(None)
            continue
        seq, e = item
        eyes.append((int(seq), EyeEstimate(float(e["t_s"]), e["camera"], _vec(e["left_mm"]),
                                           _vec(e["right_mm"]))))
    p = d["pupil"]
    pupil = None if p is None else (int(p[0]), PupilEstimate(
        float(p[1]["t_s"]), bool(p[1]["found"]), _vec(p[1]["position_mm"])))  # type: ignore[arg-type]
    a = d.get("apex")  # the OCT's axial measurement (mode predictive; absent in older files)
    # its nan fields were written as strings (JSON has no nan): float() reads them back
    apex = None if a is None else (int(a[0]), ApexMeasurement(
        float(a[1]["t_s"]), bool(a[1]["found"]), float(a[1]["distance_mm"]),
        float(a[1]["depth_mm"]), float(a[1]["stage_mm"]), float(a[1]["stage_span_mm"])))
    return ControlInput(t_s=float(d["t_s"]), robot=robot, eye=tuple(eyes), pupil=pupil,
                        armed=bool(d["armed"]), mode=d["mode"], fault=d["fault"],
                        loop_late_s=float(d["loop_late_s"]), apex=apex)


def _first_difference(a: Any, b: Any, path: str = "") -> tuple[str, Any, Any] | None:
    """Where two JSON values first differ (a field path), or None when they are equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _first_difference(x, y, f"{path}[{i}]")
            if d is not None:
                return d
        return None
    same = a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a)
                      and math.isnan(b))
    return None if same else (path or "<value>", a, b)


@dataclass
class RerunResult:
    messages_compared: int = 0
    mismatches: int = 0
    first: dict[str, Any] | None = None  # where the first mismatch is
    other_config: bool = False
    warnings: list[str] = field(default_factory=list)
    max_robot_diff_mm: float = 0.0
    max_galvo_diff_mm: float = 0.0
    max_stage_diff_mm: float = 0.0

    def summary(self) -> dict[str, Any]:
        return {"messages_compared": self.messages_compared, "mismatches": self.mismatches}

    def report(self) -> list[str]:
        lines = list(self.warnings)
        what = "commands differ" if self.other_config else "mismatches"
        lines.append(f"re-run: {self.messages_compared} steps compared, {self.mismatches} {what}")
        if self.first is not None:
            f = self.first
            lines.append(f"first difference at step {f['k']} (t={f['t_s']:.6f} s): {f['field']}: "
                         f"recorded {f['recorded']!r}, re-run {f['rerun']!r}")
        if self.other_config:
            lines.append(f"largest command difference: robot {self.max_robot_diff_mm:.6g} mm, "
                         f"galvo {self.max_galvo_diff_mm:.6g} mm, stage "
                         f"{self.max_stage_diff_mm:.6g} mm")
        return lines


def _commands_diff(rec: dict[str, Any] | None, new: dict[str, Any] | None,
                   res: RerunResult) -> None:
    if rec is None or new is None:
        return
    a, b = rec["command"], new["command"]
    res.max_robot_diff_mm = max(res.max_robot_diff_mm, max(
        abs(float(x) - float(y)) for x, y in zip(a["robot_mm"], b["robot_mm"], strict=True)))
    res.max_galvo_diff_mm = max(res.max_galvo_diff_mm, max(
        abs(float(x) - float(y)) for x, y in zip(a["galvo_mm"], b["galvo_mm"], strict=True)))
    res.max_stage_diff_mm = max(res.max_stage_diff_mm,
                                abs(float(a["stage_mm"]) - float(b["stage_mm"])))


def rerun(rec: Recording, cfg: Config | None = None) -> RerunResult:
    """Re-run the recorded steps; `cfg` None: under the recorded config (identical expected)."""
    res = RerunResult(other_config=cfg is not None)
    if cfg is None:
        cfg = from_dict(rec.config, f"{rec.path} (recorded config)")
    cycles = rec.metadata["octbot"].get("loop_cycles_at_start", "0")
    if cycles != "0":
        res.warnings.append(f"the recording started after {cycles} loop cycles: the controller's "
                            "state then is not in it, so the re-run may differ at first")
    if rec.truncated:
        res.warnings.append("the file ends before its summary (a crash): re-running what it has")
    controller = Controller(cfg, SafetySupervisor(cfg))
    for m in rec.messages:
        if m.topic == "/control/event":
            if m.message["what"] == "clear-fault":
                with contextlib.suppress(ValueError):
                    controller.clear_fault()
            continue
        if m.topic != "/control/step":
            continue
        step = m.message
        inp = control_input(step["input"])
        held = False
        try:
            out = controller.run_step(inp)
        except Exception as exc:  # as the loop does: hold the last safe command
            held = True
            out = controller.hold(inp.t_s, inp.fault or
                                  f"controller step failed: {type(exc).__name__}: {exc}", inp.mode)
        got: dict[str, Any] = {"output": None if out is None else jsonable(out), "held": held}
        want: dict[str, Any] = {"output": step["output"], "held": step["held"]}
        status = step.get("status")
        if status is not None and out is not None:
            got["interventions"] = controller.supervisor.interventions
            got["planner_errors"] = controller.planner_errors
            want["interventions"] = status["interventions"]
            want["planner_errors"] = status["planner_errors"]
        res.messages_compared += 1
        if res.other_config:
            _commands_diff(step["output"], got["output"], res)
            want = {"command": (want["output"] or {}).get("command")}
            got = {"command": (got["output"] or {}).get("command")}
        diff = _first_difference(want, got)
        if diff is not None:
            res.mismatches += 1
            if res.first is None:
                res.first = {"k": step["k"], "t_s": inp.t_s, "field": diff[0],
                             "recorded": diff[1], "rerun": diff[2]}
    return res
