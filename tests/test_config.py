from __future__ import annotations

import dataclasses
import os
import random
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from octbot import config
from octbot.config import ConfigError


def test_builtin_config_has_the_spec_keys(cfg: config.Config) -> None:
    assert cfg.control.kp == 0.4
    assert cfg.control.moving_average == 15
    assert cfg.control.max_speed_mm_s == 100.0
    assert cfg.control.auto_arm is True
    assert cfg.sim.robot.lag_ms == 50.0
    assert cfg.sim.eye_camera.fps == 19.0
    assert cfg.sim.pupil_camera.inline_fps == 230.0
    assert cfg.sim.pupil_camera.offset_fps == 140.0
    assert cfg.sim.sensors == "measurement"
    assert cfg.min_standoff_mm == pytest.approx(73.0)
    # the tracker's copy of the scanner's body defaults to the box the simulator draws
    assert cfg.tracking.scanner_box_min_mm == cfg.sim.image.scanner_box_min_mm
    assert cfg.tracking.scanner_box_max_mm == cfg.sim.image.scanner_box_max_mm
    assert cfg.tracking.scanner_margin_mm == 5.0


def test_the_repo_config_file_is_the_packaged_one() -> None:
    """configs/sim.toml is the packaged sim.toml: the built-in rig but for the OCT calibration,
    which the built-in rig reads over it (configs/sim-oct-calibration.toml) and the file leaves
    at identity, as an uncalibrated rig has it."""
    repo = Path(__file__).resolve().parents[1] / "configs" / "sim.toml"
    from_file, builtin = config.load(repo), config.load()
    keys = ("klin_coeffs", "dispersion_c2_rad", "dispersion_c3_rad")
    assert (from_file.oct.klin_coeffs, from_file.oct.dispersion_c2_rad,
            from_file.oct.dispersion_c3_rad) == ((0.0, 1.0), 0.0, 0.0)
    assert builtin.oct.klin_coeffs != from_file.oct.klin_coeffs
    identity = {k: getattr(from_file.oct, k) for k in keys}
    assert dataclasses.replace(builtin, oct=dataclasses.replace(builtin.oct, **identity),
                               source=from_file.source) == from_file


