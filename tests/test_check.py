"""`octbot check DEVICE`: one device of [rig] alone on its real driver, nothing moved; a clear
line and exit code 1 when the device is not there."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

OCTBOT = [sys.executable, "-m", "octbot"]


def _check(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*OCTBOT, "check", *args], capture_output=True, text=True,
                          timeout=timeout_s)


def test_a_simulated_device_has_nothing_to_check() -> None:
    r = _check("robot")
    assert r.returncode == 0 and "simulated" in r.stdout


def test_the_robot_driver_alone_against_the_egm_twin(tmp_path: Path) -> None:
    """The EGM driver binds the sensor port, the protocol twin (a separate process) streams to it:
    the check sees the feedback, and writes no setpoint (the twin holds its start pose)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f'[rig.robot]\nkind = "egm"\nbind_host = "127.0.0.1"\nport = {port}\n'
                   "lost_after_cycles = 5\nspawn_twin = false\n")
    twin = subprocess.Popen([*OCTBOT, "sim-robot", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        r = _check("robot", "--config", str(cfg))
    finally:
        twin.terminate()
        twin.communicate(timeout=30)
    assert r.returncode == 0, r.stderr
    assert "robot: connected;" in r.stdout and "link up" in r.stdout
    assert "last reading" in r.stdout


def test_a_robot_that_does_not_answer_is_one_line_and_exit_1(tmp_path: Path) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[rig.robot]\nkind = "egm"\nbind_host = "127.0.0.1"\nport = 0\n'
                   "lost_after_cycles = 5\nspawn_twin = false\n")
    r = _check("robot", "--config", str(cfg))
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0 and "nothing received" in r.stderr


def test_no_sdk_and_no_camera_are_one_line_each(tmp_path: Path) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        '[rig.digitizer]\nkind = "alazar"\nlibrary = "libATSApi-not-here.so"\n'
        'system_id = 1\nboard_id = 1\nchannel = "A"\ninput_range_mv = 400\n'
        "samples_per_record = 2816\nrecords_per_buffer = 640\nbuffers = 16\n"
        'trigger_range = "TTL"\ntrigger_slope = "positive"\ntrigger_level_code = 150\n'
        "trigger_delay_samples = 0\nascan_rate_hz = 100000.0\nignore_bad_clock_good_s = 0.0\n"
        "ignore_bad_clock_bad_s = 0.0\ntimeout_s = 1.0\n"
        '[rig.eye_cameras]\nkind = "realsense"\nserial_left = "000000000001"\n'
        'serial_right = "000000000002"\nfps = 30\nexposure_us = 0\nemitter_enabled = true\n'
        'sync_mode_left = 1\nsync_mode_right = 2\ntimeout_s = 1.0\nplayback_left = ""\n'
        'playback_right = ""\n'
    )
    r = _check("digitizer", "--config", str(cfg))
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0
    assert "ATS-SDK" in r.stderr
    r = _check("eye-cameras", "--config", str(cfg))
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0
    assert "000000000001" in r.stderr
