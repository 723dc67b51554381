"""The command line: serve · experiment · report · bench · check · calibrate · sim-robot ·
sim-zaber.

Errors are one clear line on stderr, `octbot: error: ...` (argparse's own: `octbot CMD: error:
...`), naming the key, file or row at fault, and an exit code:

- 2, bad input: a config key or value, an argument, or a path the operator named that octbot
  refuses (a config or profile that is missing, a directory, binary or out of bounds; an output
  folder it cannot write). Inputs are checked before anything runs. An OSError that says a named
  path is wrong (no such file, a directory, no permission, a read-only file system) is bad input
  too, wherever it surfaces.
- 1, a failure: the run or the machine failed (an OSError such as a full disk or an I/O error;
  a fault the daemon reports).
- 130: interrupted (Ctrl-C)."""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import logging
import math
import signal
import socket
import sys
import time
import typing
from pathlib import Path

import numpy as np

from octbot import config as config_mod
from octbot.config import MODES, ConfigError


def _load(args: argparse.Namespace, overrides: dict | None = None) -> config_mod.Config:  # type: ignore[type-arg]
    cfg_json = getattr(args, "config_json", None)
    if cfg_json is not None:  # a protocol twin started by the daemon: the daemon's whole config
        return config_mod.from_dict(json.loads(cfg_json), "<the daemon's config>")
    return config_mod.load(getattr(args, "config", None), overrides)


# ---------------------------------------------------------------------------------------- serve
async def _serve(
    cfg: config_mod.Config,
    listener: socket.socket | None,
    duration: float | None,
    as_json: bool = False,
    record: Path | None = None,
) -> int:
    """The daemon, with the console on `listener` (already bound; None: headless)."""
    from octbot.clock import PreciseClock
    from octbot.daemon import Daemon

    # Worker threads (OCT, image tracking) hand the GIL back every 0.5 ms instead of every 5 ms,
    # so the loop's thread waits at most that long for it.
    sys.setswitchinterval(0.0005)
    clock = PreciseClock()
    try:
        # may refuse an input (a motion profile)
        daemon = Daemon(cfg, clock, out=sys.stdout, record=record)
    except BaseException:
        clock.close()
        raise
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, daemon.stopping.set)
    console = None
    if listener is not None:
        from octbot.ui.console import Console

        try:
            console = Console(
                daemon,
                cfg.daemon.host,
                cfg.daemon.port,
                read_only_remote=cfg.ui.read_only_remote,
                token=cfg.ui.token,
                listener=listener,
            )
        except BaseException:  # the daemon's devices (the OCT process) must not outlive it
            await daemon.stop()
            clock.close()
            raise
    where = "headless" if console is None else f"console on {console.url}"
    print(
        f"octbot serve: {cfg.source} rig, mode={cfg.control.mode}, "
        f"{'armed' if cfg.control.auto_arm else 'disarmed'}, {where}",
        flush=True,
    )
    console_task = None if console is None else asyncio.create_task(console.run(), name="console")
    first_aligned: list[float] = []

    async def watch_alignment() -> None:  # when the eye was first aligned, for the summary
        while not first_aligned:
            s = daemon.state.control.get()
            if s is not None and s.aligned:
                first_aligned.append(clock.now() - daemon.t_start_s)
            await asyncio.sleep(0.05)

    watcher = asyncio.create_task(watch_alignment(), name="alignment-watch")
    try:
        code = await daemon.run(duration)
    finally:
        watcher.cancel()
        if console is not None and console_task is not None:
            console_task.cancel()
            await asyncio.gather(console_task, return_exceptions=True)
            console.close()
        clock.close()
    print(
        f"octbot serve: stopped after {daemon.loop.stats.cycles} cycles, "
        f"{daemon.loop.stats.missed} missed; control loop: {daemon.realtime}",
        flush=True,
    )
    summary = daemon.last_summary  # None: the daemon did not get to run, or its summary failed
    if as_json and summary is not None:
        summary["first_aligned_s"] = round(first_aligned[0], 3) if first_aligned else None
        print(json.dumps(summary), flush=True)
    return code


