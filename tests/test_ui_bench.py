"""`octbot.ui.bench.run` runs end to end (a smoke test: its figures are for the command to print,
not for a test to judge on a shared machine)."""

from __future__ import annotations

import shutil

import pytest

from octbot.ui import bench

pytest.importorskip("playwright.sync_api", reason="needs the 'playwright' package")
if shutil.which(bench.CHROMIUM) is None:
    pytest.skip(f"needs Debian's chromium at {bench.CHROMIUM}", allow_module_level=True)


def test_console_bench_reports_the_loop_with_browsers_connected() -> None:
    result = bench.run(seconds=1.0, browsers=1, viewport=(800, 600))
    assert result["bench"] == "console"
    assert result["browsers"] == 1
    assert result["cycles"] > 100  # 1 s of a 4 ms loop, less what a stalled machine loses
    for key in (
        "missed",
        "jitter_p99_ms",
        "console_fps",
        "snapshot_us_p50",
        "machine_stalls_per_s",
    ):
        assert key in result


def test_seconds_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        bench.run(seconds=0)
