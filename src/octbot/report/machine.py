"""Where and with what a report was made: the machine, the versions, the commit, the seed."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

import octbot
from octbot.config import Config


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git(*args: str) -> str | None:
    """git's answer in the package's own checkout, or None (no git, or not a checkout)."""
    try:
        r = subprocess.run(["git", *args], cwd=Path(octbot.__file__).parent, capture_output=True,
                           text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _version() -> str:
    try:
        return metadata.version("octbot")
    except metadata.PackageNotFoundError:
        return octbot.__version__


def machine_block(cfg: Config, *, jobs: int, quick: bool) -> dict[str, Any]:
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        "octbot_version": _version(),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "seed": cfg.sim.seed,
        "sensors": cfg.sim.sensors,
        "config": cfg.source,
        "jobs": jobs,
        "quick": quick,
    }
