"""The whole simulated rig in virtual time: it aligns, it withdraws on faults and on commands."""

from __future__ import annotations

import numpy as np
import pytest

from octbot import config
from octbot.daemon import Daemon
from octbot.sim import motion
from virtual_rig import run_daemon, until


def test_simulated_rig_aligns_from_recovery(cfg: config.Config) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        states = []
        for k in range(1, 40):
            await until(d, k * 0.1)
            states.append(d.state.control.get().state)  # type: ignore[union-attr]
        lateral, axial = d.rig.world.errors(d.clock.now())  # type: ignore[union-attr]
        return states, lateral, axial, d.loop.stats

    states, lateral, axial, stats = run_daemon(cfg, script)
    assert states[0] == "Recovery" or states[0] == "TrackEye"
    assert "TrackEye" in states and states[-1] == "TrackPupil"
    assert np.hypot(*lateral) < 0.1 and abs(axial) < 0.5
    assert stats.missed == 0


def test_same_seed_same_trajectory(cfg: config.Config) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 3.0)
        return [c[1].tolist() for c in d.rig.robot.commands]  # type: ignore[attr-defined]

    assert run_daemon(cfg, script) == run_daemon(cfg, script)
    other = config.replace(cfg, sim={"seed": 2})
    assert run_daemon(other, script) != run_daemon(cfg, script)


@pytest.mark.parametrize("device", ["eye_camera_left", "pupil_cameras", "ref_arm", "galvo"])
def test_a_failing_device_withdraws_the_rig_and_is_reported(
    cfg: config.Config, device: str
) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 4.0)
        before = d.state.control.get().state  # type: ignore[union-attr]
        dev = next(x for x in d.rig.devices if x.name == device)
        dev.inject_fault("cable pulled")  # type: ignore[attr-defined]
        await until(d, 8.0)
        fb = d.state.robot.get()
        return before, d.state.control.get(), d.state.faults, fb.position_mm  # type: ignore[union-attr]

    before, status, faults, pos = run_daemon(cfg, script)
    assert before == "TrackPupil"
    assert status.state == "Recovery" and not status.armed
    assert any(device in f and "cable pulled" in f for f in faults)
    assert np.allclose(pos, cfg.control.recovery_mm, atol=0.1)


def test_emergency_stop_withdraws_and_disarms_until_reset(cfg: config.Config) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 4.0)
        d.command("stop")
        with pytest.raises(ValueError, match="emergency stop is latched"):
            d.command("arm")
        await until(d, 8.0)
        stopped = d.state.control.get()
        pos = d.state.robot.get().position_mm  # type: ignore[union-attr]
        d.command("reset")
        d.command("arm")
        await until(d, 12.0)
        return stopped, pos, d.state.control.get()

    stopped, pos, again = run_daemon(cfg, script)
    assert stopped.state == "Recovery" and not stopped.armed
    assert np.allclose(pos, cfg.control.recovery_mm, atol=0.1)
    assert again.state == "TrackPupil"


def test_patient_leaving_withdraws(cfg: config.Config) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 4.0)
        d.rig.world.head.present = False  # type: ignore[union-attr]
        await until(d, 4.0 + cfg.control.eye_lost_after_s + 0.1)
        return d.state.control.get()

    assert run_daemon(cfg, script).state == "Recovery"


def test_commands_are_validated(cfg: config.Config) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        d.command("mode", "eye")
        with pytest.raises(ValueError, match="mode must be one of"):
            d.command("mode", "turbo")
        with pytest.raises(ValueError, match="unknown command"):
            d.command("fly")
        await until(d, 5.0)
        return d.state.control.get()

    assert run_daemon(cfg, script).state == "TrackEye"  # eye mode never enters TrackPupil