def test_a_whole_copy_of_sim_toml_is_said_to_leave_the_oct_uncalibrated(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # sim.toml's own [oct] processing keys are identity; the built-in rig reads its calibration
    # over them, which a whole copy given with --config undoes: said, not refused
    repo = Path(__file__).resolve().parents[1] / "configs" / "sim.toml"
    with caplog.at_level("WARNING", logger="octbot.config"):
        cfg = config.load(repo)
    assert cfg.oct.dispersion_c2_rad == 0.0
    assert any("OCT is uncalibrated" in r.getMessage() for r in caplog.records)
    caplog.clear()
    partial = tmp_path / "p.toml"
    partial.write_text("[sim.oct_apex]\nevery_n_bscans = 2\n")
    with caplog.at_level("WARNING", logger="octbot.config"):
        cfg = config.load(partial)
        config.load()
    assert cfg.oct.dispersion_c2_rad != 0.0 and not caplog.records


def test_partial_file_overrides_only_its_keys(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[control]\nkp = 0.25\nmode = "eye"\n[sim.robot]\nlag_ms = 80\n')
    c = config.load(f)
    assert c.control.kp == 0.25 and c.control.mode == "eye"
    assert c.sim.robot.lag_ms == 80.0
    assert c.control.moving_average == 15  # untouched keys keep the built-in values
    assert c.source == str(f)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[control]\nkpp = 1\n", "unknown key 'control.kpp'"),
        ("[sim.robot]\nbogus = 1\n", "unknown key 'sim.robot.bogus'"),
        ("[control]\nkp = 'high'\n", "'control.kp' must be a number"),
        ("[control]\nauto_arm = 1\n", "'control.auto_arm' must be true or false"),
        ("[control]\nmoving_average = 1.5\n", "'control.moving_average' must be an integer"),
        ("[control]\nmax_speed_mm_s = 150\n", "'control.max_speed_mm_s' = 150.0 is above"),
        ("[control]\nkp = 0\n", "'control.kp' = 0.0 must be greater than 0"),
        ("[control]\nmode = 'fast'\n", "'control.mode' must be one of"),
        ("[control]\nrecovery_mm = [1, 2]\n", "'control.recovery_mm' must have 3 elements"),
        ("[control]\nrecovery_mm = [0, 0, 400]\n", "'control.recovery_mm' x = 0.0 is outside"),
        ("control = 3\n", "'control' must be a table"),
        (
            "[tracking]\nscanner_box_min_mm = [0, -40, -70]\n",
            "'tracking.scanner_box_min_mm' x must be below the maximum",
        ),
        ("[tracking]\nscanner_margin_mm = 80\n", "'tracking.scanner_margin_mm' = 80.0 is above"),
        ("[tracking]\nscanner_box_max_mm = [70, 40, 60]\n", "the eye would be masked"),
        ("[control\n", "not valid TOML"),
    ],
)
def test_bad_config_is_one_clear_error_naming_key_and_file(
    tmp_path: Path, text: str, message: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        config.load(f)
    assert message in str(exc.value)
    assert str(f) in str(exc.value)


def test_missing_file_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        config.load(tmp_path / "nope.toml")


def test_cli_reports_config_error_in_one_line_and_exits_non_zero(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[control]\nkp = -1\n")
    r = subprocess.run(
        [sys.executable, "-m", "octbot", "serve", "--config", str(f), "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "control.kp" in lines[0] and str(f) in lines[0]


def test_replace_validates_like_a_file(cfg: config.Config) -> None:
    assert config.replace(cfg, control={"mode": "pupil"}).control.mode == "pupil"
    with pytest.raises(ConfigError, match="unknown key 'control.nope'"):
        config.replace(cfg, control={"nope": 1})


# ------------------------------------------------------------------ bounds from physics/hardware
def _load_text(tmp_path: Path, text: str, name: str = "bad.toml") -> config.Config:
    f = tmp_path / name
    f.write_text(text)
    return config.load(f)


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [
        ("control", "max_jerk_mm_s3", "1e300"),  # Ruckig dumped on it at run time
        ("control", "max_accel_mm_s2", "1e300"),
        ("control", "max_accel_mm_s2", "10001"),
        ("control", "max_jerk_mm_s3", "1.1e6"),
        ("control", "period_s", "1e-7"),  # 20 million missed cycles a second
        ("control", "period_s", "0.2"),
        ("control", "working_distance_mm", "1e6"),
        ("control", "working_distance_mm", "10"),
        ("control", "stage_neutral_mm", "151"),
        ("control", "recovery_mm", "[1e6, 0, 400]"),
        ("safety", "galvo_range_mm", "1000"),  # SPEC §1: ±15 mm field
        ("safety", "galvo_range_mm", "15.5"),
        ("safety", "stage_max_mm", "10000"),  # Zaber A-LSQ150D: 150 mm
        ("safety", "stage_min_mm", "-1"),
        ("safety", "workspace_max_mm", "[1e6, 150, 475]"),
        ("oct", "workers", "-1"),
        ("oct", "workers", "0"),
        ("oct", "workers", "65"),
        ("oct", "queue_bscans", "-5"),
        ("oct", "queue_bscans", "0"),
        ("oct", "galvo_range_mm", "20"),
        ("oct", "galvo_limit_v", "50"),
        ("oct", "ascan_rate_hz", "1e300"),
        ("oct", "klin_coeffs", "[0, 1e9]"),
        ("oct.eye", "cornea_anterior_reflectance", "2"),
        ("sim.galvo", "range_mm", "100"),
        ("sim.ref_arm", "travel_mm", "1000"),
        ("sim.robot", "rate_hz", "1e9"),
        ("sim.motion", "pursuit_velocity_mm_s", "1e6"),
        ("sim.motion", "step_speed_mm_s", "0"),  # a stage that never arrives
        ("sim.motion", "step_speed_mm_s", "1e6"),
        ("sim.motion", "step_accel_mm_s2", "1e9"),  # a jump again, under another name
        ("experiments", "sweep_max_hz", "1000"),  # beyond half the 250 Hz EGM rate
        ("experiments", "sweep_amplitude_mm", "0"),
        ("experiments", "sweep_points", "1"),
        ("experiments", "sample_hz", "1e12"),
        ("experiments", "warmup_max_s", "1e9"),
        ("daemon", "status_period_s", "1e-9"),
    ],
)
def test_values_beyond_the_hardware_are_rejected_naming_key_and_file(
    tmp_path: Path, table: str, key: str, value: str
) -> None:
    with pytest.raises(ConfigError) as exc:
        _load_text(tmp_path, f"[{table}]\n{key} = {value}\n")
    msg = str(exc.value)
    assert f"'{table}.{key}'" in msg and str(tmp_path / "bad.toml") in msg
    assert "\n" not in msg


def test_the_hardware_limits_themselves_are_accepted(tmp_path: Path) -> None:
    c = _load_text(
        tmp_path,
        "[control]\nmax_accel_mm_s2 = 10000\nmax_jerk_mm_s3 = 1e6\nperiod_s = 0.001\n"
        "[safety]\ngalvo_range_mm = 15\nstage_min_mm = 0\nstage_max_mm = 150\n"
        "[oct]\nworkers = 64\nqueue_bscans = 1\n",
        "edge.toml",
    )
    assert c.control.max_jerk_mm_s3 == 1e6 and c.safety.stage_max_mm == 150.0
    assert c.oct.workers == 64 and c.oct.queue_bscans == 1


@pytest.mark.parametrize("cls", [config.OctConfig, config.EyeAnatomy])
def test_every_oct_number_has_bounds(cls: type) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if tp in (int, float) or typing.get_origin(tp) is tuple:
            lower = f.metadata.get("ge") is not None or f.metadata.get("gt") is not None
            assert lower and f.metadata.get("le") is not None, f.name


def test_klin_coefficients_must_be_a_polynomial(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="klin_coeffs must hold 2 to 24"):
        _load_text(tmp_path, "[oct]\nklin_coeffs = [1.0]\n")


# ------------------------------------------------------------------------------ stand-off floor
def test_builtin_stand_off_clears_the_floor(cfg: config.Config) -> None:
    assert config.STANDOFF_FLOOR_MM == 60.0
    assert cfg.min_standoff_mm >= config.STANDOFF_FLOOR_MM


@pytest.mark.parametrize(
    "text",
    [
        "[safety]\nstandoff_margin_mm = 92\n",  # 93 − 92 = 1 mm: was accepted
        "[safety]\nstandoff_margin_mm = 33.5\n",  # 59.5 mm
        "[control]\nworking_distance_mm = 70\n",  # 70 − 20 = 50 mm
    ],
)
def test_a_stand_off_below_the_floor_is_rejected(tmp_path: Path, text: str) -> None:
    with pytest.raises(ConfigError) as exc:
        _load_text(tmp_path, text)
    msg = str(exc.value)
    assert "'safety.standoff_margin_mm'" in msg and "floor of 60 mm" in msg
    assert str(tmp_path / "bad.toml") in msg


def test_a_stand_off_at_the_floor_is_accepted(tmp_path: Path) -> None:
    c = _load_text(tmp_path, "[safety]\nstandoff_margin_mm = 33\n", "edge.toml")
    assert c.min_standoff_mm == pytest.approx(config.STANDOFF_FLOOR_MM)


def test_the_workspace_may_not_outgrow_the_spec_box(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"'safety.workspace_max_mm' y: .* 300 mm of SPEC"):
        _load_text(tmp_path, "[safety]\nworkspace_max_mm = [400, 200, 475]\n")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("sweep_min_hz = 40\nsweep_max_hz = 20\n", "'experiments.sweep_min_hz' must be below"),
        ("sample_hz = 200\n", "fewer than 8 times a cycle"),
        ("sweep_amplitude_mm = 5\n", "faster than a head"),
        ("step_observe_s = 0.4\n", "'experiments.step_settling_hold_s' must be below"),
    ],
)
def test_the_sweep_and_step_settings_must_make_sense_together(
    tmp_path: Path, text: str, message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        _load_text(tmp_path, f"[experiments]\n{text}")


def test_a_csv_profile_needs_its_path(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="'sim.motion.csv_path' is empty"):
        _load_text(tmp_path, '[sim.motion]\nprofile = "csv"\n')


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[sim.pupil_camera]\ninline_exposure_ms = 5.0\n", "inline camera's exposure 5 ms"),
        ("[sim.pupil_camera]\noffset_fps = 600.0\n", "offset camera's exposure 2 ms"),
        ("[sim.motion]\ntremor_band_hz = [12.0, 8.0]\n", "tremor_band_hz must run from a lower"),
        ("[sim.motion]\nsway_band_hz = [0.0, 1.0]\n", "'sim.motion.sway_band_hz' = 0.0 must be"),
    ],
)
def test_exposures_and_motion_bands_must_be_physical(
    tmp_path: Path, text: str, message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        _load_text(tmp_path, text)


# ------------------------------------------------------------------------ what is not a config
@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\x89PNG\r\n\x1a\n" + bytes(range(256)), "not UTF-8 text"),
        (random.Random(1).randbytes(4096), "not UTF-8 text"),
        (b"\x00\x01\x02 binary but valid UTF-8", "not valid TOML"),
        (b"# " + b"x" * config.MAX_CONFIG_BYTES, "too large"),
    ],
)
def test_a_file_that_is_no_config_is_named(tmp_path: Path, content: bytes, message: str) -> None:
    f = tmp_path / "blob.toml"
    f.write_bytes(content)
    with pytest.raises(ConfigError) as exc:
        config.load(f)
    assert message in str(exc.value) and str(f) in str(exc.value)


