"""`octbot bench eye`: its figures are there, on the daemon's work, and every eye was found."""

from __future__ import annotations

from octbot.bench import eye as bench_eye


def test_bench_eye_times_the_daemons_work_and_finds_every_eye() -> None:
    r = bench_eye.run(pairs=30)
    for key in ("fps", "fps_designated_only", "fps_no_scanner_mask", "fps_two_threads"):
        assert isinstance(r[key], float) and r[key] > 0, key
    assert isinstance(r["cores"], int) and r["cores"] >= 1
    assert r["baseline_face_cascade_full_frame_ms"] > 0  # type: ignore[operator]
    assert r["baseline_two_thread_speedup"] > 0  # type: ignore[operator]
    # both eyes of both cameras on every pair, however it was run
    for key in (
        "found_fraction",
        "found_fraction_other_eye",
        "found_fraction_two_threads",
        "found_fraction_designated_only",
        "found_fraction_no_scanner_mask",
    ):
        assert r[key] == 1.0, key
