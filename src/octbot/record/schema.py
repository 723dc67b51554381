"""What a recording holds: its topics, their schemas and encodings, and the schema version.

Every file carries `SCHEMA_VERSION` in its `octbot` metadata record and in every channel's
metadata (`octbot.schema_version`): a reader compares it before it decodes anything
(reader.py). State and control messages are JSON with a JSON Schema (`jsonschema` encoding, so
Foxglove and `mcap cat --json` show their fields); images and the scanner's pose use Foxglove's
well-known schemas (`foxglove.CompressedImage`, `foxglove.FrameTransform`) in their JSON form, so
Foxglove shows the cameras, the B-scans and the 3D rig without configuration.

Messages are built from the typed samples (state.py) by `jsonable`: dataclasses become objects,
numpy arrays lists of floats (Python's float repr round-trips exactly, so a re-run compares the
very numbers the loop saw).
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# 1: the first format (issue 13). A change to a topic's fields that a reader of the old version
# would misread bumps it, with a migration in reader.MIGRATIONS where one is possible.
SCHEMA_VERSION = 1
PROFILE = "octbot"

_NUM = {"type": "number"}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_OPT_VEC3 = {"anyOf": [_VEC3, {"type": "null"}]}
_OPT_STR = {"type": ["string", "null"]}
_T = {"t_s": {**_NUM, "description": "daemon clock, s"}}


def _obj(props: dict[str, Any], title: str) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


@dataclass(frozen=True)
class Topic:
    name: str
    schema: str  # the schema's name (Foxglove's for the well-known ones)
    group: str  # the issue's groups: robot, aiming, tracking, control, health, setup, images, oct
    json_schema: dict[str, Any]
    image: bool = False  # an image stream: decimated or dropped when the writer falls behind


_ROBOT = _obj({**_T, "seq": _NUM, "t_received_s": _NUM, "position_mm": _VEC3,
               "velocity_mm_s": _VEC3}, "octbot.RobotFeedback")
_EYE = _obj({**_T, "seq": _NUM, "camera": {"type": "string"}, "left_mm": _OPT_VEC3,
             "right_mm": _OPT_VEC3}, "octbot.EyeEstimate")
_PUPIL = _obj({**_T, "seq": _NUM, "found": {"type": "boolean"}, "position_mm": _VEC3},
              "octbot.PupilEstimate")
_STEP = _obj({
    "k": {**_NUM, "description": "the loop's step number in this recording"},
    "input": {"type": "object", "description": "the ControlInput the step consumed"},
    "output": {"type": ["object", "null"], "description": "its ControlOutput (null: none)"},
    "held": {"type": "boolean", "description": "the step raised; the output is the held command"},
    "status": {"type": ["object", "null"],
               "description": "the published ControlStatus' counters (the rest is the output's)"},
}, "octbot.ControlStep")
_AIM = _obj({**_T, "galvo_mm": {"type": "array", "items": _NUM}, "stage_mm": _NUM},
            "octbot.AimingCommand")
_GALVO = _obj({**_T, "seq": _NUM, "offset_mm": {"type": "array", "items": _NUM}},
              "octbot.GalvoState")
_STAGE = _obj({**_T, "seq": _NUM, "position_mm": _NUM}, "octbot.StageState")
_TRANSITION = _obj({**_T, "from": _OPT_STR, "to": {"type": "string"}, "mode": {"type": "string"},
                    "armed": {"type": "boolean"}}, "octbot.ModeTransition")
_INTERVENTION = _obj({**_T, "what": {"type": "string"}, "count": _NUM},
                     "octbot.SafetyIntervention")
_PLANNER = _obj({**_T, "planner_errors": _NUM, "hold": _OPT_STR}, "octbot.PlannerFallback")
_EVENT = _obj({**_T, "what": {"type": "string"}}, "octbot.ControlEvent")
_HEALTH = _obj({**_T, "devices": {"type": "object"}, "faults": {"type": "array"}},
               "octbot.DeviceHealth")
_FAULT = _obj({**_T, "message": {"type": "string"}}, "octbot.Fault")
_COMMAND = _obj({**_T, "name": {"type": "string"}, "value": _OPT_STR,
                 "source": {"type": "string", "description": "who: cli, console IP and token"},
                 "error": _OPT_STR}, "octbot.OperatorCommand")
_RECORDER = _obj({**_T, "messages": _NUM, "bytes": _NUM, "dropped": {"type": "object"},
                  "error": _OPT_STR}, "octbot.RecorderStatus")
_CONFIG = _obj({"config": {"type": "object"}, "source": {"type": "string"}}, "octbot.Config")
_BSCAN_INFO = _obj({**_T, "seq": _NUM, "kind": {"type": "string"}, "index": _NUM,
                    "rows": _NUM, "cols": _NUM, "width_mm": _NUM, "depth_mm": _NUM,
                    "db_range": {"type": "array"}}, "octbot.BScanInfo")
_VOLUME_INFO = _obj({**_T, "seq": _NUM, "width_mm": _NUM, "height_mm": _NUM, "depth_mm": _NUM,
                     "metrics": {"type": "object"}}, "octbot.VolumeInfo")

_TIME = _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer"}}, "time")
# Foxglove's well-known schemas, as their JSON Schema (docs.foxglove.dev, "Message schemas")
COMPRESSED_IMAGE = _obj({
    "timestamp": _TIME, "frame_id": {"type": "string"},
    "data": {"type": "string", "contentEncoding": "base64"},
    "format": {"type": "string", "description": "jpeg, png, ..."},
}, "foxglove.CompressedImage")
_XYZ = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, "foxglove.Vector3")
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, "foxglove.Quaternion")
FRAME_TRANSFORM = _obj({
    "timestamp": _TIME, "parent_frame_id": {"type": "string"},
    "child_frame_id": {"type": "string"}, "translation": _XYZ, "rotation": _QUAT,
}, "foxglove.FrameTransform")

TOPICS: dict[str, Topic] = {t.name: t for t in [
    Topic("/setup/config", "octbot.Config", "setup", _CONFIG),
    Topic("/robot/feedback", "octbot.RobotFeedback", "robot", _ROBOT),
    Topic("/control/step", "octbot.ControlStep", "control", _STEP),
    Topic("/control/event", "octbot.ControlEvent", "control", _EVENT),
    Topic("/control/transition", "octbot.ModeTransition", "control", _TRANSITION),
    Topic("/control/safety", "octbot.SafetyIntervention", "control", _INTERVENTION),
    Topic("/control/planner", "octbot.PlannerFallback", "control", _PLANNER),
    Topic("/aiming/command", "octbot.AimingCommand", "aiming", _AIM),
    Topic("/aiming/galvo", "octbot.GalvoState", "aiming", _GALVO),
    Topic("/aiming/stage", "octbot.StageState", "aiming", _STAGE),
    Topic("/tracking/eye_left", "octbot.EyeEstimate", "tracking", _EYE),
    Topic("/tracking/eye_right", "octbot.EyeEstimate", "tracking", _EYE),
    Topic("/tracking/pupil", "octbot.PupilEstimate", "tracking", _PUPIL),
    Topic("/health/devices", "octbot.DeviceHealth", "health", _HEALTH),
    Topic("/health/fault", "octbot.Fault", "health", _FAULT),
    Topic("/health/command", "octbot.OperatorCommand", "health", _COMMAND),
    Topic("/health/recorder", "octbot.RecorderStatus", "health", _RECORDER),
    Topic("/tf", "foxglove.FrameTransform", "robot", FRAME_TRANSFORM),
    Topic("/oct/bscan", "foxglove.CompressedImage", "oct", COMPRESSED_IMAGE, image=True),
    Topic("/oct/bscan_info", "octbot.BScanInfo", "oct", _BSCAN_INFO, image=True),
    Topic("/oct/mip", "foxglove.CompressedImage", "oct", COMPRESSED_IMAGE, image=True),
    Topic("/oct/volume_bscan", "foxglove.CompressedImage", "oct", COMPRESSED_IMAGE, image=True),
    Topic("/oct/volume_info", "octbot.VolumeInfo", "oct", _VOLUME_INFO, image=True),
]}


def camera_topic(camera: str, what: str) -> Topic:
    """A camera's image stream ("color", "depth", "grey"): declared when the camera is known."""
    return Topic(f"/camera/{camera}/{what}", "foxglove.CompressedImage", "images",
                 COMPRESSED_IMAGE, image=True)