def test_a_directory_or_a_pipe_is_no_config(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is a directory"):
        config.load(tmp_path)
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):  # not opened: that would block
        config.load(fifo)


EGM = {"kind": "egm", "bind_host": "127.0.0.1", "port": 6510, "lost_after_cycles": 5,
       "spawn_twin": False}


def test_a_backend_is_a_tagged_table(tmp_path: Path, cfg: config.Config) -> None:
    assert isinstance(cfg.rig.robot, config.SimBackend)
    egm = config.replace(cfg, rig={"robot": EGM})
    assert isinstance(egm.rig.robot, config.EgmRobotBackend) and egm.rig.robot.port == 6510
    # another kind is another table: nothing of the EGM keys carries over to "sim"
    assert isinstance(config.replace(egm, rig={"robot": {"kind": "sim"}}).rig.robot,
                      config.SimBackend)
    p = tmp_path / "rig.toml"
    p.write_text('[rig.robot]\nkind = "abb"\n')
    with pytest.raises(ConfigError, match=r"rig\.toml: 'rig\.robot\.kind' must be one of 'sim', "
                                          "'egm', got 'abb'"):
        config.load(p)
    p.write_text('[rig.robot]\nkind = "egm"\nport = 6510\n')
    with pytest.raises(ConfigError, match=r"missing key 'rig\.robot\.bind_host'"):
        config.load(p)
    p.write_text('[rig.robot]\nkind = "egm"\nbind_host = "127.0.0.1"\nport = 6510\n'
                 'lost_after_cycles = 5\nspawn_twin = false\nspeed = 3\n')
    with pytest.raises(ConfigError, match=r"unknown key 'rig\.robot\.speed'"):
        config.load(p)
    with pytest.raises(ConfigError, match=r"'rig\.robot\.port' = 70000 is above its maximum"):
        config.replace(cfg, rig={"robot": {**EGM, "port": 70000}})


def test_the_real_rigs_config_names_only_real_drivers_and_never_arms_itself() -> None:
    from octbot.config import SimBackend

    root = Path(__file__).parents[1]
    cfg = config.load(root / "configs" / "rig.toml")
    r = cfg.rig
    backends = (r.robot, r.ref_arm, r.galvo, r.eye_cameras, r.pupil_cameras, r.digitizer)
    assert not any(isinstance(b, SimBackend) for b in backends)
    assert cfg.control.auto_arm is False  # a patient in front of a real robot: the operator arms
