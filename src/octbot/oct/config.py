"""The OCT engine's parameters: `[oct]` of the config (`octbot.config`), each with its unit and
source in sim.toml. Re-exported here for the engine, the processing and the simulator."""

from __future__ import annotations

from octbot.config import EyeAnatomy, OctConfig, WindowName, load


def default() -> OctConfig:
    """The built-in rig's `[oct]`."""
    return load().oct


__all__ = ["EyeAnatomy", "OctConfig", "WindowName", "default"]
