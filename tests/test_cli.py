"""The command line as a user runs it: real processes, real clock."""

from __future__ import annotations

import errno
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

OCTBOT = [sys.executable, "-m", "octbot"]


def test_serve_headless_runs_and_stops_after_its_duration(tmp_path: Path) -> None:
    # the staleness limits of waiting.stall_tolerant: the first `serve` of a fresh CI clone once
    # stalled ≈ 50 ms at start (cold files), which latched stale feedback; a warm-up inside the
    # loop (seconds of compilation) still shows as a fault under these limits
    cfg = tmp_path / "tolerant.toml"
    cfg.write_text("[control]\nrobot_stale_after_s = 0.5\n[daemon]\nwatchdog_cycles = 250\n"
                   "[safety]\nfollowing_window_s = 1.0\n")
    r = subprocess.run(
        [*OCTBOT, "serve", "--headless", "--duration", "3", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    status = [ln for ln in lines if ln.startswith("t=")]
    assert len(status) >= 2  # one a second
    assert "overruns=" in status[-1] and "mode=pupil+aiming" in status[-1]
    assert any(s in status[-1] for s in ("TrackEye", "TrackPupil")), r.stdout
    # a healthy start shows no fault: warm-up (the OCT child's compilation) is over before the
    # loop and its staleness checks start
    assert not any("fault" in ln for ln in lines), r.stdout
    assert "stopped after" in lines[-1]


def test_serve_shuts_down_cleanly_on_sigint() -> None:
    p = subprocess.Popen(
        [*OCTBOT, "serve", "--headless"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        time.sleep(2.5)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    finally:
        p.kill()
    assert p.returncode == 0, err
    assert "stopped after" in out
    assert "Traceback" not in err


def test_every_subcommand_has_help() -> None:
    for sub in ([], ["serve"], ["experiment"], ["report"], ["bench"]):
        r = subprocess.run([*OCTBOT, *sub, "--help"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage" in r.stdout


def test_experiment_command_writes_metrics(tmp_path: Path) -> None:
    r = subprocess.run(
        [*OCTBOT, "experiment", "step", "--mode", "pupil", "--seed", "3", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["experiment"] == "step" and m["mode"] == "pupil" and m["seed"] == 3
    assert json.loads(r.stdout.strip().splitlines()[-1]) == m


def test_bench_loop_prints_its_json_line() -> None:
    r = subprocess.run(
        [*OCTBOT, "bench", "loop", "--json", "--seconds", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    for key in (
        "bench",
        "cycles",
        "missed",
        "period_ms",
        "jitter_p50_ms",
        "jitter_p99_ms",
        "jitter_max_ms",
        "step_us_p99",
    ):
        assert key in m
    assert m["bench"] == "loop"
    # every 4 ms period of the second is accounted for, run or missed (how many are missed is the
    # benchmark's figure, not a test's)
    assert m["cycles"] + m["missed"] >= 0.8 * 250


def test_bad_arguments_are_one_line_errors() -> None:
    r = subprocess.run([*OCTBOT, "bench", "nope"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown benchmark" in r.stderr
    r = subprocess.run(
        [*OCTBOT, "serve", "--duration", "-1"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1


def test_calibrate_cameras_writes_poses_into_a_config(tmp_path: Path) -> None:
    cfg_file = tmp_path / "rig.toml"
    cfg_file.write_text('[control]\nmode = "pupil"\n')
    r = subprocess.run([*OCTBOT, "calibrate", "cameras", "--config", str(cfg_file),
                        "--write", str(cfg_file)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import numpy as np

    from octbot import config
    from octbot.sim.calibration_sim import true_eye_camera

    c = config.load(cfg_file)
    assert c.control.mode == "pupil"  # the file's other keys are kept
    for side in ("left", "right"):
        # the simulated cameras are where sim.seed's calibration error put them, and the
        # calibration finds them there
        truth = true_eye_camera(config.load(), side).camera.pose.position_mm
        pose = getattr(c.tracking, f"eye_camera_{side}")  # what the trackers will use
        assert np.linalg.norm(np.array(pose.position_mm) - truth) < 1.0
        # and the simulated world's cameras stay where they are (writing the calibration used
        # to move them, and with them the truth the calibration had found)
        assert getattr(c.sim.eye_camera, side) == getattr(config.load().sim.eye_camera, side)


def test_calibrate_oct_recovers_the_simulated_engine_into_a_config(tmp_path: Path) -> None:
    f = tmp_path / "rig.toml"
    f.write_text("[oct]\nworkers = 1\ndispersion_c2_rad = 0.0\n")
    r = subprocess.run([*OCTBOT, "calibrate", "oct", "--config", str(f), "--write", str(f)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    from octbot import config

    c = config.load(f)
    assert c.oct.workers == 1  # kept
    truth = c.oct.sim_dispersion_c2_rad
    assert abs(c.oct.dispersion_c2_rad - truth) < 0.3  # found again, not left at 0.0
    assert len(c.oct.klin_coeffs) == 16  # the degree-15 k-linearization, written in full
    # the depth scale, measured from the mirror's known displacement, is reported with its unit
    assert "um/pixel from the mirror displacement" in r.stderr
    # recorded mirrors need their positions: the depth scale comes from them
    import numpy as np

    np.save(tmp_path / "a.npy", np.zeros((2, 2752), np.uint16))
    r = subprocess.run([*OCTBOT, "calibrate", "oct", "--config", str(f), "--mirror",
                        str(tmp_path / "a.npy"), str(tmp_path / "a.npy")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--mirror-mm" in r.stderr, r.stderr


def test_every_bench_prints_its_bench_name() -> None:
    for name in ("pupil", "oct"):
        r = subprocess.run([*OCTBOT, "bench", name, "--json"], capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout.strip().splitlines()[-1])["bench"] == name


# ------------------------------------------------------------ bad input: one line, exit code 2
def _octbot(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*OCTBOT, *args], capture_output=True, text=True, timeout=timeout)


def _one_error_line(r: subprocess.CompletedProcess[str], *names: str) -> str:
    """The run failed as bad input: exit 2 and one line on stderr naming each of `names`."""
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "error:" in lines[0] and "Traceback" not in r.stderr
    for name in names:
        assert name in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[control]\nmax_jerk_mm_s3 = 1e300\n", "control.max_jerk_mm_s3"),
        ("[control]\nperiod_s = 1e-7\n", "control.period_s"),
        ("[safety]\nstage_max_mm = 10000\n", "safety.stage_max_mm"),
        ("[oct]\nworkers = -1\n", "oct.workers"),
        ("[safety]\nstandoff_margin_mm = 92\n", "safety.standoff_margin_mm"),
    ],
)
def test_config_beyond_the_hardware_is_one_line_naming_key_and_file(
    tmp_path: Path, text: str, key: str
) -> None:
    f = tmp_path / "rig.toml"
    f.write_text(text)
    _one_error_line(_octbot("serve", "--headless", "--config", str(f), "--duration", "1"), key,
                    str(f))


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "0", "-1", "soon"])
def test_a_duration_must_be_finite_and_positive(value: str) -> None:
    # `--duration=-inf`: argparse would take a bare `-inf` for an option
    _one_error_line(_octbot("serve", "--headless", f"--duration={value}"), "--duration", value)


def test_bench_seconds_must_be_finite_and_positive() -> None:
    _one_error_line(_octbot("bench", "loop", "--seconds", "nan"), "--seconds")


def test_a_directory_is_neither_config_nor_profile(tmp_path: Path) -> None:
    _one_error_line(_octbot("serve", "--config", str(tmp_path), "--duration", "1"),
                    str(tmp_path), "directory")
    out = tmp_path / "out"
    r = _octbot("experiment", "pursuit", "--profile", str(tmp_path), "--out", str(out))
    _one_error_line(r, str(tmp_path), "directory", "motion profile")
    assert not out.exists()  # refused before anything was written


def test_a_binary_config_file_is_named(tmp_path: Path) -> None:
    f = tmp_path / "image.png"
    f.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)))
    _one_error_line(_octbot("serve", "--config", str(f), "--duration", "1"), str(f))


def test_a_bad_profile_names_file_and_line(tmp_path: Path) -> None:
    f = tmp_path / "lunge.csv"
    f.write_text("t_s,x_mm,y_mm,z_mm\n0,0,0,0\n0.1,0,500,0\n")
    r = _octbot("experiment", "pursuit", "--profile", str(f), "--out", str(tmp_path / "o"))
    _one_error_line(r, f"{f}:3:")


def test_a_bad_profile_in_the_config_names_file_and_line(tmp_path: Path) -> None:
    prof = tmp_path / "far.csv"
    prof.write_text("t_s,x_mm,y_mm,z_mm\n0,0,0,0\n1e9,0,0,0\n")
    f = tmp_path / "rig.toml"
    f.write_text(f'[sim.motion]\nprofile = "csv"\ncsv_path = "{prof}"\n')
    _one_error_line(_octbot("serve", "--headless", "--config", str(f), "--duration", "1"),
                    f"{prof}:3:", "3600 s")


@pytest.mark.parametrize("where", ["file", "under-a-file"])
def test_an_unwritable_out_is_refused_before_the_run(tmp_path: Path, where: str) -> None:
    blocker = tmp_path / "taken"
    blocker.write_text("not a folder")
    out = blocker if where == "file" else blocker / "sub"
    t0 = time.monotonic()
    _one_error_line(_octbot("experiment", "step", "--out", str(out)), str(out), "output folder")
    assert time.monotonic() - t0 < 30  # refused up front: a step run takes longer than this


def test_the_out_folder_is_probed_before_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from octbot import config
    from octbot.config import ConfigError
    from octbot.experiments import runner

    def no_write(*args: object, **kw: object) -> None:
        raise PermissionError(errno.EACCES, "Permission denied")

    def no_run(*args: object, **kw: object) -> None:
        raise AssertionError("the run started")

    monkeypatch.setattr(runner.tempfile, "TemporaryFile", no_write)
    monkeypatch.setattr(runner, "run_virtual", no_run)
    with pytest.raises(ConfigError, match="cannot write the output folder: Permission denied"):
        runner.run("step", config.load(), mode="pupil", out_dir=tmp_path / "o")


@pytest.mark.parametrize(
    "argv",
    [
        ["serve", "--port", "eighty"],
        [],
        ["experiment", "dance"],
        ["serve", "--no-such-flag"],
    ],
)
def test_argparse_errors_are_one_line_and_exit_2(argv: list[str]) -> None:
    _one_error_line(_octbot(*argv), "--help")


@pytest.mark.parametrize(
    ("exc", "code", "line"),
    [
        (PermissionError(errno.EACCES, "Permission denied", "/rig/out"), 2,
         "octbot: error: /rig/out: Permission denied"),
        (IsADirectoryError(errno.EISDIR, "Is a directory", "/rig/mirror.npy"), 2,
         "octbot: error: /rig/mirror.npy: Is a directory"),
        (OSError(errno.ENOSPC, "No space left on device", "/rig/out/metrics.json"), 1,
         "octbot: error: /rig/out/metrics.json: No space left on device"),
        (OSError(errno.EIO, "Input/output error"), 1, "octbot: error: Input/output error"),
    ],
)
def test_an_os_error_is_one_line_naming_the_path(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], exc: OSError, code: int,
    line: str
) -> None:
    from octbot import cli

    def fails(args: object) -> int:
        raise exc

    monkeypatch.setattr(cli, "cmd_bench", fails)
    assert cli.main(["bench", "loop"]) == code
    assert capsys.readouterr().err.splitlines() == [line]


def test_calibrate_will_not_write_into_a_binary_file_or_a_directory(tmp_path: Path) -> None:
    from octbot import cli
    from octbot.config import ConfigError

    png = tmp_path / "scan.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n")
    for target in (png, tmp_path):
        with pytest.raises(ConfigError, match=str(target)):
            cli._write_section(target, "[oct]\ndispersion_c2_rad = 1.0\n")
    assert png.read_bytes() == b"\x89PNG\r\n\x1a\n"


def test_serve_refuses_a_taken_port_with_one_line_and_exit_2() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        t0 = time.monotonic()
        r = subprocess.run(
            [*OCTBOT, "serve", "--port", str(port), "--duration", "30"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and f"port {port} is already in use" in r.stderr
    assert "console on" not in r.stdout  # it did not move to another port
    assert time.monotonic() - t0 < 30  # an error at start-up, not after --duration


def test_serve_refuses_an_address_it_cannot_bind_quickly() -> None:
    # TEST-NET-1 (RFC 5737): not this machine's; binding it fails locally, nothing is sent
    for host in ("192.0.2.1", "8.8.8.8"):
        t0 = time.monotonic()
        r = subprocess.run(
            [*OCTBOT, "serve", "--host", host, "--duration", "30"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2, r.stderr
        assert r.stderr.count("\n") == 1 and "not an address of this machine" in r.stderr
        assert time.monotonic() - t0 < 30


def test_serve_prints_the_console_url_with_the_configured_token(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    token = "fixed-token-for-the-cli-test-01"
    cfg_file = tmp_path / "rig.toml"
    cfg_file.write_text(f'[daemon]\noct = false\n[ui]\ntoken = "{token}"\n')
    r = subprocess.run(
        [*OCTBOT, "serve", "--config", str(cfg_file), "--port", str(port), "--duration", "2"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert f"console on http://127.0.0.1:{port}/?token={token}" in r.stdout
