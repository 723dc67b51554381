"""`octbot bench oct` runs and reports the figures the issue names (no assertion on speed)."""

from __future__ import annotations

from octbot.bench import oct as bench_oct


def test_bench_reports_its_figures():
    # a short run: 32 MiB of input instead of 512 (leaving the cache is not what is tested here)
    result = bench_oct.run(seconds=0.4, pool_mb=32, volume_bscans=8)
    assert result["bench"] == "oct"
    for key in ("ascans_per_s", "bscan_ms_median", "fft_only_ascans_per_s", "ratio_to_fft",
                "engine_ascans_per_s", "engine_fraction_of_fft", "engine_fraction_of_kernel",
                "volume_s", "volume_acquisition_s"):
        assert result[key] > 0, key
    ratio = result["ascans_per_s"] / result["fft_only_ascans_per_s"]
    assert abs(result["ratio_to_fft"] - ratio) < 2e-3
    fraction = result["engine_ascans_per_s"] / result["fft_only_ascans_per_s"]
    assert abs(result["engine_fraction_of_fft"] - fraction) < 2e-3
    assert result["volume_bscans"] == 8 and result["volume_complete"]
    assert result["volume_acquisition_s"] == round(8 * 0.0064, 3)  # sim.toml bscan_period_s
    # the control loop ran beside the second volume and alone as its baseline (≥ 1 cycle each:
    # an 8-B-scan volume lasts ≈ 0.1 s, 25 periods of 4 ms)
    assert result["loop_cycles"] >= 1 and result["loop_baseline_cycles"] >= 1
    assert result["engine_with_loop_ascans_per_s"] > 0
    # ... and beside the engine in a child process (the daemon's layout), which completed it
    assert result["loop_beside_process_cycles"] >= 1
    assert result["engine_process_with_loop_ascans_per_s"] > 0
    assert result["fft_backend"] in ("pyfftw", "scipy")
    assert result["fft_unplanned"] == 0  # every timed transform ran on a start-up plan
    assert result["input_mb"] >= 32
    assert set(result["steps_ms"]) == {
        "background", "transpose_resample_dispersion_window", "fft", "log_u8"
    }