_ATOMS = (str, int, bool, type(None))
_FIELDS: dict[type, tuple[str, ...]] = {}  # a dataclass's public field names, looked up once


def _fields(cls: type) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        names = tuple(f.name for f in dataclasses.fields(cls) if not f.name.startswith("_"))
        _FIELDS[cls] = names
    return names


def _float(f: float) -> float | str:
    return f if math.isfinite(f) else repr(f)


def jsonable(obj: Any) -> Any:
    """A typed sample as JSON values: dataclasses as objects (fields in order), arrays as lists,
    enums by value, non-finite floats as strings (JSON has none). On the writer's thread for
    every message: the common types first (profiled: it was most of the writer's time)."""
    t = type(obj)
    if t in _ATOMS:
        return obj
    if t is float:
        return obj if math.isfinite(obj) else repr(obj)
    if t is np.ndarray:
        if obj.dtype.kind == "f" and obj.ndim == 1:
            return [v if math.isfinite(v) else repr(v) for v in obj.tolist()]
        return jsonable(obj.tolist())
    if t is tuple or t is list:
        return [jsonable(v) for v in obj]
    if t is dict:
        return {str(k): jsonable(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {name: jsonable(getattr(obj, name)) for name in _fields(t)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (np.floating, float)):
        return _float(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    return obj


def encode(message: dict[str, Any]) -> bytes:
    """The message as JSON. An image's `data` arrives already base64'd as bytes (`b64`) and is
    spliced in, not passed through `json.dumps`: escaping-checking a 0.8 MB string held the GIL
    for 2.7 ms on this VM (a depth frame), most of a 4 ms control period; base64 needs no
    escaping."""
    data = message.get("data")
    if isinstance(data, bytes):
        head = {k: v for k, v in message.items() if k != "data"}
        text = json.dumps(head, separators=(",", ":"), allow_nan=False).encode()
        return text[:-1] + (b',"data":"' if head else b'"data":"') + data + b'"}'
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


# 48 KiB of input per call (a multiple of 3, so the pieces join without padding): ≈0.06 ms of
# GIL each here, where one call on a 570 KB depth PNG held it for 0.9 ms
B64_SLICE = 3 * 16384


def b64(data: bytes) -> bytes:
    """base64 of `data` in slices, so the writer thread lets the control loop's thread take the
    GIL between them (the switch interval is 0.5 ms: cli.py)."""
    view = memoryview(data)
    return b"".join(base64.b64encode(view[i: i + B64_SLICE])
                    for i in range(0, len(view), B64_SLICE))


def decode(data: bytes) -> Any:
    return json.loads(data)


def number(v: Any) -> float:
    """A float written by `jsonable` (a string for nan/inf) as a float again."""
    return float(v)


def stamp(t_s: float) -> dict[str, int]:
    ns = time_ns(t_s)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def time_ns(t_s: float) -> int:
    """A daemon-clock time as MCAP's log time (ns; never negative)."""
    return max(0, round(t_s * 1e9))


def compressed_image(t_s: float, frame_id: str, fmt: str, data: bytes) -> dict[str, Any]:
    return {"timestamp": stamp(t_s), "frame_id": frame_id, "data": b64(data), "format": fmt}


def image_bytes(message: dict[str, Any]) -> bytes:
    return base64.b64decode(message["data"])