def cmd_serve(args: argparse.Namespace) -> int:
    overrides: dict = {}  # type: ignore[type-arg]
    if args.host is not None or args.port is not None:
        overrides["daemon"] = {}
        if args.host is not None:
            overrides["daemon"]["host"] = args.host
        if args.port is not None:
            overrides["daemon"]["port"] = args.port
    cfg = _load(args, overrides)
    if args.record is not None and args.record.exists() and not args.record.is_dir():
        raise ConfigError(f"--record {args.record}: not a folder")
    listener = None
    if not args.headless:
        from octbot.ui import door

        # bound before anything starts: a taken port or a foreign address is one line and exit
        # 2 (door.BindError), at once, and the console gets exactly this port or none
        listener = door.bind(cfg.daemon.host, cfg.daemon.port)
        try:
            return asyncio.run(_serve(cfg, listener, args.duration, args.json, args.record))
        except door.DoorError as exc:
            print(f"octbot: error: {exc}", file=sys.stderr)
            return 1
        finally:
            listener.close()
    return asyncio.run(_serve(cfg, None, args.duration, args.json, args.record))


# ------------------------------------------------------------------------------- replay, export
def cmd_replay(args: argparse.Namespace) -> int:
    from octbot.record import reader

    if args.recover is not None:
        n = reader.recover(args.file, args.recover)
        print(f"octbot replay: {n} messages of {args.file} rewritten whole into {args.recover}")
        return 0
    if not args.rerun:
        return _replay_console(args)
    from octbot.experiments.rerun import rerun

    rec = reader.read(args.file)
    cfg = None if args.config is None else config_mod.load(args.config)
    result = rerun(rec, cfg)
    for line in result.report():
        print(line)
    if args.json:
        print(json.dumps(result.summary()))
    return 0 if (cfg is not None or result.mismatches == 0) else 1


def _replay_console(args: argparse.Namespace) -> int:
    """The console on a recording, until Ctrl-C (or `--duration`)."""
    from octbot.record import reader
    from octbot.ui import door
    from octbot.ui.replay_console import ReplayConsole

    if args.speed is not None and not (args.speed > 0):
        raise ConfigError(f"--speed {args.speed:g}: must be > 0")
    if args.start is not None and not (args.start >= 0):
        raise ConfigError(f"--start {args.start:g}: must be ≥ 0 (seconds into the session)")
    rec = reader.read(args.file)  # RecordingError (a ValueError): one line, exit 2
    if not rec.messages:
        raise ConfigError(f"{args.file}: the recording holds no messages")
    if rec.truncated:
        print(f"octbot replay: note: {args.file} was cut short (no summary: a crash?); "
              "replaying what it holds", file=sys.stderr)
    try:
        cfg = config_mod.from_dict(rec.config, f"{args.file} (recorded config)")
    except (ConfigError, ValueError) as exc:  # a config of another octbot: the built-in one
        print(f"octbot replay: note: the recorded config does not load here ({_one_line(str(exc))})"
              "; drawing with the built-in one", file=sys.stderr)
        cfg = config_mod.load()
    host = args.host or cfg.daemon.host
    port = cfg.daemon.port if args.port is None else args.port
    listener = door.bind(host, port)
    try:
        console = ReplayConsole(rec, cfg, host, port, speed=args.speed or 1.0,
                                start_s=args.start or 0.0, listener=listener)
    except door.DoorError as exc:
        listener.close()
        print(f"octbot: error: {exc}", file=sys.stderr)
        return 1
    span = console.source.span_s
    print(f"octbot replay: {args.file} ({span:.1f} s, {len(rec.messages)} messages) "
          f"in the console on {console.url}", flush=True)
    try:
        end = None if args.duration is None else time.monotonic() + args.duration
        while end is None or time.monotonic() < end:
            time.sleep(0.2)  # the console's threads do the work; this one waits for Ctrl-C
    except KeyboardInterrupt:
        pass
    finally:
        console.close()
        listener.close()
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from octbot.record import export, reader

    if args.volumes is None:
        raise ConfigError("export needs --volumes DIR")
    written = export.export_volumes(reader.read(args.file), args.volumes)
    for path in written:
        print(path)
    print(f"octbot export: {len(written)} volumes into {args.volumes}")
    return 0


