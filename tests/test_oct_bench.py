"""`octbot bench oct` runs and reports the figures the issue names (no assertion on speed)."""

from __future__ import annotations

from octbot.bench import oct as bench_oct


def test_bench_reports_its_figures():
    result = bench_oct.run(seconds=0.4)
    assert result["bench"] == "oct"
    for key in ("ascans_per_s", "bscan_ms_median", "fft_only_ascans_per_s", "ratio_to_fft"):
        assert result[key] > 0, key
    ratio = result["ascans_per_s"] / result["fft_only_ascans_per_s"]
    assert abs(result["ratio_to_fft"] - ratio) < 2e-3
    assert set(result["steps_ms"]) == {
        "background", "transpose_resample_dispersion_window", "fft", "log_u8"
    }
