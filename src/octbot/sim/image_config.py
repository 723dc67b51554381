"""The image-level simulation's parameters: `[sim.image]` of the config (`octbot.config`), where
each value has its unit and source. Re-exported here for the renderers and trackers."""

from __future__ import annotations

from octbot.config import ImageSimConfig, load


def default() -> ImageSimConfig:
    """The built-in simulated rig's `[sim.image]`."""
    return load().sim.image


__all__ = ["ImageSimConfig", "default"]