# ----------------------------------------------------------------------------------- experiment
def cmd_experiment(args: argparse.Namespace) -> int:
    from octbot.experiments import runner

    overrides: dict = {}  # type: ignore[type-arg]
    if args.seed is not None:
        overrides["sim"] = {"seed": args.seed}
    cfg = _load(args, overrides)
    mode = args.mode or cfg.control.mode
    out = Path(args.out or f"out/{args.name}-{mode.replace('+', '_')}")
    metrics = runner.run(args.name, cfg, mode=mode, out_dir=out, profile=args.profile)
    print(json.dumps(metrics))
    print(f"wrote {out / 'metrics.json'}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------------------- report
def cmd_report(args: argparse.Namespace) -> int:
    from octbot.report.build import make_report

    cfg = _load(args)
    data = make_report(cfg, args.out, experiments=args.experiments, modes=args.modes,
                       variants=args.variants, jobs=args.jobs, quick=args.quick,
                       resume=args.resume)
    failed = [r for r in data["runs"] if not r["ok"]]
    print(json.dumps({"report": str(args.out / "report.html"), "runs": len(data["runs"]),
                      "failed": len(failed), "wall_s": data["wall_s"],
                      "robustness": data["robustness"]}))
    print(f"wrote {args.out / 'report.html'} and report.json", file=sys.stderr)
    return 0 if not failed else 1


# the experiments' names (experiments.runner.NAMES; kept here so that `--help` imports no plots)
EXPERIMENTS = (
    "tracking", "step", "pursuit", "alignment", "physiologic", "startle", "sweep", "behaviour",
    "axial",
)


# ---------------------------------------------------------------------------------------- bench
BENCHES = ("loop", "oct", "pupil", "eye", "console", "egm")


def cmd_bench(args: argparse.Namespace) -> int:
    cfg = _load(args)
    match args.name:
        case "loop":
            from octbot.bench import loop as bench_loop

            result = bench_loop.run(cfg, seconds=args.seconds)
        case "oct":
            from octbot.bench import oct as bench_oct

            result = bench_oct.run(cfg=cfg.oct)
        case "console":
            from octbot.ui import bench as bench_console

            result = bench_console.run(args.seconds, cfg=cfg)
        case "pupil":
            from octbot.bench import pupil as bench_pupil

            result = bench_pupil.run()
        case "eye":
            from octbot.bench import eye as bench_eye

            result = bench_eye.run()
        case "egm":
            from octbot.bench import egm as bench_egm

            result = bench_egm.run(cfg, seconds=args.seconds, config_path=args.config)
        case _:
            raise ConfigError(
                f"unknown benchmark {args.name!r} (available: {', '.join(BENCHES)})"
            )
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>16}: {v}")
    return 0


# ------------------------------------------------------------------------------------ sim-robot
def cmd_sim_robot(args: argparse.Namespace) -> int:
    """The EGM protocol twin (sim/egm_robot.py) until SIGINT or SIGTERM."""
    from octbot.sim.egm_robot import SimEgmController

    twin = SimEgmController(
        _load(args), args.host, args.port, truth_port=args.truth_port,
        motors_off_after_s=args.motors_off_after, drop_every=args.drop_every,
        garbage_every=args.garbage_every, silent_after_s=args.silent_after,
        parent_pid=args.parent_pid,
    )  # fmt: skip
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: twin.stop())
    twin.run()
    return 0


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 1..65535, got {value}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


# ---------------------------------------------------------------------------------------- check
CHECKS = ("robot", "ref-arm", "galvo", "eye-cameras", "pupil-cameras", "digitizer")
CHECK_STREAM_S = 2.0  # how long a motion device's feedback is watched (assumed: ≫ its cycle)


