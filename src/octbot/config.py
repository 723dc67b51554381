"""TOML → typed, frozen, validated configuration.

The built-in simulated rig (`configs/sim.toml`, packaged with octbot) holds every value, its unit
and its source. A user's file may hold only some keys: it is laid over the built-in one. Validation
happens once, on load: an unknown key, a wrong type or an out-of-range value is one `ConfigError`
naming the key and the file.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

Vec3 = tuple[float, float, float]
Mode = Literal["eye", "pupil", "pupil+aiming"]
MODES: tuple[str, ...] = get_args(Mode)


class ConfigError(ValueError):
    """A configuration problem, already phrased for the operator (key and file named)."""


def bounds(
    *, ge: float | None = None, gt: float | None = None, le: float | None = None
) -> dict[str, Any]:
    """Field metadata: the allowed range of a number (or of each element of a vector)."""
    return {"ge": ge, "gt": gt, "le": le}


def _f(**kw: Any) -> Any:
    return field(metadata=bounds(**kw))


# --------------------------------------------------------------------------------------- control
@dataclass(frozen=True)
class ControlConfig:
    mode: Mode
    kp: float = _f(gt=0, le=1)
    moving_average: int = _f(ge=1, le=1000)
    max_speed_mm_s: float = _f(gt=0, le=100)  # SPEC §1: never above 100 mm/s per axis
    max_accel_mm_s2: float = _f(gt=0)
    max_jerk_mm_s3: float = _f(gt=0)
    auto_arm: bool
    period_s: float = _f(gt=0, le=0.1)
    working_distance_mm: float = _f(gt=0)
    apex_to_pupil_mm: float = _f(ge=0, le=10)
    target_eye: Literal["left", "right"]
    eye_lost_after_s: float = _f(gt=0)
    pupil_lost_after_s: float = _f(gt=0)
    robot_stale_after_s: float = _f(gt=0)
    pupil_near_mm: float = _f(gt=0)
    recovery_mm: Vec3
    stage_neutral_mm: float = _f(ge=0)
    aiming_latency_compensation: bool
    aligned_tolerance_mm: float = _f(gt=0)
    aligned_axial_tolerance_mm: float = _f(gt=0)
    aligned_hold_s: float = _f(ge=0)


@dataclass(frozen=True)
class SafetyConfig:
    workspace_min_mm: Vec3
    workspace_max_mm: Vec3
    standoff_margin_mm: float = _f(ge=0)
    galvo_range_mm: float = _f(gt=0)
    stage_min_mm: float
    stage_max_mm: float


# ------------------------------------------------------------------------------------------- sim
@dataclass(frozen=True)
class HeadConfig:
    position_mm: Vec3
    ipd_mm: float = _f(gt=0, le=100)
    apex_to_pupil_mm: float = _f(ge=0, le=10)


@dataclass(frozen=True)
class MotionConfig:
    profile: Literal["stationary", "step", "pursuit", "physiologic", "csv"]
    step_mm: float
    step_axis: Literal["x", "y", "z"]
    step_time_s: float = _f(ge=0)
    pursuit_velocity_mm_s: float = _f(ge=0)
    pursuit_distance_mm: float = _f(ge=0)
    pursuit_direction: Vec3
    pursuit_start_s: float = _f(ge=0)
    csv_path: str
    tremor_hz: float = _f(ge=0)
    tremor_um: float = _f(ge=0)
    pulse_hz: float = _f(ge=0)
    pulse_um: float = _f(ge=0)
    respiration_hz: float = _f(ge=0)
    respiration_mm: float = _f(ge=0)
    sway_hz: float = _f(ge=0)
    sway_mm: float = _f(ge=0)


@dataclass(frozen=True)
class RobotSimConfig:
    rate_hz: float = _f(gt=0)
    lag_ms: float = _f(ge=0, le=1000)
    servo_tau_ms: float = _f(ge=0)
    repeatability_um: float = _f(ge=0)
    repeatability_tau_ms: float = _f(gt=0)


@dataclass(frozen=True)
class GalvoSimConfig:
    range_mm: float = _f(gt=0)
    tau_ms: float = _f(ge=0)


@dataclass(frozen=True)
class RefArmSimConfig:
    travel_mm: float = _f(gt=0)
    max_speed_mm_s: float = _f(gt=0)
    max_accel_mm_s2: float = _f(gt=0)
    command_latency_ms: float = _f(ge=0)
    update_hz: float = _f(gt=0)


@dataclass(frozen=True)
class ScannerConfig:
    working_distance_mm: float = _f(gt=0)
    depth_window_mm: float = _f(gt=0)
    apex_target_depth_mm: float = _f(ge=0)


@dataclass(frozen=True)
class EyeCameraPose:
    position_mm: Vec3
    look_at_mm: Vec3


@dataclass(frozen=True)
class EyeCameraConfig:
    fps: float = _f(gt=0, le=1000)
    latency_ms: float = _f(ge=0)
    hfov_deg: float = _f(gt=0, le=180)
    vfov_deg: float = _f(gt=0, le=180)
    min_depth_mm: float = _f(ge=0)
    max_depth_mm: float = _f(gt=0)
    left: EyeCameraPose
    right: EyeCameraPose
    lateral_precision_um: float = _f(ge=0)
    axial_precision_um: float = _f(ge=0)
    lateral_bias_um: float = _f(ge=0)
    axial_bias_um: float = _f(ge=0)
    bias_length_mm: float = _f(gt=0)


@dataclass(frozen=True)
class PupilCameraConfig:
    inline_fps: float = _f(gt=0, le=10000)
    offset_fps: float = _f(gt=0, le=10000)
    inline_latency_ms: float = _f(ge=0)
    offset_latency_ms: float = _f(ge=0)
    half_field_y_mm: float = _f(gt=0)
    half_field_z_mm: float = _f(gt=0)
    axial_range_mm: float = _f(gt=0)
    lateral_precision_um: float = _f(ge=0)
    axial_precision_um: float = _f(ge=0)
    lateral_bias_um: float = _f(ge=0)
    axial_bias_um: float = _f(ge=0)
    bias_length_mm: float = _f(gt=0)


@dataclass(frozen=True)
class ImageSimConfig:
    """The image-level simulation (`sim.sensors = "image"`): rendered cameras and image trackers
    (values, units and sources in `[sim.image]` of sim.toml)."""

    eye_width_px: int = _f(ge=0)
    eye_height_px: int = _f(ge=0)
    depth_baseline_mm: float = _f(ge=0)
    depth_subpixel: float = _f(ge=0)
    depth_noise_cell_px: int = _f(ge=0)
    depth_unit_mm: float = _f(ge=0)
    ir_noise_dn: float = _f(ge=0)
    ir_blur_px: float = _f(ge=0)
    ir_gain: float = _f(ge=0)
    wall_x_mm: float = _f(ge=0)
    face_half_width_mm: float = _f(ge=0)
    face_half_height_mm: float = _f(ge=0)
    scanner_box_min_mm: Vec3
    scanner_box_max_mm: Vec3
    aruco_dictionary: str
    aruco_id: int = _f(ge=0)
    aruco_size_mm: float = _f(ge=0)
    inline_width_px: int = _f(ge=0)
    inline_height_px: int = _f(ge=0)
    inline_aperture_mm: float = _f(ge=0)
    offset_width_px: int = _f(ge=0)
    offset_height_px: int = _f(ge=0)
    offset_pixel_um: float = _f(ge=0)
    offset_focal_mm: float = _f(ge=0)
    offset_aperture_mm: float = _f(ge=0)
    offset_position_mm: Vec3
    full_well_e: float = _f(ge=0)
    read_noise_e: float = _f(ge=0)
    exposure: float = _f(ge=0)
    pupil_radius_mm: float = _f(ge=0)
    iris_radius_mm: float = _f(ge=0)
    cornea_radius_mm: float = _f(ge=0)
    rotation_centre_mm: float = _f(ge=0)
    fissure_half_width_mm: float = _f(ge=0)
    fissure_half_height_mm: float = _f(ge=0)
    ring_light_radius_mm: float = _f(ge=0)
    ring_light_leds: int = _f(ge=0)
    blink_interval_s: float = _f(ge=0)
    blink_duration_s: float = _f(ge=0)
    pupil_far_mm: float = _f(ge=0)


@dataclass(frozen=True)
class SimConfig:
    seed: int = _f(ge=0)
    sensors: Literal["measurement", "image"]
    head: HeadConfig
    motion: MotionConfig
    robot: RobotSimConfig
    galvo: GalvoSimConfig
    ref_arm: RefArmSimConfig
    scanner: ScannerConfig
    eye_camera: EyeCameraConfig
    pupil_camera: PupilCameraConfig
    image: ImageSimConfig


# -------------------------------------------------------------------------------- scan / scoring
@dataclass(frozen=True)
class ScanConfig:
    bscan_s: float = _f(gt=0)
    bscans_per_volume: int = _f(ge=1)
    lateral_resolution_um: float = _f(gt=0)


@dataclass(frozen=True)
class ExperimentsConfig:
    sample_hz: float = _f(gt=0)
    warmup_max_s: float = _f(gt=0)
    step_mm: float
    step_axis: Literal["y", "z"]
    step_settle_s: float = _f(gt=0)
    step_observe_s: float = _f(gt=0)
    pursuit_velocities_mm_s: tuple[float, ...]
    pursuit_distance_mm: float = _f(gt=0)
    pursuit_direction: Vec3
    pursuit_start_offset_mm: Vec3
    alignment_offsets_mm: tuple[float, ...]
    alignment_axis: Literal["y", "z"]
    alignment_timeout_s: float = _f(gt=0)
    physiologic_volumes: int = _f(ge=1)


@dataclass(frozen=True)
class DaemonConfig:
    status_period_s: float = _f(gt=0)
    host: str
    port: int = _f(ge=1, le=65535)


@dataclass(frozen=True)
class Config:
    control: ControlConfig
    safety: SafetyConfig
    sim: SimConfig
    scan: ScanConfig
    experiments: ExperimentsConfig
    daemon: DaemonConfig
    source: str = field(default="<built-in>", compare=False)

    @property
    def min_standoff_mm(self) -> float:
        """The closest the objective may come to the eye: working distance minus the margin."""
        return self.control.working_distance_mm - self.safety.standoff_margin_mm


# ------------------------------------------------------------------------------------ the loader
def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def builtin_toml() -> dict[str, Any]:
    text = resources.files("octbot").joinpath("configs/sim.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def _check_keys(cls: type, data: dict[str, Any], prefix: str, source: str) -> None:
    """Reject keys the schema does not know, before merging, so the error names the user's file."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{source}: unknown key '{dotted}'")
        if dataclasses.is_dataclass(hints[key]):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: '{dotted}' must be a table")
            _check_keys(hints[key], value, dotted + ".", source)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _number(value: Any, dotted: str, source: str, *, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"{source}: '{dotted}' must be {kind}, got {value!r}")
    if integer and not isinstance(value, int):
        raise ConfigError(f"{source}: '{dotted}' must be an integer, got {value!r}")
    if value != value or value in (float("inf"), float("-inf")):
        raise ConfigError(f"{source}: '{dotted}' must be finite, got {value!r}")
    return value if integer else float(value)