def test_simulator_commands_move_the_mannequin(cfg: config.Config) -> None:
    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 4.0)
        w = d.rig.world  # type: ignore[union-attr]
        y0 = w.head.apex_mm("left", d.clock.now())[1]
        d.command("motion", "pursuit:20")
        await until(d, 5.0)
        y1 = w.head.apex_mm("left", d.clock.now())[1]
        for bad in ("pursuit:fast", "pursuit:500", "wiggle"):
            with pytest.raises(ValueError):
                d.command("motion", bad)
        d.command("motion", "stationary")
        d.command("leave")
        await until(d, 6.0)
        left = d.state.control.get()
        return y1 - y0, left

    dy, left = run_daemon(cfg, script)
    direction = np.array(cfg.sim.motion.pursuit_direction)
    assert dy == pytest.approx(20.0 * direction[1] / np.linalg.norm(direction), rel=0.01)
    assert left.state == "Recovery"


def test_the_motion_step_command_is_the_stage_move(cfg: config.Config) -> None:
    """`motion step` moves the mannequin as the configured linear stage does (SPEC §4), not in
    zero time: after one 4 ms cycle it has covered a/2·t², and it arrives after the move."""
    m = cfg.sim.motion
    axis = "xyz".index(m.step_axis)

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 1.0)
        w = d.rig.world  # type: ignore[union-attr]
        t0 = d.clock.now()
        y0 = w.head.apex_mm("left", t0)[axis]
        d.command("motion", "step")
        prof = w.head.profile
        return (
            prof,
            w.head.apex_mm("left", t0 + 0.004)[axis] - y0,
            w.head.apex_mm("left", t0 + 1.0)[axis] - y0,
        )

    prof, early, late = run_daemon(cfg, script)
    assert isinstance(prof, motion.StageStep)
    assert (prof.speed_mm_s, prof.accel_mm_s2) == (m.step_speed_mm_s, m.step_accel_mm_s2)
    assert early == pytest.approx(0.5 * m.step_accel_mm_s2 * 0.004**2 * np.sign(m.step_mm))
    assert late == pytest.approx(m.step_mm)


def test_image_sensors_drive_the_same_daemon(cfg: config.Config) -> None:
    """sim.sensors = "image": rendered cameras and the image trackers behind the same interfaces."""
    c = config.replace(cfg, sim={"sensors": "image"})

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 0.6)
        return d.state.control.get(), d.state.eye_left.get()

    status, eye = run_daemon(c, script)
    assert eye is not None and eye.left_mm is not None
    truth = np.array(cfg.sim.head.position_mm) + np.array([0.0, -cfg.sim.head.ipd_mm / 2, 0.0])
    assert np.linalg.norm(eye.left_mm - truth) < 2.0
    assert status.state in ("TrackEye", "TrackPupil")


def test_a_failing_recorder_hook_stops_the_recording_not_the_rig(cfg: config.Config) -> None:
    """The recorder's two hooks, the loop's tap and the robot slot's subscriber, raise: each is
    removed and the loop and the robot's driver go on (the recording is no safety path)."""

    def broken(*_args: object) -> None:
        raise RuntimeError("recorder bug")

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        await until(d, 0.5)
        d.loop.tap = broken
        d.state.robot.subscribe(broken)
        cycles, robot_seq = d.loop.stats.cycles, d.state.robot.seq
        await until(d, 1.0)
        return (d.loop.tap, d.state.robot._on_put, d.loop.stats.cycles - cycles,
                d.state.robot.seq - robot_seq, d.loop.stats.step_errors)

    tap, hook, cycles, samples, step_errors = run_daemon(cfg, script)
    assert tap is None and hook is None
    assert cycles >= 120 and samples >= 100  # 0.5 s: 125 cycles, 125 EGM samples at 250 Hz
    assert step_errors == 0


def test_a_slot_takes_one_subscriber_and_refuses_a_second() -> None:
    # the recorder subscribes to `robot`, the OCT engine's re-scans to `control`: a second
    # subscriber on one slot would silently starve the first, so it is refused
    from octbot.state import Slot

    seen: list[int] = []
    slot: Slot[int] = Slot("x")
    slot.subscribe(lambda st: seen.append(st.sample))
    with pytest.raises(RuntimeError, match="already has a subscriber"):
        slot.subscribe(lambda st: None)
    slot.put(7, 0.0)
    assert seen == [7]
    slot.subscribe(None)
    slot.subscribe(lambda st: None)  # after unsubscribing, another may take it