def cmd_check(args: argparse.Namespace) -> int:
    """One device of `[rig]` alone, on its real driver: connect, read what it streams for a
    moment, say what was found, close. Nothing moves: no setpoint is written to the robot, the
    stage or the galvos. A simulated device (kind = "sim") has nothing to check."""
    from octbot.clock import PreciseClock
    from octbot.config import SimBackend

    cfg = _load(args)
    key = args.device.replace("-", "_")
    backend = getattr(cfg.rig, key)
    if isinstance(backend, SimBackend):
        print(f"{args.device}: simulated ([rig.{key}] kind = \"sim\"): nothing to check")
        return 0

    async def main() -> list[str]:
        clock = PreciseClock()
        match args.device:
            case "eye-cameras":
                from octbot.hw import realsense

                return await realsense.check(backend, clock)
            case "pupil-cameras":
                from octbot.hw import genicam

                return await genicam.check(backend, clock)
            case "digitizer":
                from octbot.hw import alazar

                return await alazar.check(backend, clock)
        return await _check_motion_device(cfg, args.device, clock)

    from octbot.hw.protocols import DeviceFault

    try:
        lines = asyncio.run(main())
    except DeviceFault as exc:
        print(f"{args.device}: FAILED: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_FAILURE
    for line in lines:
        print(line)
    return 0


async def _check_motion_device(cfg: config_mod.Config, device: str, clock: typing.Any) -> list[str]:
    """Connect the robot, the stage or the galvo driver alone and watch its task for a moment."""
    from octbot.state import SharedState

    dev: typing.Any
    match device:
        case "robot":
            from octbot.hw.egm import EgmRobot

            dev = EgmRobot(cfg.rig.robot, cfg, clock)  # type: ignore[arg-type]
        case "ref-arm":
            from octbot.hw.zaber import ZaberStage

            dev = ZaberStage(cfg.rig.ref_arm, cfg, clock)  # type: ignore[arg-type]
        case _:
            from octbot.hw.daqmx import DaqmxGalvo

            dev = DaqmxGalvo(cfg.rig.galvo, cfg, clock)  # type: ignore[arg-type]
    state = SharedState()
    async with dev:
        task = asyncio.ensure_future(dev.run(state))
        done, _ = await asyncio.wait({task}, timeout=CHECK_STREAM_S)
        if done:
            task.result()  # its failure, as a DeviceFault
        h = state.health.get(dev.name)
        samples, link = (0, "down") if h is None else (h.samples, h.link)  # before closing
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    if device != "galvo" and samples == 0:  # the galvos stream nothing back
        from octbot.hw.protocols import DeviceFault

        raise DeviceFault(f"{device}: connected, but nothing received in {CHECK_STREAM_S:g} s")
    lines = [f"{device}: connected; {samples} samples in {CHECK_STREAM_S:g} s, link {link}"]
    for name, slot in (("robot", state.robot), ("ref-arm", state.stage)):
        sample = slot.get()
        if device == name and sample is not None:
            lines.append(f"{device}: last reading {sample.position_mm}")
    if h is not None and h.fault:
        lines.append(f"{device}: reports {h.fault}")
    return lines


# ------------------------------------------------------------------------------------ calibrate
def cmd_calibrate(args: argparse.Namespace) -> int:
    cfg = _load(args)
    match args.what:
        case "oct":
            from octbot.oct.calibration import calibrate_oct

            if args.mirror:
                if not args.mirror_mm or len(args.mirror_mm) != len(args.mirror):
                    raise ConfigError(
                        "calibrate oct --mirror: give each measurement's position with --mirror-mm "
                        "(as many as --mirror files): the depth scale comes from them"
                    )
                spectra = tuple(np.load(p) for p in args.mirror)
                positions = tuple(args.mirror_mm)
                source = "measured mirror"
            else:
                from octbot.sim.spectra import mirror_pair  # the simulated rig's mirror

                # the reference arm moved by 2.0 mm between them (a known displacement)
                positions = (1.2, 3.2)
                spectra = mirror_pair(cfg.oct, positions, seed=cfg.sim.seed)
                source = "simulated mirror"
            res = calibrate_oct(spectra, positions_mm=positions, cfg=cfg.oct, source=source)
            print(
                f"k-linearization (degree {res['klin_degree']}): fit residual "
                f"{res['klin_fit_residual_rad']:.2e} rad rms; dispersion c2 "
                f"{res['dispersion_c2_rad']:.3f} rad, c3 {res['dispersion_c3_rad']:.3f} rad "
                f"(sharpness {res['sharpness_uncompensated']:.3g} -> {res['sharpness']:.3g}); "
                f"depth scale {res['depth_pixel_um']:.5f} um/pixel from the mirror displacement "
                f"(nominal {res['depth_pixel_um_nominal']:.5f}; line residual "
                f"{res['depth_scale_residual_um']:.3f} um) ({res['source']})",
                file=sys.stderr,
            )
            import dataclasses

            from octbot.sim.psf import pipeline_psf_table

            # roll-off and axial PSF through the processing with these coefficients, measured on
            # simulated mirrors of the config's physics (issue 12): one JSON line, stderr
            calibrated = dataclasses.replace(
                cfg.oct, klin_coeffs=tuple(res["klin_coeffs"]),
                dispersion_c2_rad=res["dispersion_c2_rad"],
                dispersion_c3_rad=res["dispersion_c3_rad"],
            )
            print("pipeline psf (simulated mirrors): "
                  + json.dumps(pipeline_psf_table(calibrated)), file=sys.stderr)
            text = "[oct]\n" + "\n".join([
                # 10 digits: a coefficient of ≈1 off by 1e-6 moves the phase at 6 mm by 4 mrad
                f"klin_coeffs = [{', '.join(f'{c:.10g}' for c in res['klin_coeffs'])}]",
                f"dispersion_c2_rad = {res['dispersion_c2_rad']:.4f}",
                f"dispersion_c3_rad = {res['dispersion_c3_rad']:.4f}",
            ]) + "\n"
            _write_section(args.write, text)
        case "cameras":
            from octbot.sim.calibration_sim import calibrate_sim_cameras

            cals = calibrate_sim_cameras(cfg, seed=cfg.sim.seed)
            lines = []
            for side, cal in cals.items():
                print(
                    f"{side}: position_mm={_toml_vec(cal.position_mm)} "
                    f"look_at_mm={_toml_vec(cal.look_at_mm)} "
                    f"rms_px={cal.rms_px:.3f} views={cal.views}",
                    file=sys.stderr,
                )
                lines.append(f"[tracking.eye_camera_{side}]")
                lines.append(f"position_mm = {_toml_vec(cal.position_mm)}")
                lines.append(f"look_at_mm = {_toml_vec(cal.look_at_mm)}")
                lines.append("")
            _write_section(args.write, "\n".join(lines))
    return 0


def _toml_vec(v: object) -> str:
    return "[" + ", ".join(f"{float(x):.3f}" for x in v) + "]"  # type: ignore[attr-defined]


def _write_section(path: Path | None, text: str) -> None:
    """Print the calibrated keys as TOML, or write them into a config file: the file's other keys
    and comments are kept; a calibrated key already in its table is replaced in place."""
    if path is None:
        print(text)
        return
    new: dict[str, dict[str, str]] = {}
    table = ""
    for ln in text.splitlines():
        if ln.startswith("["):
            table = ln.strip()
            new[table] = {}
        elif "=" in ln:
            new[table][ln.split("=", 1)[0].strip()] = ln
    # an existing file is read as a config would be: a directory or a binary file is named
    old = (
        config_mod.read_input_text(path, "config file", config_mod.MAX_CONFIG_BYTES)
        if path.exists()
        else ""
    )
    lines = old.splitlines()
    out: list[str] = []
    table = ""
    for ln in lines:
        if ln.startswith("["):
            table = ln.strip()
            out.append(ln)
            if table in new:
                out.extend(new[table].values())
            continue
        key = ln.split("=", 1)[0].strip() if "=" in ln else None
        if table in new and key in new[table]:
            continue  # replaced above
        out.append(ln)
    for table, keys in new.items():
        if table not in {ln.strip() for ln in lines if ln.startswith("[")}:
            out += ["", table, *keys.values()]
    merged = "\n".join(out).strip("\n") + "\n"
    config_mod.loads_check(merged, str(path))
    path.write_text(merged)
    print(f"wrote {path}", file=sys.stderr)


# ------------------------------------------------------------------------------------ sim-zaber
def cmd_sim_zaber(args: argparse.Namespace) -> int:
    from octbot.sim import zaber_stage

    return zaber_stage.run(_load(args), args)


# ----------------------------------------------------------------------------------------- main
EXIT_BAD_INPUT = 2
EXIT_FAILURE = 1
# OSErrors that mean a path the operator named is wrong (bad input), not that the machine failed
_BAD_PATH_ERRNOS = frozenset({
    errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.EACCES, errno.EPERM,
    errno.EROFS, errno.ENAMETOOLONG, errno.ELOOP,
})


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (SPEC §5), still exit 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _seconds(text: str) -> float:
    """A duration argument: a finite number of seconds above zero (`nan` and `inf` parse as
    floats, and `--duration nan` once ran a single cycle)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0, got {text!r}")
    return value


def _one_line(text: str) -> str:
    return " ".join(text.splitlines())


def _os_error(exc: OSError) -> tuple[str, int]:
    """The line and exit code for an OSError: it names the path where the OS gave one."""
    what = exc.strerror or str(exc)
    names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
    line = f"{' -> '.join(names)}: {what}" if names else what
    code = EXIT_BAD_INPUT if exc.errno in _BAD_PATH_ERRNOS else EXIT_FAILURE
    return line, code


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="octbot", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="run the daemon (the built-in simulated rig by default)")
    s.add_argument("--config", type=Path, help="TOML config laid over the built-in simulated rig")
    s.add_argument("--host", help="console address (default 127.0.0.1)")
    s.add_argument("--port", type=int, help="console port (default 8080)")
    s.add_argument("--headless", action="store_true", help="no console; a status line per second")
    s.add_argument("--record", type=Path, help="record the session into this folder")
    s.add_argument("--duration", type=_seconds, help="stop cleanly after this many seconds")
    s.add_argument("--json", action="store_true",
                   help="at exit, one JSON line: the loop's misses, faults, devices, the EGM link")
    s.set_defaults(func=cmd_serve)

    e = sub.add_parser(
        "experiment", help="run a protocol of the paper, or the sensitivity sweep, in virtual time"
    )
    e.add_argument("name", choices=list(EXPERIMENTS))
    e.add_argument("--mode", choices=MODES)
    e.add_argument("--config", type=Path)
    e.add_argument("--seed", type=int)
    e.add_argument("--profile", type=Path, help="motion profile CSV (t_s,x_mm,y_mm,z_mm)")
    e.add_argument("--out", type=Path, help="output folder (default out/NAME-MODE)")
    e.set_defaults(func=cmd_experiment)

    rep = sub.add_parser(
        "report", help="every experiment in every mode and plant variant: one HTML page"
    )
    rep.add_argument("--out", type=Path, required=True, metavar="DIR",
                     help="folder for report.html, report.json and runs/")
    rep.add_argument("--config", type=Path)
    rep.add_argument("--modes", metavar="M1,M2", help=f"default: all ({','.join(MODES)})")
    rep.add_argument("--experiments", metavar="E1,E2", help="default: all")
    rep.add_argument("--variants", metavar="V1,V2",
                     help="plant variants (default: all of nominal,lag80,noise2x)")
    rep.add_argument("--jobs", type=int, metavar="N", help="worker processes (default: the CPUs)")
    rep.add_argument("--quick", action="store_true",
                     help="shortened experiments (experiments.* keys), for tests and a first look")
    rep.add_argument("--resume", action="store_true",
                     help="keep the runs whose metrics.json is already there")
    rep.set_defaults(func=cmd_report)

    b = sub.add_parser("bench", help="a measured benchmark; --json prints one JSON line")
    b.add_argument("name", help=" | ".join(BENCHES))
    b.add_argument("--json", action="store_true")
    b.add_argument("--config", type=Path)
    b.add_argument("--seconds", type=_seconds, default=20.0, help="how long to run (loop, egm)")
    b.set_defaults(func=cmd_bench)

    r = sub.add_parser(
        "sim-robot", help="a simulated IRB 120 controller speaking EGM over UDP (the protocol twin)"
    )
    r.add_argument("--host", default="127.0.0.1", help="the sensor's address (default 127.0.0.1)")
    r.add_argument("--port", type=_port, default=6510, help="the sensor's port (default 6510)")
    r.add_argument("--config", type=Path, help="TOML config ([sim.robot], control.recovery_mm)")
    r.add_argument("--config-json", help=argparse.SUPPRESS)  # from the daemon (sim/twins.py)
    r.add_argument("--truth-port", type=_port, help="also send the true tool position there "
                   "each cycle (struct '<7d': t_monotonic_s, true xyz, nominal xyz)")
    r.add_argument("--motors-off-after", type=_seconds, metavar="S",
                   help="test hook: motors off after S seconds")
    r.add_argument("--drop-every", type=_count, default=0, metavar="N",
                   help="test hook: every Nth EgmRobot is not sent (packet loss)")
    r.add_argument("--garbage-every", type=_count, default=0, metavar="N",
                   help="test hook: every Nth cycle one extra datagram that is not EGM")
    r.add_argument("--silent-after", type=_seconds, metavar="S",
                   help="test hook: stop sending after S seconds")
    r.add_argument("--parent-pid", type=int, metavar="PID",
                   help="stop once process PID is no longer the parent (for a spawned twin)")
    r.set_defaults(func=cmd_sim_robot)

    rp = sub.add_parser("replay", help="a recorded session in the console (timeline: play, pause, "
                        "seek, speed), re-run through the controller (--rerun), or its summary "
                        "recovered (--recover)")
    rp.add_argument("file", type=Path, help="an .mcap recording of `serve --record`")
    rp.add_argument("--rerun", action="store_true",
                    help="feed the recorded inputs through the controller and compare")
    rp.add_argument("--json", action="store_true",
                    help="last line: {\"messages_compared\", \"mismatches\"}")
    rp.add_argument("--config", type=Path,
                    help="re-run under this config (another controller) instead of the recorded")
    rp.add_argument("--recover", type=Path, metavar="OUT",
                    help="write what is readable of a truncated file into a complete one")
    rp.add_argument("--host", help="console address (default: the recorded daemon.host)")
    rp.add_argument("--port", type=int, help="console port (default: the recorded daemon.port)")
    rp.add_argument("--speed", type=float, help="play at X × real time (default 1)")
    rp.add_argument("--start", type=float, metavar="S", help="start S seconds into the session")
    rp.add_argument("--duration", type=_seconds, metavar="S",
                    help="serve for S seconds, then exit (default: until Ctrl-C)")
    rp.set_defaults(func=cmd_replay)

    x = sub.add_parser("export", help="a recording's OCT volumes as NumPy + JSON sidecars")
    x.add_argument("file", type=Path)
    x.add_argument("--volumes", type=Path, metavar="DIR", help="the folder to write them into")
    x.set_defaults(func=cmd_export)

    k = sub.add_parser("check", help="check one device of [rig] alone on its driver (no motion)")
    k.add_argument("device", choices=CHECKS)
    k.add_argument("--config", type=Path, help="the rig's config, e.g. configs/rig.toml")
    k.set_defaults(func=cmd_check)

    c = sub.add_parser("calibrate", help="calibrate the rig and write the result into a config")
    c.add_argument("what", choices=["cameras", "oct"])
    c.add_argument("--mirror", type=Path, nargs="+", metavar="NPY",
                   help="oct: two or more recorded mirror measurements (uint16 .npy, A-scans × "
                   "samples) at different depths; simulated when absent")
    c.add_argument("--mirror-mm", type=float, nargs="+", metavar="MM",
                   help="oct: where each --mirror measurement was taken (mm of optical path away "
                   "from the zero delay, e.g. the reference arm stage's readings): the known "
                   "displacements set the depth scale")
    c.add_argument("--config", type=Path)
    c.add_argument("--write", type=Path, help="config file to write the result into")
    c.set_defaults(func=cmd_calibrate)

    from octbot.sim.zaber_stage import add_arguments as zaber_arguments

    z = sub.add_parser("sim-zaber", help="a simulated Zaber stage on a pseudo-terminal "
                       "(the first output line is its path)")
    z.add_argument("--config", type=Path, help="its [sim.ref_arm] plant: travel, speed, latency")
    z.add_argument("--config-json", help=argparse.SUPPRESS)  # from the daemon (sim/twins.py)
    zaber_arguments(z)
    z.set_defaults(func=cmd_sim_zaber)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ConfigError, ValueError) as exc:
        print(f"octbot: error: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        line, code = _os_error(exc)
        print(f"octbot: error: {_one_line(line)}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        return 130