def _check_range(value: float, meta: Any, dotted: str, source: str) -> None:
    ge, gt, le = meta.get("ge"), meta.get("gt"), meta.get("le")
    if ge is not None and value < ge:
        raise ConfigError(f"{source}: '{dotted}' = {value} is below its minimum {ge}")
    if gt is not None and value <= gt:
        raise ConfigError(f"{source}: '{dotted}' = {value} must be greater than {gt}")
    if le is not None and value > le:
        raise ConfigError(f"{source}: '{dotted}' = {value} is above its maximum {le}")


def _convert(tp: Any, value: Any, meta: Any, dotted: str, source: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{dotted}' must be a table")
        return _build(tp, value, dotted + ".", source)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            allowed = ", ".join(repr(c) for c in choices)
            raise ConfigError(f"{source}: '{dotted}' must be one of {allowed}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{dotted}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{dotted}' must be a string, got {value!r}")
        return value
    if tp in (int, float):
        number = _number(value, dotted, source, integer=tp is int)
        _check_range(number, meta, dotted, source)
        return number
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}: '{dotted}' must be an array, got {value!r}")
        variadic = len(args) == 2 and args[1] is Ellipsis
        if not variadic and len(value) != len(args):
            raise ConfigError(f"{source}: '{dotted}' must have {len(args)} elements")
        elem = args[0]
        out = tuple(_number(v, dotted, source, integer=elem is int) for v in value)
        for v in out:
            _check_range(v, meta, dotted, source)
        return out
    if isinstance(tp, types.UnionType):  # pragma: no cover - no unions in the schema today
        raise TypeError(f"unsupported config type {tp}")
    raise TypeError(f"unsupported config type {tp}")  # pragma: no cover


