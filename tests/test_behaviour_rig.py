"""Patient behaviour on the whole simulated rig (the daemon, its sensors, its loop) in virtual time:
a blink holds in mode predictive and drops to TrackEye in the paper's pupil+aiming; a withdrawal
without auto_reapproach disarms (the operator arms again)."""

from __future__ import annotations

import pytest

from octbot import config
from octbot.daemon import Daemon
from octbot.sim.behaviour import Behaviour
from virtual_rig import run_daemon, until

T_BLINK = 4.0


def _states(cfg: config.Config, mode: str, behaviour: Behaviour, t_end: float) -> list[str]:
    cfg = config.replace(cfg, control={"mode": mode})

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        d.rig.world.head.behaviour = behaviour  # type: ignore[union-attr]
        await until(d, T_BLINK - 0.5)
        assert d.state.control.get().state == "TrackPupil"  # type: ignore[union-attr]
        out = []
        t = T_BLINK - 0.1
        while t < t_end:
            await until(d, t)
            out.append(d.state.control.get().state)  # type: ignore[union-attr]
            t += 0.004
        return out

    return run_daemon(cfg, script)  # type: ignore[no-any-return]


@pytest.mark.parametrize(("mode", "held"), [("predictive", True), ("pupil+aiming", False)])
def test_a_blink_on_the_rig(cfg: config.Config, mode: str, held: bool) -> None:
    beh = Behaviour.from_config(cfg.sim.behaviour, cfg.sim.seed)
    beh.blinks.append((T_BLINK, cfg.sim.behaviour.blink_duration_ms * 1e-3))
    states = _states(cfg, mode, beh, T_BLINK + 0.6)
    assert ("BlinkHold" in states) is held
    assert ("TrackEye" in states) is not held
    assert "Recovery" not in states and states[-1] == "TrackPupil"


def test_without_auto_reapproach_a_withdrawal_disarms(cfg: config.Config) -> None:
    cfg = config.replace(cfg, control={"mode": "predictive"}, behaviour={"auto_reapproach": False})
    beh = Behaviour.from_config(cfg.sim.behaviour, cfg.sim.seed)
    beh.closures.append((T_BLINK, 1.5))

    async def script(d: Daemon):  # type: ignore[no-untyped-def]
        d.rig.world.head.behaviour = beh  # type: ignore[union-attr]
        await until(d, T_BLINK + cfg.behaviour.blink_max_s + 0.1)
        withdrawn = d.state.control.get()
        await until(d, T_BLINK + 1.5 + cfg.behaviour.reapproach_settle_s + 1.0)
        still = d.state.control.get()
        d.command("arm")
        await until(d, T_BLINK + 1.5 + cfg.behaviour.reapproach_settle_s + 5.0)
        return withdrawn, still, d.state.control.get()

    withdrawn, still, again = run_daemon(cfg, script)
    assert withdrawn.state == "Recovery" and withdrawn.withdrawal is not None
    assert not still.armed and still.state == "Recovery"
    assert again.armed and again.state == "TrackPupil"