def _build(cls: type, data: dict[str, Any], prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name == "source":
            continue
        dotted = f"{prefix}{f.name}"
        if f.name not in data:
            raise ConfigError(f"{source}: missing key '{dotted}'")
        kwargs[f.name] = _convert(hints[f.name], data[f.name], f.metadata, dotted, source)
    return cls(**kwargs)


def _check_consistency(cfg: Config, source: str) -> None:
    lo, hi = cfg.safety.workspace_min_mm, cfg.safety.workspace_max_mm
    for axis, a, b in zip("xyz", lo, hi, strict=True):
        if a >= b:
            raise ConfigError(
                f"{source}: 'safety.workspace_min_mm' {axis} must be below the maximum"
            )
    for axis, r, a, b in zip("xyz", cfg.control.recovery_mm, lo, hi, strict=True):
        if not a <= r <= b:
            raise ConfigError(
                f"{source}: 'control.recovery_mm' {axis} = {r} is outside the workspace"
            )
    if not cfg.safety.stage_min_mm < cfg.safety.stage_max_mm:
        raise ConfigError(f"{source}: 'safety.stage_min_mm' must be below 'safety.stage_max_mm'")
    if not cfg.safety.stage_min_mm <= cfg.control.stage_neutral_mm <= cfg.safety.stage_max_mm:
        raise ConfigError(f"{source}: 'control.stage_neutral_mm' is outside the stage range")
    if cfg.min_standoff_mm <= 0:
        raise ConfigError(f"{source}: 'safety.standoff_margin_mm' leaves no stand-off")
    if cfg.sim.eye_camera.min_depth_mm >= cfg.sim.eye_camera.max_depth_mm:
        raise ConfigError(f"{source}: 'sim.eye_camera.min_depth_mm' must be below max_depth_mm")
    if not cfg.experiments.pursuit_velocities_mm_s:
        raise ConfigError(f"{source}: 'experiments.pursuit_velocities_mm_s' is empty")


def loads_check(text: str, source: str) -> Config:
    """Validate TOML text as a config file would be (before writing one)."""
    try:
        user = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    _check_keys(Config, user, "", source)
    return from_dict(_merge(builtin_toml(), user), source)


def from_dict(data: dict[str, Any], source: str = "<built-in>") -> Config:
    """Build a Config from a complete table (the built-in values with overrides laid over)."""
    cfg = _build(Config, data, "", source)
    cfg = dataclasses.replace(cfg, source=source)
    _check_consistency(cfg, source)
    return cfg


def load(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """The built-in simulated rig, with the file at `path` (if any) and `overrides` laid over it."""
    data = builtin_toml()
    source = "<built-in>"
    if path is not None:
        path = Path(path)
        user = _read_toml(path)
        source = str(path)
        _check_keys(Config, user, "", source)
        data = _merge(data, user)
    if overrides:
        _check_keys(Config, overrides, "", "<overrides>")
        data = _merge(data, overrides)
    return from_dict(data, source)


def replace(cfg: Config, **sections: dict[str, Any]) -> Config:
    """A copy of `cfg` with some keys changed, validated like a file (used by experiments)."""
    data = to_dict(cfg)
    _check_keys(Config, sections, "", "<overrides>")
    return from_dict(_merge(data, sections), cfg.source)


def to_dict(cfg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        if f.name == "source":
            continue
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out
